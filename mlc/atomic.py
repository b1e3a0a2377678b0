"""Atomic file writes: a reader sees the old file or the new one, never half of one."""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

T = TypeVar("T")


def write_bytes_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    descriptor, temporary = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.chmod(temporary, 0o644)  # mkstemp makes 0600; outputs are meant to be shared and shipped
        with os.fdopen(descriptor, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def write_text_atomic(path: Path, text: str) -> None:
    """``write_bytes_atomic`` for UTF-8 text."""
    write_bytes_atomic(path, text.encode("utf-8"))


def publish_folder(link: Path, fill: Callable[[Path], T]) -> T:
    """Replace the folder ``link`` as a whole: ``fill(folder)`` writes the new contents into a fresh folder, which then
    takes the place of the old one in one step, so a reader sees every file of one version, never a mix (nor files
    left from an older one). Returns what ``fill`` returns.

    ``link`` is a symbolic link to ``.<name>.versions/<version>`` beside it, swapped by a rename; a plain folder
    found there (written before) is moved into the versions first. Versions before the previous one are deleted
    (the previous one stays for readers that opened it just before the swap)."""
    link = Path(link)
    versions = link.parent / f".{link.name}.versions"
    versions.mkdir(parents=True, exist_ok=True)
    folder = Path(tempfile.mkdtemp(prefix=f"{time.time_ns():020d}-", dir=versions))
    try:
        os.chmod(folder, 0o755)
        result = fill(folder)
    except BaseException:
        shutil.rmtree(folder, ignore_errors=True)
        raise
    if link.is_dir() and not link.is_symlink():
        link.rename(versions / f"{0:020d}-before")
    staged = link.parent / f".{link.name}.{folder.name}.link"
    os.symlink(os.path.relpath(folder, link.parent), staged)
    os.replace(staged, link)
    for old in sorted(versions.iterdir())[:-2]:
        shutil.rmtree(old, ignore_errors=True)
    return result
