"""Config errors: one line per problem, ``file:line: field.path: message (got value)``.

Every line is built here, bounded and scrubbed (a config file is untrusted input, and its
error lines are printed and logged): a value is echoed through :func:`short_repr` (at most
:data:`MAX_GOT_CHARS` characters, computed without ever building the full repr, so an
alias-expanded or huge value costs nothing), a line is cut at :data:`MAX_LINE_CHARS`, and
:func:`scrub_secrets` removes URI passwords and token-like query values from every line,
whichever field they were written in.
"""

from __future__ import annotations

import re
import reprlib
from typing import Any

from pydantic import ValidationError
from pydantic_core import PydanticCustomError

#: The most characters of a value a message echoes (``(got ...)``).
MAX_GOT_CHARS = 200
#: The most characters of one error line (the longest legitimate one lists every env name).
MAX_LINE_CHARS = 1500
#: The most characters of one field-path part (a key of a mapping can be anything).
MAX_KEY_CHARS = 80
#: Error type of a value that must not be echoed (credentials): the line omits ``(got ...)``.
SECRET_ERROR = "secret_in_config"
#: Error type of a check across fields; ``ctx["field"]`` names the field the line reports.
CROSS_FIELD_ERROR = "cross_field"

_REPR = reprlib.Repr()
_REPR.maxstring = MAX_GOT_CHARS
_REPR.maxother = MAX_GOT_CHARS
_REPR.maxlevel = 3
_REPR.maxlist = _REPR.maxtuple = _REPR.maxdict = _REPR.maxset = 8

#: Query parameters whose values are credentials (MLflow, S3 presigned URLs, OAuth...).
SECRET_QUERY_KEYS = ("token", "access_token", "auth", "password", "passwd", "pwd", "secret",
                     "key", "api_key", "apikey", "signature", "x-amz-signature",
                     "x-amz-credential", "x-amz-security-token", "credential", "session")
# The password runs to the last "@" of the URI: users write "/", "#", "?" and "@" unescaped.
_USERINFO = re.compile(r"(?P<scheme>[A-Za-z][A-Za-z0-9+.-]*://)(?P<user>[^/?#@\s:]*):"
                       r"(?P<password>[^\s'\"]*)@")
_QUERY_SECRET = re.compile(
    r"(?P<key>[?&;](?:" + "|".join(re.escape(k) for k in SECRET_QUERY_KEYS) + r"))="
    r"(?P<value>[^&#\s'\"]*)", re.IGNORECASE)


class ConfigError(ValueError):
    """A config file failed to load; ``errors`` holds one line per problem."""

    def __init__(self, errors: list[str]):
        self.errors = [bounded_line(line) for line in errors]
        super().__init__("\n".join(self.errors))


def field_error(field: str, message: str, got: Any = None, *,
                related: tuple[str, ...] = ()) -> PydanticCustomError:
    """A model validator's error reported as ``field`` (a dotted path below the model that
    raises it) instead of ``<top level>``; ``got`` is the value echoed, if any. The line is
    ``field``'s if the file writes it, else that of the first ``related`` field it writes."""
    return PydanticCustomError(CROSS_FIELD_ERROR, "{message}",
                               {"message": message, "field": field, "got": got,
                                "related": list(related)})


def short_repr(value: Any, limit: int = MAX_GOT_CHARS) -> str:
    """``repr(value)``, abbreviated (``...``) to at most ``limit`` characters; nested and long
    containers are cut while being walked, never built in full first."""
    return clip(_REPR.repr(value), limit)


def clip(text: str, limit: int = MAX_GOT_CHARS) -> str:
    """``text`` cut to at most ``limit`` characters (``...`` marks the cut)."""
    return text if len(text) <= limit else text[: limit - 3] + "..."


def scrub_secrets(text: str) -> str:
    """``text`` with the password of every ``scheme://user:password@`` and the value of every
    credential-like query parameter (``?token=``, ``&password=``, ...) replaced by ``***``."""
    text = _USERINFO.sub(lambda m: f"{m['scheme']}{m['user']}:***@", text)
    return _QUERY_SECRET.sub(lambda m: f"{m['key']}=***", text)


def bounded_line(line: str) -> str:
    """One error line as printed: secrets scrubbed, one physical line, at most
    :data:`MAX_LINE_CHARS` characters."""
    return clip(scrub_secrets(line).replace("\r", "\\r").replace("\n", "\\n"), MAX_LINE_CHARS)


def field_part(part: Any) -> str:
    """One part of a field path, as printed (a key is user data: bounded)."""
    return clip(str(part), MAX_KEY_CHARS)


def line_of(lines: dict[tuple, int] | None, path: tuple) -> int | None:
    """The line of ``path`` in a file's line index, or of its nearest parent."""
    if not lines:
        return None
    probe = tuple(str(p) for p in path)
    while probe and probe not in lines:
        probe = probe[:-1]
    return lines.get(probe)


def where(source: str, line: int | None) -> str:
    return f"{source}:{line}" if line else source


# A union's members appear as one more loc part per member (``target_entropy.float``,
# ``target_entropy.literal['auto']``, ``env.0.dict[str,any]``): these are dropped so one bad
# value is one line. No schema field is named like a type.
_UNION_MEMBER = re.compile(r"^(float|int|str|bool|none|bytes|[a-z_]+\[.*\]|function-.*|"
                           r"constrained-.*|nullable\[.*\]|tagged-union\[.*\])$")


def format_validation_error(
    err: ValidationError,
    *,
    source: str,
    lines: dict[tuple, int] | None = None,
    prefix: str | None = None,
) -> list[str]:
    """One ``file:line: field.path: message (got value)`` line per bad value of a pydantic
    error (the members of a union collapse into one line)."""
    grouped: dict[tuple[str, ...], list[dict[str, Any]]] = {}
    for e in err.errors():
        loc = tuple(str(p) for p in e["loc"] if not _UNION_MEMBER.match(str(p)))
        if e["type"] == CROSS_FIELD_ERROR:
            ctx = e.get("ctx") or {}
            related = [loc + tuple(r.split(".")) for r in ctx.get("related", ())]
            loc += tuple(ctx["field"].split("."))
            e = {**e, "input": ctx.get("got"), "related": related}
            if e["input"] is None:
                del e["input"]
        grouped.setdefault(loc, []).append(e)
    out = []
    for loc, errs in grouped.items():
        full = ((prefix,) if prefix else ()) + loc
        field = ".".join(field_part(p) for p in full) or "<top level>"
        messages = []
        for e in errs:
            msg = e["msg"].removeprefix("Value error, ")
            if messages and msg.startswith("Input should be ") and messages[0].startswith(
                    "Input should be "):
                msg = msg.removeprefix("Input should be ")
            if msg not in messages:
                messages.append(msg)
        msg = " or ".join(messages)
        e = errs[0]
        got = ""
        if (
            all(x["type"] not in ("missing", SECRET_ERROR) for x in errs)
            and "input" in e
            and not isinstance(e["input"], dict)
        ):
            got = f" (got {short_repr(e['input'])})"
        prefixed = [((prefix,) if prefix else ()) + r for r in e.get("related", ())]
        exact = [p for p in [full, *prefixed] if lines and p in lines]
        line = lines[exact[0]] if exact else line_of(lines, full)
        out.append(f"{where(source, line)}: {field}: {msg}{got}")
    return out
