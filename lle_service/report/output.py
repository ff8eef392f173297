"""Where ``report`` and ``attention`` write: an ``--out`` folder from which they never delete
anything they did not write (docs/security.md).

``check_out_dir`` runs before any work and refuses, with one line, an ``--out`` that is not
a folder (a file, a pipe, a link to one) and a non-empty folder without our manifest. The
command then builds its output in a fresh staging folder beside ``--out``
(``staged_output``), logs it to MLflow from there (so only its own files are uploaded), and
``publish`` moves it in:

* ``--out`` does not exist: the staging folder is renamed to it;
* ``--out`` is empty, or holds the manifest (``.lle-service-manifest.json``) an earlier run
  of these commands wrote there: the files that manifest lists are removed, the new ones
  moved in, and the manifest rewritten; every other file stays.

Before anything is removed, every new file's path is checked: one that exists in ``--out``
without being listed in the manifest, or that would be reached through a symlink or a
non-folder, is refused (nothing changed, the staging folder deleted). A manifest entry that is
absolute or climbs out of ``--out`` (``..``) is refused too.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path, PurePosixPath
from typing import Iterator

MANIFEST = ".lle-service-manifest.json"


class OutputError(ValueError):
    """An --out folder the command refuses to write into (one line)."""


def _entries(out: Path) -> list[str]:
    """The manifest's files of ``out`` ([] for an empty folder); OutputError if ``out``
    holds other things and no manifest, or the manifest is not ours."""
    names = os.listdir(out)
    if not names:
        return []
    if MANIFEST not in names:
        raise OutputError(f"--out {out}: the folder is not empty and was not written by "
                          f"lle-service (no {MANIFEST}); choose a new or empty folder "
                          "(nothing was changed)")
    path = out / MANIFEST
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        files = data["files"]
        if not isinstance(files, list) or not all(isinstance(f, str) for f in files):
            raise TypeError
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError):
        raise OutputError(f"--out {out}: {MANIFEST} is not an lle-service manifest; choose "
                          "another folder (nothing was changed)") from None
    for name in files:
        rel = PurePosixPath(name)
        if rel.is_absolute() or ".." in rel.parts or not rel.parts or name != rel.as_posix():
            raise OutputError(f"--out {out}: {MANIFEST} lists {name[:200]!r}, a path outside "
                              "the folder; refusing it (nothing was changed)")
    return files


def check_out_dir(out: Path) -> None:
    """One line (OutputError) for an --out this command will not write into, before any
    work is done; nothing is created."""
    if out.is_symlink() and not out.exists():
        raise OutputError(f"--out {out}: a dangling symlink")
    if out.exists():
        if not out.is_dir():
            raise OutputError(f"--out {out}: is a file, not a folder; choose a folder")
        _entries(out)
        return
    parent = next((p for p in out.parents if p.exists()), None)
    if parent is not None and not parent.is_dir():
        raise OutputError(f"--out {out}: {parent} is a file, not a folder")


def _files(root: Path) -> list[str]:
    return sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file())


def _blocked(out: Path, rel: str, ours: set[str]) -> bool:
    """Whether writing ``out/rel`` would replace something we did not write or go through
    a symlink or a non-folder."""
    path = out
    parts = PurePosixPath(rel).parts
    for part in parts[:-1]:
        path = path / part
        if path.is_symlink() or (path.exists() and not path.is_dir()):
            return True
    dest = out / rel
    if dest.is_symlink():
        return True
    return dest.exists() and (rel not in ours or not dest.is_file())


def publish(staging: Path, out: Path, command: str) -> list[Path]:
    """Move the files of ``staging`` into ``out`` (see the module doc); returns their
    final paths."""
    new = _files(staging)
    if not out.exists():
        out.parent.mkdir(parents=True, exist_ok=True)
        os.rename(staging, out)
    else:
        old = _entries(out)
        ours = set(old)
        blocked = [rel for rel in new if _blocked(out, rel, ours)]
        if blocked:
            raise OutputError(f"--out {out}: would overwrite {out / blocked[0]}, which "
                              "lle-service did not write there; choose another folder "
                              "(nothing was changed)")
        for rel in old:  # only regular files we listed; links and folders are not ours
            path = out / rel
            if path.is_file() and not path.is_symlink() and rel not in new:
                path.unlink()
        for rel in sorted({str(PurePosixPath(r).parent) for r in old}, key=len, reverse=True):
            folder = out / rel
            if rel != "." and folder.is_dir() and not folder.is_symlink() and not any(
                    folder.iterdir()):
                folder.rmdir()  # emptied by removing our files above
        for rel in new:
            (out / rel).parent.mkdir(parents=True, exist_ok=True)
            os.replace(staging / rel, out / rel)
    (out / MANIFEST).write_text(json.dumps({"command": command, "files": new}, indent=2))
    return [out / rel for rel in new]


@contextmanager
def staged_output(out: Path, command: str) -> Iterator[Path]:
    """A fresh folder to build the output in; published to ``out`` when the block ends
    without an error, deleted in any case (it is ours: created here)."""
    check_out_dir(out)
    base = next(p for p in (out.parent, *out.parents) if p.exists())
    staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.lle-tmp-", dir=base))
    try:
        yield staging
        publish(staging, out, command)
    finally:
        if staging.exists():
            shutil.rmtree(staging)
