"""Inputs must be regular files: a FIFO, socket or device as an input would block or read forever.

Every file a command reads (image, model, checkpoint, dataset file) goes through ``regular_file``
before anything opens it; readers that open the file themselves use ``open_regular_file``, which
also checks what it opened, so that a path swapped for a FIFO after the check cannot hang them.
"""

from __future__ import annotations

import hashlib
import os
import stat
from pathlib import Path
from typing import BinaryIO

from rtd_edge.errors import InputError

_KINDS = (
    (stat.S_ISDIR, "is a folder"),
    (stat.S_ISFIFO, "is a FIFO (named pipe), not a regular file"),
    (stat.S_ISSOCK, "is a socket, not a regular file"),
    (stat.S_ISCHR, "is a character device, not a regular file"),
    (stat.S_ISBLK, "is a block device, not a regular file"),
)


class NotARegularFile(InputError):
    """``path: problem``; ``problem`` alone is there for callers that word the line their own way."""

    def __init__(self, path: Path, problem: str):
        super().__init__(f"{path}: {problem}")
        self.problem = problem


def regular_file(path: str | os.PathLike, what: str = "file") -> Path:
    """``path`` if it is a regular file after following symlinks; else NotARegularFile.

    ``what`` names the expected input where it is missing ("no such model file").
    """
    path = Path(path)
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        raise NotARegularFile(path, f"no such {what}") from None
    except OSError as err:
        raise NotARegularFile(path, err.strerror or str(err)) from None
    _check_mode(path, mode)
    return path


def open_regular_file(path: str | os.PathLike, what: str = "file") -> BinaryIO:
    """``path`` opened for reading in binary, refused as ``regular_file`` refuses.

    Opened without blocking, so a FIFO put in the file's place after the check is seen by
    fstat rather than waited on.
    """
    path = regular_file(path, what)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except OSError as err:
        raise NotARegularFile(path, err.strerror or str(err)) from None
    try:
        _check_mode(path, os.fstat(fd).st_mode)
        os.set_blocking(fd, True)
    except BaseException:
        os.close(fd)
        raise
    return os.fdopen(fd, "rb")


def _check_mode(path: Path, mode: int) -> None:
    if stat.S_ISREG(mode):
        return
    raise NotARegularFile(path, next((words for test, words in _KINDS if test(mode)), "is not a regular file"))


def content_key(stat: os.stat_result) -> tuple[int, ...]:
    """What identifies a file's bytes on disk, for a cache of what was checked of them in this process: (device,
    inode, size, mtime, ctime); any write to the file changes its mtime and ctime, and so its key."""
    return (stat.st_dev, stat.st_ino, stat.st_size, stat.st_mtime_ns, stat.st_ctime_ns)


def sha256_of(path: str | os.PathLike) -> str:
    """The SHA-256 of a file's bytes, read in 1 MiB chunks (memory stays flat whatever the file's size)."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()
