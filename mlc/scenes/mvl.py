"""The on-disk scene format of the public multi-view layout datasets (architecture section 4).

```
<data_dir>/
  img/<frame>.jpg|.png                 equirectangular RGB, 2:1
  geometry_info/<frame>.json           {"translation": [tx,ty,tz], "quaternion": [qx,qy,qz,qw], "cam_h": h}
  labels/gt/<frame>.npz                optional: key "phi_coords", (2, W) float radians
  scene_list__<split>.json             {"<room>": ["<frame>", ...], ...}
```

Up-to-scale trajectories (monocular SLAM) are declared in the scene list under the reserved
key ``"_metadata": {"poses": "up-to-scale"}`` (default ``"metric"``), or implied by frames
without ``cam_h``: such a frame gets ``cam_h = 1.0`` (translations are then recovered in camera
heights, see :mod:`mlc.scale`). A room mixing frames with and without ``cam_h`` rejects the
ones without.

Reading validates every frame. A frame or room that breaks a rule is *rejected*: reported with
its path and a one-line reason and set aside, while the rest loads. Only a data directory that
cannot be read at all (missing, or no readable scene list) raises :class:`DataDirError`. One
frame's files (geometry in the MVL or ZInD-style keys, label) are read by :mod:`mlc.scenes.files`.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field, replace
from io import BytesIO
from pathlib import Path
from typing import Literal

import numpy as np

from mlc.atomic import write_bytes_atomic, write_text_atomic
from mlc.scenes.files import FrameGeometry, InvalidInput, read_geometry, read_label
from mlc.scenes.images import InvalidImage, check_image_bytes, decode_rgb, encode_image

FRAME_NAME = re.compile(r"[A-Za-z0-9_.-]+")
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
MIN_FRAMES_PER_ROOM = 2
METADATA_KEY = "_metadata"  # reserved key of a scene list: not a room
POSE_KINDS = ("metric", "up-to-scale")


class DataDirError(Exception):
    """The data directory itself cannot be used (missing, or no readable scene list)."""


@dataclass(frozen=True)
class Frame:
    """One validated frame: where its files are, its image size and its camera."""

    name: str
    room: str
    image_path: Path
    geometry_path: Path
    label_path: Path | None
    height: int
    width: int
    geometry: FrameGeometry

    @property
    def pose(self) -> np.ndarray:
        return self.geometry.pose

    @property
    def cam_h(self) -> float:
        return self.geometry.cam_h


@dataclass(frozen=True)
class Room:
    """A room: the unit of multi-view consistency, with at least two valid frames."""

    name: str
    frames: tuple[Frame, ...]

    @property
    def poses(self) -> np.ndarray:
        """(N, 4, 4) camera-to-world poses."""
        return np.stack([frame.pose for frame in self.frames])

    @property
    def cam_h(self) -> np.ndarray:
        """(N,) camera heights."""
        return np.array([frame.cam_h for frame in self.frames])

    @property
    def cam_h_given(self) -> bool:
        """Whether the files give the camera heights (else 1.0 stands in and the poses are up to scale)."""
        return all(frame.geometry.cam_h_given for frame in self.frames)

    def needs_scale(self, declared_up_to_scale: bool) -> bool:
        """Whether the room's translations are up to scale: declared so, or its frames give no cam_h."""
        return declared_up_to_scale or not self.cam_h_given

    def rescaled(self, scale: float) -> Room:
        """The room with every frame's translation multiplied by ``scale`` (a recovered scale, :mod:`mlc.scale`)."""
        frames = tuple(
            replace(f, geometry=replace(f.geometry, translation=f.geometry.translation * scale)) for f in self.frames
        )
        return replace(self, frames=frames)

    def with_cam_h(self, cam_h: np.ndarray) -> Room:
        """The room with its frames' camera heights replaced by ``cam_h`` ``(N,)`` (heights re-estimated,
        :mod:`mlc.camera_heights`)."""
        frames = tuple(replace(f, geometry=replace(f.geometry, cam_h=float(h))) for f, h in zip(self.frames, cam_h))
        return replace(self, frames=frames)


@dataclass(frozen=True)
class Rejection:
    """Something set aside, its path and the reason: a frame, or a whole room (``kind``)."""

    name: str
    path: str
    reason: str
    kind: Literal["frame", "room"] = "frame"

    def to_json(self) -> dict[str, str]:
        """``{"frame": name, "path", "reason"}``, or ``{"room": name, ...}`` for a rejected room."""
        return {self.kind: self.name, "path": self.path, "reason": self.reason}


@dataclass
class SceneSplit:
    """The valid rooms of one split and everything that was rejected on the way."""

    data_dir: Path
    split: str
    rooms: dict[str, Room] = field(default_factory=dict)
    rejected: list[Rejection] = field(default_factory=list)

    def report(self) -> dict:
        """The ``mlc validate`` report: valid frames per room and the rejections."""
        return {
            "rooms": {name: len(room.frames) for name, room in self.rooms.items()},
            "rejected": [rejection.to_json() for rejection in self.rejected],
        }


