"""Whole files or nothing: write to a temporary file in the same directory, fsync,
rename over the target, fsync the directory. A crash (kill -9, power) at any moment
leaves the old file or the new one, never a torn one, and no partial output."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import IO, Any


def atomic_write(path: Path, write: Callable[[IO[Any]], None], binary: bool = False, fsync: bool = True) -> None:
    """Call ``write(fh)`` on a temporary file, then put it in place of ``path``.

    ``fsync=False``: the rename alone (no torn file for a reader, nor after a killed
    process; only a power cut may lose the latest write): for state written many times a
    second."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        fh: IO[Any] = os.fdopen(fd, "wb") if binary else os.fdopen(fd, "w", newline="")
        with fh:
            write(fh)
            fh.flush()
            if fsync:
                os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    if not fsync:
        return
    dfd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dfd)
    finally:
        os.close(dfd)


def atomic_write_text(path: Path, text: str | Iterable[str], fsync: bool = True) -> None:
    """A string, or an iterable of strings written one after another (streamed)."""

    def write(fh: IO[str]) -> None:
        if isinstance(text, str):
            fh.write(text)
        else:
            for part in text:
                fh.write(part)

    atomic_write(path, write, fsync=fsync)
