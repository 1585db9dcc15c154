"""File I/O shared by every stage: atomic writes, checksums, and reads that name the file.

Every file a stage writes appears whole or not at all: it is written to a temp file beside its
target, fsynced and renamed over it. A failed write removes its temp file; one left by a killed
process (`.<name>.tmp<pid>`) is swept by `sweep_temp_files` on the next run. A full or read-only
disk becomes a `FileError` naming the path instead of a traceback.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import shutil
from pathlib import Path

TEMP_GLOB = ".*.tmp*"


class FileError(RuntimeError):
    """A file that cannot be read or written; the message names it and says what to do."""


def _os_message(path: Path, e: OSError) -> str:
    why = {errno.ENOSPC: "the disk is full", errno.EROFS: "the file system is read-only",
           errno.EACCES: "permission denied",
           errno.ENOTDIR: "a parent of it is a regular file, not a directory",
           errno.EDQUOT: "the disk quota is exceeded"}.get(e.errno, e.strerror or str(e))
    return f"cannot write {path}: {why}"


def temp_path(path: Path) -> Path:
    return path.with_name(f".{path.name}.tmp{os.getpid()}")


@contextlib.contextmanager
def atomic_write(path, mode: str = "w"):
    """`with atomic_write(p) as f:` writes f to a temp file, then fsyncs and renames it to p.
    On any error the temp file is removed and p is left as it was. A p that exists and is not a
    regular file (a device such as /dev/null, a FIFO) is written in place."""
    path = Path(path)
    if path.exists() and not path.is_file():      # /dev/null, a FIFO: a rename would replace the node
        with _direct_write(path, mode) as f:
            yield f
        return
    tmp = temp_path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(tmp, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        _discard(tmp)
        raise FileError(_os_message(path, e)) from e
    except BaseException:
        _discard(tmp)
        raise


@contextlib.contextmanager
def _direct_write(path: Path, mode: str):
    try:
        with open(path, mode) as f:
            yield f
    except OSError as e:
        raise FileError(_os_message(path, e)) from e


def _discard(tmp: Path) -> None:
    """Remove a failed write's temp file; on a read-only disk there is none to remove, and the
    removal's own error must not hide the write's."""
    with contextlib.suppress(OSError):
        tmp.unlink(missing_ok=True)


def write_json_atomic(path, obj) -> None:
    with atomic_write(path) as f:
        json.dump(obj, f, indent=1, sort_keys=True)


def write_text_atomic(path, text: str) -> None:
    with atomic_write(path) as f:
        f.write(text)


def sweep_temp_files(directory) -> list[Path]:
    """Remove the temp files (and temp shard directories) a killed writer left in `directory`."""
    directory = Path(directory)
    if not directory.is_dir():
        return []
    stale = list(directory.glob(TEMP_GLOB))
    for p in stale:
        shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
    return stale


def sha256_file(path, bufsize: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(bufsize):
            h.update(chunk)
    return h.hexdigest()


def read_json(path, what: str = "file", error=FileError):
    """The parsed JSON of `path`; a missing, unreadable or truncated file raises `error` naming
    it (`what` says which kind of file, e.g. "run metrics")."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError as e:
        raise error(f"{what} {path} does not exist") from e
    except (OSError, UnicodeDecodeError) as e:
        raise error(f"{what} {path} cannot be read: {e}") from e
    try:
        return json.loads(text)
    except ValueError as e:
        raise error(f"{what} {path} is not valid JSON (truncated or corrupted?): {e}") from e


def ensure_dir(path) -> Path:
    """mkdir -p with a message (not a traceback) when the path cannot be a directory."""
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except FileExistsError as e:
        raise FileError(f"cannot create directory {path}: a file of that name exists") from e
    except OSError as e:
        raise FileError(_os_message(path, e)) from e
    return path
