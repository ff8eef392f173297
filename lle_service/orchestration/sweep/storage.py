"""Where a sweep keeps its state: the storage root (a local path or s3://...), the sweep
record next to Tune's experiment folder, the driver's stop request, and sweep ids.

Nothing secret is written here: the record holds the public tracking URI, and a storage
URI with credentials in it is refused (Tune writes the storage path into its experiment
state; object-store keys belong in the environment, e.g. AWS_ACCESS_KEY_ID)."""

from __future__ import annotations

import json
import logging
import os
import time
from pathlib import Path
from typing import Any

logger = logging.getLogger(__name__)

#: What the driver records about a sweep in its Tune experiment folder.
SWEEP_FILE = "lle_sweep.json"
#: Written by an interrupted driver; running trials checkpoint and wait when they see it.
STOP_FILE = "lle_stop_request.json"
DEFAULT_STORAGE = "ray_results"


def _is_uri(path: str) -> bool:
    return "://" in path


def storage_root(storage: str | None) -> str:
    """The storage root as an absolute path or a URI (``ConfigError`` if it carries
    credentials)."""
    from lle_service.config import ConfigError
    from lle_service.redaction import has_credentials, redact_uri

    storage = storage or os.environ.get("LLE_SERVICE_STORAGE") or DEFAULT_STORAGE
    if _is_uri(storage) and has_credentials(storage):
        raise ConfigError([f"--storage {redact_uri(storage)}: credentials in a storage URI "
                           "would be written into Tune's experiment state; put them in the "
                           "environment (AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY, ...)"])
    return storage if _is_uri(storage) else str(Path(storage).expanduser().resolve())


def _fs(root: str):
    import pyarrow.fs

    if _is_uri(root):
        return pyarrow.fs.FileSystem.from_uri(root)
    return pyarrow.fs.LocalFileSystem(), root


def read_sweep_record(root: str, sweep_id: str) -> dict[str, Any] | None:
    import pyarrow.fs

    fs, base = _fs(root)
    path = f"{base.rstrip('/')}/{sweep_id}/{SWEEP_FILE}"
    if fs.get_file_info(path).type == pyarrow.fs.FileType.NotFound:
        return None
    with fs.open_input_stream(path) as f:
        return json.loads(f.read().decode())


def write_sweep_record(root: str, sweep_id: str, record: dict[str, Any]) -> None:
    fs, base = _fs(root)
    folder = f"{base.rstrip('/')}/{sweep_id}"
    fs.create_dir(folder, recursive=True)
    with fs.open_output_stream(f"{folder}/{SWEEP_FILE}") as f:
        f.write(json.dumps(record, indent=2).encode())


def latest_sweep_id(root: str, name: str) -> str | None:
    """The newest sweep id of sweep ``name`` under the storage root (ids sort by time)."""
    import pyarrow.fs

    fs, base = _fs(root)
    try:
        infos = fs.get_file_info(pyarrow.fs.FileSelector(base, allow_not_found=True))
    except (FileNotFoundError, OSError):
        return None
    ids = sorted(
        info.base_name for info in infos
        if info.type == pyarrow.fs.FileType.Directory and info.base_name.startswith(f"{name}-")
        and read_sweep_record(root, info.base_name) is not None
    )
    return ids[-1] if ids else None


def new_sweep_id(name: str) -> str:
    return f"{name}-{time.strftime('%Y%m%d-%H%M%S')}-{os.urandom(2).hex()}"


def _stop_path(root: str, sweep_id: str) -> tuple[Any, str]:
    fs, base = _fs(root)
    return fs, f"{base.rstrip('/')}/{sweep_id}/{STOP_FILE}"


def write_stop_request(root: str, sweep_id: str, signal_name: str) -> None:
    fs, path = _stop_path(root, sweep_id)
    with fs.open_output_stream(path) as f:
        f.write(json.dumps({"signal": signal_name, "time": time.time()}).encode())


def stop_requested(root: str, sweep_id: str) -> bool:
    """Whether the sweep's driver asks its trials to checkpoint and stop (one stat of
    the storage per training iteration)."""
    import pyarrow.fs

    fs, path = _stop_path(root, sweep_id)
    return fs.get_file_info(path).type != pyarrow.fs.FileType.NotFound


def clear_stop_request(root: str, sweep_id: str) -> None:
    import pyarrow.fs

    fs, path = _stop_path(root, sweep_id)
    if fs.get_file_info(path).type != pyarrow.fs.FileType.NotFound:
        fs.delete_file(path)
