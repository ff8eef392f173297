"""Reading config files and ``--set`` values as hostile input.

A config file is checked before any parse work: it must be a regular file (``os.stat``
first, so a named pipe or a device is never opened and cannot block; the file is then opened
non-blocking and checked again), at most :data:`MAX_FILE_BYTES`, UTF-8 text without NUL or
other control characters. Its YAML is composed by :class:`_BoundedLoader`, PyYAML's safe
loader with three limits that PyYAML lacks:

* nesting depth (:data:`MAX_DEPTH`): PyYAML's composer recurses per level, so a 5,000-deep
  ``[[[[...`` would otherwise end in a ``RecursionError``;
* the size of the document with every alias expanded (:data:`MAX_NODES`): a "billion laughs"
  alias bomb is a few hundred bytes that expand to 10^9 nodes, which validating (or printing)
  would walk;
* a mapping key written twice is an error (PyYAML keeps the last one silently).

Each problem is one ``file[:line]: message`` line of a :class:`ConfigError`.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path
from typing import Any

import yaml
from yaml.events import AliasEvent
from yaml.nodes import MappingNode, Node, ScalarNode, SequenceNode

from lle_service.config.errors import ConfigError, clip, short_repr, where

#: Largest config file read, in bytes (the paper's biggest sweep file is under 2 KiB).
MAX_FILE_BYTES = 1 << 20
#: Deepest nesting of YAML collections (real configs nest 4 deep).
MAX_DEPTH = 50
#: Most YAML nodes of one document, counting every alias as the nodes it expands to.
MAX_NODES = 100_000

_FILE_KINDS = ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a named pipe"),
               (stat.S_ISSOCK, "a socket"), (stat.S_ISCHR, "a character device"),
               (stat.S_ISBLK, "a block device"))
# C0 controls other than tab, LF, CR; DEL; C1 controls. PyYAML rejects them too, later and
# with a less helpful message.
_CONTROL = {c for c in range(0x20) if c not in (0x09, 0x0A, 0x0D)} | {0x7F} | set(
    range(0x80, 0xA0))


def _kind(mode: int) -> str:
    return next((name for test, name in _FILE_KINDS if test(mode)), "not a regular file")


def read_config_text(path: str | Path) -> str:
    """The text of config file ``path``; raises ConfigError (one line) for anything that is
    not a small UTF-8 text file, without blocking on pipes or reading past the size cap."""
    source = str(path)
    try:
        info = os.stat(path)
    except OSError as err:
        raise ConfigError([f"{source}: cannot read: {err.strerror}"]) from None
    if not stat.S_ISREG(info.st_mode):
        raise ConfigError([f"{source}: is {_kind(info.st_mode)}, not a regular file"])
    if info.st_size > MAX_FILE_BYTES:
        raise ConfigError([f"{source}: is {info.st_size:,} bytes; a config file may have at "
                           f"most {MAX_FILE_BYTES:,} (1 MiB)"])
    try:
        # O_NONBLOCK: if the path was swapped for a pipe since the stat, open does not wait.
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0)
                     | getattr(os, "O_CLOEXEC", 0))
    except OSError as err:
        raise ConfigError([f"{source}: cannot read: {err.strerror}"]) from None
    with os.fdopen(fd, "rb") as f:
        if not stat.S_ISREG(os.fstat(f.fileno()).st_mode):
            raise ConfigError([f"{source}: is {_kind(os.fstat(f.fileno()).st_mode)}, not a "
                               "regular file"])
        data = f.read(MAX_FILE_BYTES + 1)
    if len(data) > MAX_FILE_BYTES:
        raise ConfigError([f"{source}: is over {MAX_FILE_BYTES:,} bytes; a config file may "
                           "have at most 1 MiB"])
    return decode_config_bytes(data, source)


def decode_config_bytes(data: bytes, source: str) -> str:
    """``data`` as text; ConfigError naming the line of the first non-text byte."""
    nul = data.find(b"\0")
    if nul >= 0:
        line = data.count(b"\n", 0, nul) + 1
        raise ConfigError([f"{source}:{line}: binary content (a NUL byte at offset {nul}); a "
                           "config file is UTF-8 YAML text"])
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as err:
        line = data.count(b"\n", 0, err.start) + 1
        raise ConfigError([f"{source}:{line}: not UTF-8 text (byte 0x{data[err.start]:02x} at "
                           f"offset {err.start}); a config file is UTF-8 YAML text"]) from None
    for offset, char in enumerate(text):
        if ord(char) in _CONTROL:
            line = text.count("\n", 0, offset) + 1
            raise ConfigError([f"{source}:{line}: binary content (control character "
                               f"U+{ord(char):04X}); a config file is UTF-8 YAML text"])
    return text


class _LimitError(yaml.YAMLError):
    def __init__(self, message: str, mark: Any):
        super().__init__(message)
        self.problem = message
        self.problem_mark = mark


class _BoundedLoader(yaml.SafeLoader):
    """PyYAML's SafeLoader with a depth limit and a limit on the alias-expanded size."""

    def __init__(self, stream: str):
        super().__init__(stream)
        self._depth = 0
        self._sizes: dict[int, int] = {}  # id(node) -> nodes it expands to (node included)

    def compose_node(self, parent: Node | None, index: Any) -> Node:
        self._depth += 1
        try:
            if self._depth > MAX_DEPTH:
                raise _LimitError(f"nested deeper than {MAX_DEPTH} levels",
                                  self.peek_event().start_mark)
            if self.check_event(AliasEvent):
                event = self.peek_event()
                target = self.anchors.get(event.anchor)
                if target is not None and id(target) not in self._sizes:
                    # `&a [*a]`: an alias inside its own anchor (PyYAML would build a cycle;
                    # a node is sized once it is complete).
                    raise _LimitError("an alias refers to a collection it is inside of (a "
                                      "recursive structure)", event.start_mark)
            node = super().compose_node(parent, index)
        finally:
            self._depth -= 1
        if id(node) not in self._sizes:  # an alias returns its anchor's node, sized already
            if isinstance(node, SequenceNode):
                children = node.value
            elif isinstance(node, MappingNode):
                children = [n for pair in node.value for n in pair]
            else:
                children = []
            size = 1 + sum(self._sizes[id(child)] for child in children)
            if size > MAX_NODES:
                raise _LimitError(f"more than {MAX_NODES:,} YAML nodes with every alias "
                                  "expanded (an alias bomb?)", node.start_mark)
            self._sizes[id(node)] = size
        return node