def scene_list_path(data_dir: Path, split: str) -> Path:
    return Path(data_dir) / f"scene_list__{split}.json"


def read_scene_list(data_dir: Path, split: str) -> dict:
    """The rooms of a split's scene list, raw (room -> listed names; no metadata); raises
    :class:`DataDirError` when it cannot be used at all."""
    scenes = _read_scene_file(data_dir, split)
    return {room: names for room, names in scenes.items() if room != METADATA_KEY}


def read_scene_metadata(data_dir: Path, split: str) -> dict:
    """The scene list's ``"_metadata"`` object (``{"poses": "metric"}`` when absent)."""
    metadata = _read_scene_file(data_dir, split).get(METADATA_KEY, {})
    path = scene_list_path(data_dir, split)
    if not isinstance(metadata, dict):
        raise DataDirError(f"{path}: {METADATA_KEY!r} must be a JSON object")
    poses = metadata.get("poses", "metric")
    if poses not in POSE_KINDS:
        raise DataDirError(
            f"{path}: {METADATA_KEY}.poses must be one of {', '.join(POSE_KINDS)}, got {json.dumps(poses)}"
        )
    return {**metadata, "poses": poses}


def _read_scene_file(data_dir: Path, split: str) -> dict:
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise DataDirError(f"{data_dir}: not a directory")
    path = scene_list_path(data_dir, split)
    if not path.is_file():
        available = sorted(p.name for p in data_dir.glob("scene_list__*.json"))
        hint = f"; found {', '.join(available)}" if available else ""
        raise DataDirError(f"{path}: no scene list for split {split!r}{hint}")
    try:
        scenes = json.loads(path.read_bytes())
    except (OSError, ValueError) as error:
        raise DataDirError(f"{path}: unreadable scene list: {error}") from error
    if not isinstance(scenes, dict):
        raise DataDirError(f"{path}: the scene list must be a JSON object of room -> frame names")
    return scenes


def read_room_labels(room: Room) -> np.ndarray:
    """The ground-truth ``phi_coords`` (N, 2, W) of a room whose frames all have labels."""
    missing = [f.name for f in room.frames if f.label_path is None]
    if missing:
        raise InvalidInput(f"room {room.name}: frames without labels: {', '.join(missing)}")
    return np.stack([read_label(f.label_path, f.width) for f in room.frames])


def _inside(path: Path, root: Path) -> bool:
    """Whether ``path`` resolves (following symlinks) to a place inside ``root``."""
    return path.resolve().is_relative_to(root)


def usable_frame_name(name: object) -> bool:
    """A frame name the format accepts: letters, digits, ``_``, ``-`` and ``.``, not only dots
    (so it can never name a parent or the folder itself)."""
    return isinstance(name, str) and FRAME_NAME.fullmatch(name) is not None and set(name) != {"."}


def validate_frame(data_dir: Path, room: str, name: object, decode_images: bool = True) -> Frame:
    """Check every rule of the format for one frame; raises ``InvalidInput`` with the reason."""
    root = Path(data_dir).resolve()
    if not isinstance(name, str) or not name:
        raise InvalidInput(f"frame names must be non-empty strings, got {json.dumps(name)}")
    if "/" in name or "\\" in name:
        raise InvalidInput("frame name contains a path separator")
    if not usable_frame_name(name):
        raise InvalidInput("frame names may use only letters, digits, '_', '-' and '.'")
    images = [root / "img" / f"{name}{suffix}" for suffix in IMAGE_SUFFIXES]
    image_path = next((p for p in images if p.is_file()), None)
    if image_path is None:
        raise InvalidInput("missing image img/<frame>.jpg or .png")
    geometry_path = root / "geometry_info" / f"{name}.json"
    label_path = root / "labels" / "gt" / f"{name}.npz"
    for path in (image_path, geometry_path, label_path):
        if path.exists() and not _inside(path, root):
            raise InvalidInput(f"{path.relative_to(root)} links outside the data directory")
    if not geometry_path.is_file():
        raise InvalidInput("missing geometry_info/<frame>.json")
    try:
        data = image_path.read_bytes()
        height, width = check_image_bytes(data)
        if decode_images:
            decode_rgb(data)
    except OSError as error:
        raise InvalidInput(f"cannot read image: {error.strerror or error}") from error
    except InvalidImage as error:
        raise InvalidInput(str(error)) from error
    geometry = read_geometry(geometry_path)
    has_label = label_path.is_file()
    if has_label:
        read_label(label_path, width)
    return Frame(
        name=name,
        room=room,
        image_path=image_path,
        geometry_path=geometry_path,
        label_path=label_path if has_label else None,
        height=height,
        width=width,
        geometry=geometry,
    )


def _rejected_path(data_dir: Path, name: object) -> str:
    """The path to report for a rejected frame: its image if the name is usable, else the scene list entry."""
    if usable_frame_name(name):
        return str(Path(data_dir) / "img" / name)
    return f"{data_dir}/img/{name!r}"


