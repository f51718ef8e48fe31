"""Atomic file writes: every result, index, table and checkpoint the platform writes goes through here, so a
crash, a SIGKILL or a full disk leaves the previous file (or none), never a truncated one."""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import IO, Iterator


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "wb", encoding: str | None = None) -> Iterator[IO]:
    """Open a temporary file next to ``path`` for writing; on a clean exit fsync it and ``os.replace`` it over ``path``.

    The folder is created if missing. On any exception the temporary file is removed and ``path`` is untouched;
    a process killed inside the block leaves at most a ``.<name>.*.tmp`` file beside it, never a partial ``path``.
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_open: mode must be 'w' or 'wb', got {mode!r}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600 files; give the usual permissions
        with os.fdopen(fd, mode, encoding=encoding) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    with contextlib.suppress(OSError):  # make the rename itself durable (not possible on every filesystem)
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` via a temporary file in the same folder, fsync, then ``os.replace``.

    The folder is created if missing; on any failure the temporary file is removed and ``path`` is untouched.
    Returns ``path`` as a :class:`~pathlib.Path`.
    """
    with atomic_open(path, "w", encoding="utf-8") as f:
        f.write(text)
    return Path(path)


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (as :func:`write_text_atomic`); returns ``path`` as a Path."""
    with atomic_open(path, "wb") as f:
        f.write(data)
    return Path(path)


__all__ = ["atomic_open", "write_bytes_atomic", "write_text_atomic"]
