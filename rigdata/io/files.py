"""Bounded file reading, and the hashing shared by the stage records, the shards and their checks.

Every file rigdata reads goes through :func:`open_regular`: only regular files (a device such
as ``/dev/zero``, a FIFO or a socket is refused before a byte is read, so nothing can block or
stream forever), and :func:`read_limited` never reads more than its limit (a file over it is
refused, naming it and the limit).
"""

from __future__ import annotations

import hashlib
import os
import stat
from pathlib import Path
from typing import BinaryIO

from rigdata.errors import InputError

__all__ = ["sha256_file", "open_regular", "read_limited", "JSON_LIMIT", "TEXT_LIMIT", "IMAGE_LIMIT"]

#: the largest JSON document rigdata reads (manifests, records, calibrations, indexes), bytes
JSON_LIMIT = 64 << 20
#: the largest pipeline TOML or other settings file, bytes
TEXT_LIMIT = 4 << 20
#: the largest image file (PNG) rigdata reads, bytes
IMAGE_LIMIT = 512 << 20


def open_regular(path: str | Path) -> BinaryIO:
    """Open ``path`` for binary reading if it is a regular file (links are followed, then the
    target is checked). A FIFO is opened non-blocking, so the check never waits on a writer.
    Raises :class:`InputError` naming the file otherwise."""
    path = Path(path)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise InputError("file not found", path) from None
    except IsADirectoryError:
        raise InputError("is a folder, not a file", path) from None
    except OSError as e:
        raise InputError(f"cannot open: {e.strerror or e}", path) from None
    try:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            kind = (
                "a folder"
                if stat.S_ISDIR(mode)
                else "a FIFO (named pipe)"
                if stat.S_ISFIFO(mode)
                else "a device"
                if stat.S_ISCHR(mode) or stat.S_ISBLK(mode)
                else "a socket"
                if stat.S_ISSOCK(mode)
                else "not a regular file"
            )
            raise InputError(
                f"is {kind}, not a regular file: rigdata reads only regular files", path
            )
        os.set_blocking(fd, True)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def read_limited(path: str | Path, limit: int, what: str = "file") -> bytes:
    """The bytes of the regular file ``path``, refused with :class:`InputError` when it holds
    more than ``limit`` bytes (never more than ``limit + 1`` bytes are read)."""
    with open_regular(path) as f:
        data = f.read(limit + 1)
    if len(data) > limit:
        raise InputError(
            f"{what} is larger than rigdata's limit of {limit / 2**20:.0f} MiB: refused before reading it",
            path,
        )
    return data


def sha256_file(path: str | Path, chunk: int = 1 << 22) -> str:
    """Hex sha256 of a regular file's bytes."""
    h = hashlib.sha256()
    with open_regular(path) as f:
        while b := f.read(chunk):
            h.update(b)
    return h.hexdigest()
