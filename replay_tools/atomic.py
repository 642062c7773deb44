"""Write a file so that a reader never sees half of it: temp file, fsync, rename."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

_UMASK = os.umask(0)
os.umask(_UMASK)  # read once, at import (single-threaded): os.umask can only be read by setting it
FILE_MODE = 0o666 & ~_UMASK
"""The mode a plain ``open(path, "w")`` would give: ``mkstemp`` makes its file 0600, and the
renamed output had stayed unreadable to the other accounts (an animator, a service user)
the umask lets read it."""


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temp file in the same directory + rename).

    A crash or a full disk leaves either the old file or the new one, never a truncated
    take. Raises ``FileNotFoundError`` when the directory does not exist.
    """
    p = Path(path)
    if not p.parent.is_dir():
        raise FileNotFoundError(f"{p}: the directory {p.parent} does not exist")
    if p.is_dir():
        raise IsADirectoryError(f"{p} is a directory, not a file to write")
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent)
    except OSError as exc:  # a directory we may not write in (its error names the temp file)
        raise OSError(f"cannot write {p}: {exc.strerror or exc}") from exc
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            if hasattr(os, "fchmod"):  # POSIX; Windows files take no mode bits
                os.fchmod(fh.fileno(), FILE_MODE)
            os.fsync(fh.fileno())
        os.replace(tmp, p)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
