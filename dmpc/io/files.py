"""Files you can trust: atomic writes, hashes, and disk errors as one-line :class:`DmpcError`.

    atomic_write_text(path, text)     # a temp file beside ``path``, fsync, os.replace
    with disk_errors(path): ...       # PermissionError / ENOSPC / NotADirectory -> DmpcError naming path

A reader never sees a half-written file: it is either the old content or the new. Temporary
files of interrupted writes are named ``.<name>.<random>.tmp`` and :func:`clean_stale_tmp`
removes them.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import errno
import hashlib
import json
import os
import tempfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from dmpc.errors import DmpcError

_DISK_ERRNOS = {errno.ENOSPC: "disk full", errno.EROFS: "read-only file system", errno.EDQUOT: "disk quota exceeded"}


def disk_error(path: str | Path, exc: OSError) -> DmpcError:
    """The one-line error for an OSError met while writing or reading ``path``."""
    if isinstance(exc, PermissionError):
        why = "permission denied"
    elif isinstance(exc, NotADirectoryError):
        why = "a path component is a file, not a folder"
    elif isinstance(exc, IsADirectoryError):
        why = "is a folder, not a file"
    elif isinstance(exc, FileNotFoundError):
        why = "file not found"
    elif isinstance(exc, FileExistsError):
        why = "exists and is not a folder"
    else:
        why = _DISK_ERRNOS.get(exc.errno or 0, exc.strerror or type(exc).__name__)
    where = exc.filename if getattr(exc, "filename", None) else path
    return DmpcError(f"{where}: {why}")


@contextlib.contextmanager
def disk_errors(path: str | Path) -> Iterator[None]:
    """Turn an OSError raised inside the block into a one-line DmpcError naming the path."""
    try:
        yield
    except OSError as exc:
        raise disk_error(path, exc) from None


def user_path(ref: str | Path, what: str) -> Path:
    """A path the user wrote (``~`` expanded), or a one-line DmpcError naming ``what`` for an unusable one
    (a NUL byte, an unknown ``~user``)."""
    text = str(ref)
    if not text or "\x00" in text:
        raise DmpcError(f"{what}: {text!r} is not a usable path")
    try:
        return Path(text).expanduser()
    except RuntimeError as exc:  # ~nosuchuser/...
        raise DmpcError(f"{what}: {text}: {exc}") from None


def ensure_dir(path: str | Path) -> Path:
    """Create folder ``path`` (and its parents); a file in the way or no permission is a DmpcError."""
    p = Path(path)
    with disk_errors(p):
        if p.exists() and not p.is_dir():
            raise DmpcError(f"{p}: exists and is not a folder")
        p.mkdir(parents=True, exist_ok=True)
    return p


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to a temporary file next to ``path``, fsync it, then ``os.replace`` it into place."""
    path = Path(path)
    ensure_dir(path.parent)
    tmp: str | None = None
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        tmp = None
    except OSError as exc:
        raise disk_error(path, exc) from None
    finally:
        if tmp is not None and os.path.exists(tmp):
            os.unlink(tmp)


def atomic_write_text(path: str | Path, text: str) -> None:
    """:func:`atomic_write_bytes` of UTF-8 text."""
    atomic_write_bytes(path, text.encode())


def clean_stale_tmp(folder: str | Path, name: str | None = None) -> int:
    """Remove the temporary files that interrupted atomic writes left in ``folder`` (of ``name`` only, if
    given); returns how many were removed."""
    p = Path(folder)
    if not p.is_dir():
        return 0
    pattern = f".{name}.*.tmp" if name else ".*.tmp"
    n = 0
    for f in p.glob(pattern):
        with contextlib.suppress(OSError):
            f.unlink()
            n += 1
    return n


def file_sha256(path: str | Path, chunk: int = 1 << 22) -> str:
    """sha256 hex digest of a file's bytes."""
    h = hashlib.sha256()
    try:
        with open(path, "rb") as f:
            while block := f.read(chunk):
                h.update(block)
    except OSError as exc:
        raise disk_error(path, exc) from None
    return h.hexdigest()


def json_sha256(data: Any) -> str:
    """sha256 of the canonical JSON of ``data`` (sorted keys, no spaces)."""
    text = json.dumps(data, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


def utc_now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat()


def to_jsonable(value: Any) -> Any:
    """``value`` with numpy arrays/scalars, tuples, Paths and pydantic models turned into JSON types."""
    if hasattr(value, "model_dump"):
        value = value.model_dump(mode="json")
    if isinstance(value, Mapping):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return to_jsonable(value.tolist())
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value)
    if isinstance(value, Path):
        return str(value)
    if value is None or isinstance(value, (str, int, float, bool)):
        return value
    raise TypeError(f"cannot store {type(value).__name__} as JSON: {value!r}")
