"""What identifies a room's files: its content fingerprint (every byte, for cache keys) and its stamp (sizes and
modification times, for noticing a change without reading the images)."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterator
from pathlib import Path

from mlc.scenes.mvl import IMAGE_SUFFIXES, usable_frame_name


def room_fingerprint(data_dir: Path, names: object) -> str:
    """SHA-256 of everything validation reads for a room: the names and each frame's image, geometry and label bytes.

    A file that is missing or unreadable contributes a marker instead, so the fingerprint is
    defined for any scene-list entry (and changes when the file appears).
    """
    root = Path(data_dir)
    digest = hashlib.sha256(json.dumps(names, sort_keys=True).encode())
    for path in room_files(root, names):
        digest.update(str(path.relative_to(root)).encode())
        try:
            digest.update(hashlib.sha256(path.read_bytes()).digest())
        except OSError:
            digest.update(b"missing")
    return digest.hexdigest()


def room_files(root: Path, names: object) -> Iterator[Path]:
    """Every file a room's validation may read, present or not: each usable name's images, geometry and label."""
    for name in names if isinstance(names, list) else []:
        if usable_frame_name(name):
            yield from (root / "img" / f"{name}{suffix}" for suffix in IMAGE_SUFFIXES)
            yield root / "geometry_info" / f"{name}.json"
            yield root / "labels" / "gt" / f"{name}.npz"


def room_stamp(data_dir: Path, names: object) -> str:
    """SHA-256 of the names and each listed file's size and modification time: what tells a watcher, without reading
    the images, that a room changed (frames added, an image replaced or finished copying) since a run read it.

    :func:`room_fingerprint` reads every byte, which is right for a cache key and too slow for a
    folder looked at every 30 s."""
    root = Path(data_dir)
    digest = hashlib.sha256(json.dumps(names, sort_keys=True).encode())
    for path in room_files(root, names):
        try:
            status = path.stat()
            digest.update(f"{path.relative_to(root)} {status.st_size} {status.st_mtime_ns}".encode())
        except OSError:
            digest.update(f"{path.relative_to(root)} missing".encode())
    return digest.hexdigest()