def first_listing(scenes: dict) -> dict[str, str]:
    """The room that lists each frame name first; a later listing elsewhere is a duplicate."""
    owner: dict[str, str] = {}
    for room_name, names in scenes.items():
        for name in names if isinstance(names, list) else []:
            if isinstance(name, str):
                owner.setdefault(name, room_name)
    return owner


def listed_elsewhere(names: object, owner: dict[str, str], room: str) -> list[str]:
    """The frame names of ``room`` that another room lists first (``owner``: :func:`first_listing`): its duplicates."""
    return (
        sorted(name for name in names if isinstance(name, str) and owner.get(name, room) != room)
        if isinstance(names, list)
        else []
    )


def owned_by(names: object, owner: dict[str, str]) -> dict[str, str]:
    """The part of ``owner`` (:func:`first_listing`) that :func:`load_room` reads for a room listing ``names``."""
    return (
        {name: owner[name] for name in names if isinstance(name, str) and name in owner}
        if isinstance(names, list)
        else {}
    )


def load_room(
    data_dir: Path, split: str, room_name: str, names: object, owner: dict[str, str], decode_images: bool = True
) -> tuple[Room | None, list[Rejection]]:
    """Validate one room of a split's scene list; ``owner`` is :func:`first_listing` of the whole list.

    Returns the room (None when fewer than two frames are valid, the room then being rejected
    too) and the rejections on the way.
    """
    data_dir = Path(data_dir)
    list_path = str(scene_list_path(data_dir, split))
    if not isinstance(names, list):
        return None, [Rejection(room_name, list_path, "room entry must be a list of frame names", kind="room")]
    frames: list[Frame] = []
    rejected: list[Rejection] = []
    elsewhere = set(listed_elsewhere(names, owner, room_name))
    taken: set[str] = set()
    for name in names:
        if isinstance(name, str) and (name in elsewhere or name in taken):
            first = owner[name] if name in elsewhere else room_name
            rejected.append(
                Rejection(name, _rejected_path(data_dir, name), f"duplicate frame (already listed in room {first})")
            )
            continue
        try:
            frames.append(validate_frame(data_dir, room_name, name, decode_images))
            taken.add(name)
        except InvalidInput as error:
            rejected.append(Rejection(str(name), _rejected_path(data_dir, name), str(error)))
    if not all(f.geometry.cam_h_given for f in frames) and any(f.geometry.cam_h_given for f in frames):
        # Heights in two kinds of units cannot be lifted together: keep the frames that give them.
        rejected += [
            Rejection(f.name, _rejected_path(data_dir, f.name), "no cam_h, while other frames of the room give it")
            for f in frames
            if not f.geometry.cam_h_given
        ]
        frames = [f for f in frames if f.geometry.cam_h_given]
    if len(frames) < MIN_FRAMES_PER_ROOM:
        reason = f"room has {len(frames)} valid frame(s); multi-view consistency needs at least {MIN_FRAMES_PER_ROOM}"
        return None, [*rejected, Rejection(room_name, list_path, reason, kind="room")]
    return Room(name=room_name, frames=tuple(frames)), rejected


def load_split(data_dir: Path, split: str = "training", decode_images: bool = True) -> SceneSplit:
    """Validate and load one split. Bad frames and rooms are rejected with reasons; the rest loads."""
    data_dir = Path(data_dir)
    scenes = read_scene_list(data_dir, split)
    owner = first_listing(scenes)
    result = SceneSplit(data_dir=data_dir, split=split)
    for room_name, names in scenes.items():
        room, rejected = load_room(data_dir, split, room_name, names, owner, decode_images)
        result.rejected.extend(rejected)
        if room is not None:
            result.rooms[room_name] = room
    return result


def write_frame(
    data_dir: Path,
    name: str,
    image_rgb: np.ndarray,
    geometry: FrameGeometry,
    phi_coords: np.ndarray | None = None,
    suffix: str = ".jpg",
) -> None:
    """Write one frame's image, geometry and optional label, each file atomically."""
    if not usable_frame_name(name):
        raise ValueError(f"invalid frame name {name!r}")
    data_dir = Path(data_dir)
    write_bytes_atomic(data_dir / "img" / f"{name}{suffix}", encode_image(image_rgb, suffix))
    write_text_atomic(data_dir / "geometry_info" / f"{name}.json", json.dumps(geometry.to_json()))
    if phi_coords is not None:
        buffer = BytesIO()
        np.savez_compressed(buffer, phi_coords=np.asarray(phi_coords, dtype=np.float32))
        write_bytes_atomic(data_dir / "labels" / "gt" / f"{name}.npz", buffer.getvalue())


def write_scene_list(data_dir: Path, split: str, rooms: dict[str, list[str]], metadata: dict | None = None) -> None:
    """Write ``scene_list__<split>.json`` atomically, with its ``"_metadata"`` object when given."""
    scenes = {METADATA_KEY: metadata, **rooms} if metadata else rooms
    write_text_atomic(scene_list_path(data_dir, split), json.dumps(scenes, indent=1))