def _index_and_check_keys(node: Node, index: dict[tuple, int], path: tuple = ()) -> None:
    """Fill ``index`` (key path -> 1-based line) and reject a key written twice. The walk
    follows aliases; the composer has bounded the expanded size."""
    index.setdefault(path, node.start_mark.line + 1)
    if isinstance(node, MappingNode):
        first: dict[tuple[str, str], int] = {}
        for key_node, value_node in node.value:
            if isinstance(key_node, ScalarNode):
                key = (key_node.tag, key_node.value)
                line = key_node.start_mark.line + 1
                if key in first:
                    field = ".".join(str(p) for p in path + (key_node.value,))
                    raise _KeyTwice(line, f"{field}: key {short_repr(key_node.value)} written "
                                          f"twice (first on line {first[key]})")
                first[key] = line
                child = path + (key_node.value,)
                index[child] = line
                _index_and_check_keys(value_node, index, child)
    elif isinstance(node, SequenceNode):
        for i, item in enumerate(node.value):
            _index_and_check_keys(item, index, path + (str(i),))


class _KeyTwice(Exception):
    def __init__(self, line: int, message: str):
        self.line, self.message = line, message


def parse_yaml(text: str, source: str) -> tuple[Any, dict[tuple, int]]:
    """The data of one YAML document and its line index (key path -> line); ConfigError
    (one line) for invalid YAML, a key written twice, or a document over the limits."""
    loader = _BoundedLoader(text)
    try:
        node = loader.get_single_node()
        if node is None:
            return None, {}
        lines: dict[tuple, int] = {}
        _index_and_check_keys(node, lines)
        data = loader.construct_document(node)
    except _KeyTwice as err:
        raise ConfigError([f"{where(source, err.line)}: {err.message}"]) from None
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        problem = getattr(err, "problem", None) or str(err)
        context = getattr(err, "context", None)
        problem = clip(f"{context}, {problem}" if context else problem)
        line = mark.line + 1 if mark is not None else None
        raise ConfigError([f"{where(source, line)}: invalid YAML: {problem}"]) from None
    finally:
        loader.dispose()
    return data, lines


def parse_yaml_value(raw: str, source: str) -> Any:
    """A ``--set`` value parsed as YAML with the same limits; ConfigError (one line)."""
    try:
        text = decode_config_bytes(raw.encode("utf-8", "surrogateescape"), source)
    except ConfigError as err:
        raise ConfigError([err.errors[0].replace(f"{source}:1: ", f"{source}: ")]) from None
    if len(text) > MAX_FILE_BYTES:
        raise ConfigError([f"{source}: the value is over {MAX_FILE_BYTES:,} bytes"])
    try:
        data, _ = parse_yaml(text, source)
    except ConfigError as err:
        # A value is one line: its line number says nothing.
        raise ConfigError([err.errors[0].replace(f"{source}:1: ", f"{source}: ")]) from None
    return data
