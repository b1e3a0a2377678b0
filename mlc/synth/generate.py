"""Write a synthetic multi-view dataset in the MVL layout, with exact ground truth.

Each room is drawn from its own random stream (``seed``, room index, domain: :func:`room_stream`),
so a dataset is deterministic for a seed, room k is the same whatever the number of rooms, and a
seed never gives another domain's rooms (a model pre-trained on source rooms of a seed is never
tested on its own footprints in the target domain). A seed gives the same rooms in every split, so
two splits of one dataset with the same domain and seed are refused. Cameras stand at
random positions at least 0.5 m from walls and 0.4 m from furniture, with random yaw and a
camera height of 1.2-1.8 m. Labels are the exact boundaries of the nearest wall per column.
``pose_noise_m`` perturbs the *written* horizontal positions of a ``pose_noise_fraction`` of
the frames (the images and labels keep the true ones), and ``pose_scale`` multiplies the
written translations, as monocular SLAM would leave them; ``cam_h`` stays metric, and the
scene list then declares its poses up to scale.

Real capture conditions (issue 26), each off by default and each drawn from a stream of its own
(:func:`condition_stream`), so that turning one on leaves the others' draws as they were:
``placement="walk"`` puts the frames along one continuous walk (steps of 0.2-0.6 m, a smoothly
turning heading that the camera's yaw follows, one carrying height with a centimetre of bob:
:func:`mlc.synth.layout.walk_camera_positions`); ``clutter`` lines that share of the walls with
furniture (:func:`mlc.synth.furnishings.add_clutter`; the labels stay amodal); ``doorways`` opens that
many walls onto a space beyond, seen through the opening (:func:`mlc.synth.furnishings.add_doorways`;
the label is the closed room); ``cam_h_error`` is the relative error of the written camera
heights; ``drift`` and ``drift_deg`` make the written trajectory drift as SLAM's does
(:func:`mlc.synth.capture.drifted_trajectory`); ``tilt_deg`` tilts each image by up to that pitch
and roll while its pose says upright (:func:`mlc.upright.rotate_panorama`). Images change
only with the placement, the clutter, the doorways and the tilt; labels are always the exact,
upright, closed room.

Each room is centred on the world's origin unless ``building`` is set: then the rooms of the
call stand side by side as in one building, ``ROOMS_PER_ROW`` to a row along x and the rows
along z, a wall's thickness apart (:func:`building_offset`), so that their footprints make a
floor plan. Only the written translations move; images and labels are the same.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path
from typing import Callable, Literal

import numpy as np

from mlc.geometry import pose_matrix, rotation_to_quaternion, yaw_rotation
from mlc.scenes.files import FrameGeometry
from mlc.scenes.mvl import read_scene_list, read_scene_metadata, scene_list_path, write_frame, write_scene_list
from mlc.synth.capture import drifted_trajectory
from mlc.synth.furnishings import add_clutter, add_doorways
from mlc.synth.layout import NoCameraPlace, footprint_boundaries, sample_camera_positions, walk_camera_positions
from mlc.synth.render import render_panorama
from mlc.synth.rooms import Domain, RoomSpec, random_room
from mlc.upright import rotate_panorama, tilt_rotation

CAM_H_RANGE_M = (1.2, 1.8)
# The last word of a room's stream. numpy pads a seed shorter than four words with zeros, so the
# source domain's stream 0 is (seed, room) as before the domains had streams of their own: the
# shipped checkpoint's training rooms are still the ones its recorded commands generate.
DOMAIN_STREAMS: dict[str, int] = {"source": 0, "target": 1, "nonconvex": 2, "shifted": 3}
# The word after the domain in a condition's stream (the room's own stream has none).
CONDITION_STREAMS: dict[str, int] = {"pose_noise": 1, "cam_h_error": 2, "drift": 3, "tilt": 4, "doorways": 5}
Placement = Literal["scattered", "walk"]
PLACEMENTS: tuple[str, ...] = ("scattered", "walk")
WALK_BOB_M = 0.01  # the carrying height's frame-to-frame wobble on a walk


@dataclass(frozen=True)
class SynthConfig:
    """What ``mlc synth`` generates."""

    domain: Domain = "source"
    rooms: int = 4
    views: int = 6
    height: int = 256
    seed: int = 0
    split: str = "training"
    pose_noise_m: float = 0.0
    pose_scale: float = 1.0
    pose_noise_fraction: float = 1.0
    building: bool = False
    placement: Placement = "scattered"
    clutter: float = 0.0  # share of the wall length lined with furniture
    doorways: int = 0  # openings per room onto the space beyond (fewer where the walls leave no place)
    cam_h_error: float = 0.0  # relative std of the written camera heights
    drift: float = 0.0  # std of each step's written displacement error, relative to the step's length
    drift_deg: float = 0.0  # std of the written heading's error, in degrees per metre walked
    tilt_deg: float = 0.0  # each image's pitch and roll are drawn in [-tilt_deg, tilt_deg]

    def __post_init__(self) -> None:
        if self.rooms < 1:
            raise ValueError(f"rooms must be at least 1, got {self.rooms}")
        if self.views < 2:  # a room is multi-view: validation rejects one of fewer frames
            raise ValueError(
                f"views must be at least 2 (multi-view consistency needs two frames of a room), got {self.views}"
            )
        if self.height < 8 or self.height % 2:
            raise ValueError(f"height must be an even number of at least 8 rows, got {self.height}")
        if self.pose_noise_m < 0 or not self.pose_scale > 0 or not 0 <= self.pose_noise_fraction <= 1:
            raise ValueError("pose_noise_m must be >= 0, pose_scale > 0 and pose_noise_fraction in [0, 1]")
        if self.placement not in PLACEMENTS:
            raise ValueError(f"placement must be one of {', '.join(PLACEMENTS)}, got {self.placement!r}")
        if self.doorways < 0:
            raise ValueError(f"doorways must be at least 0, got {self.doorways}")
        if not 0 <= self.clutter <= 1:
            raise ValueError(f"clutter must be a share of the wall length in [0, 1], got {self.clutter}")
        if not 0 <= self.cam_h_error < 0.5 or self.drift < 0 or self.drift_deg < 0 or not 0 <= self.tilt_deg <= 10:
            raise ValueError(
                "cam_h_error must be in [0, 0.5), drift and drift_deg at least 0, and tilt_deg in [0, 10] degrees"
            )


# Realistic values of the capture conditions together (``mlc synth --preset real-capture``): a video
# walk, two doorways or openings per room onto the space beyond, camera heights fitted to the floor
# plane (3%), SLAM drift (2% of each step, 1 degree per metre) and gravity alignment left 2 degrees
# off. No clutter is added: the target rooms' own furniture already hides the wall's foot in about
# 30% of the floor-boundary columns (mlc.synth.layout.occluded_floor_columns), more than the 10-25%
# of furnished real rooms.
PRESETS: dict[str, dict[str, float | str]] = {
    "real-capture": {
        "placement": "walk",
        "doorways": 2,
        "cam_h_error": 0.03,
        "drift": 0.02,
        "drift_deg": 1.0,
        "tilt_deg": 2.0,
    }
}
CONDITION_FIELDS = ("placement", "clutter", "doorways", "cam_h_error", "drift", "drift_deg", "tilt_deg")
# Each condition's off value: its SynthConfig default.
CONDITIONS_OFF: dict[str, float | str] = {f.name: f.default for f in fields(SynthConfig) if f.name in CONDITION_FIELDS}


def with_preset(conditions: dict[str, float | str], preset: str | None) -> dict[str, float | str]:
    """``preset``'s capture conditions (none when ``preset`` is None), each replaced by the one in
    ``conditions`` where that one is not off: options given beside a preset win."""
    if preset is not None and preset not in PRESETS:
        raise ValueError(f"preset must be one of {', '.join(PRESETS)}, got {preset!r}")
    chosen = {**CONDITIONS_OFF, **(PRESETS[preset] if preset else {})}
    return {**chosen, **{key: value for key, value in conditions.items() if value != CONDITIONS_OFF[key]}}


REDRAWS = 20
ROOMS_PER_ROW = 4
WALL_M = 0.25  # between the bounding boxes of neighbouring rooms of a building


@dataclass
class BuildingLayout:
    """Where the next room of a building goes: rooms fill rows of ``ROOMS_PER_ROW`` along x, the rows grow along z."""

    x: float = 0.0
    z: float = 0.0
    row_depth: float = 0.0
    in_row: int = 0

    def place(self, footprint_xz: np.ndarray) -> np.ndarray:
        """The offset ``(x, z)`` that moves a room's footprint to its place: its bounding box's
        lower corner at the row's cursor. Depends only on the rooms placed before it."""
        if self.in_row == ROOMS_PER_ROW:
            self.x, self.z, self.row_depth, self.in_row = 0.0, self.z + self.row_depth + WALL_M, 0.0, 0
        low, high = footprint_xz.min(axis=0), footprint_xz.max(axis=0)
        offset = np.array([self.x, self.z]) - low
        self.x += float(high[0] - low[0]) + WALL_M
        self.row_depth = max(self.row_depth, float(high[1] - low[1]))
        self.in_row += 1
        return offset


def room_with_cameras(
    domain: Domain, views: int, rng: np.random.Generator, placement: Placement = "scattered", clutter: float = 0.0
) -> tuple[RoomSpec, np.ndarray, np.ndarray | None]:
    """A random furnished room (with ``clutter`` of its walls lined), ``views`` camera positions
    ``(views, 2)`` in it, and, on a walk, the heading ``(views,)`` of each step (None when scattered).

    A footprint with no place for a camera (drawn too thin, or filled by its furniture: about one
    target-domain room in a hundred) is redrawn from the same stream, so a seed always gives a
    room, the same one every time, and rooms that fit at once are unchanged by the redraw rule."""
    for _ in range(REDRAWS):
        spec = add_clutter(random_room(domain, rng), clutter, rng)
        obstacles = tuple(b.footprint_xz for b in spec.furniture)
        try:
            if placement == "walk":
                return spec, *walk_camera_positions(spec.footprint_xz, views, rng, obstacles=obstacles)
            return spec, sample_camera_positions(spec.footprint_xz, views, rng, obstacles=obstacles), None
        except NoCameraPlace:
            continue
    raise NoCameraPlace(f"no {domain} room with a place for {views} cameras in {REDRAWS} draws")


def room_stream(domain: Domain, seed: int, index: int) -> np.random.Generator:
    """The random stream of room ``index`` of ``domain`` and ``seed``: its footprint, cameras and images."""
    if domain not in DOMAIN_STREAMS:
        raise ValueError(f"domain must be one of {', '.join(DOMAIN_STREAMS)}, got {domain!r}")
    return np.random.default_rng([seed, index, DOMAIN_STREAMS[domain]])


def condition_stream(domain: Domain, seed: int, index: int, condition: str) -> np.random.Generator:
    """The stream of room ``index``'s ``condition`` (a key of ``CONDITION_STREAMS``), apart from
    :func:`room_stream` and from the other conditions', so that a dataset with it and one without
    show the same rooms, and each condition draws the same whatever else is on."""
    return np.random.default_rng([seed, index, DOMAIN_STREAMS[domain], CONDITION_STREAMS[condition]])


def room_name(config: SynthConfig, index: int) -> str:
    """``<scene>_<version>_room<k>``, the public datasets' naming."""
    return f"{config.domain}-{config.split}-s{config.seed}_0_room{index}"


def refuse_repeated_rooms(out_dir: Path, config: SynthConfig) -> None:
    """Raise ValueError when another split of ``out_dir`` holds rooms of ``config``'s domain and seed:
    they are the rooms this call would write, and a test split that repeats the training rooms
    measures nothing. A scene list that cannot be read raises DataDirError."""
    for path in sorted(Path(out_dir).glob("scene_list__*.json")):
        split = path.name.removeprefix("scene_list__").removesuffix(".json")
        rooms = read_scene_list(out_dir, split)  # a corrupt list (DataDirError) stops the call before any frame
        repeated = f"{config.domain}-{split}-s{config.seed}_0_room"
        if split != config.split and any(name.startswith(repeated) for name in rooms):
            raise ValueError(
                f"split {split!r} of {out_dir} already holds {config.domain} rooms of seed {config.seed}, the rooms"
                f" split {config.split!r} would get: use another seed"
            )


def generate_dataset(
    out_dir: Path, config: SynthConfig, progress: Callable[[int], None] | None = None
) -> dict[str, list[str]]:
    """Render ``config.rooms`` rooms of ``config.views`` frames into ``out_dir``; returns the scene list.

    An existing scene list of the same split is extended (rooms of the same name replaced), so
    several calls with different seeds can fill one split. ``progress(n)`` is called after
    each frame with the number of frames done.
    """
    out_dir = Path(out_dir)
    refuse_repeated_rooms(out_dir, config)
    scene_list: dict[str, list[str]] = {}
    building = BuildingLayout()
    for k in range(config.rooms):
        rng = room_stream(config.domain, config.seed, k)
        streams = {c: condition_stream(config.domain, config.seed, k, c) for c in CONDITION_STREAMS}
        spec, positions, headings = room_with_cameras(
            config.domain, config.views, rng, config.placement, config.clutter
        )
        spec = add_doorways(spec, config.doorways, streams["doorways"])
        offset = building.place(spec.footprint_xz) if config.building else np.zeros(2)
        written_xz, yaw_errors = positions, np.zeros(len(positions))
        if config.drift > 0 or config.drift_deg > 0:
            written_xz, yaw_errors = drifted_trajectory(positions, config.drift, config.drift_deg, streams["drift"])
        if headings is not None:  # one carrying height, and the yaw turns with the walk
            mount, carried_h = rng.uniform(-np.pi, np.pi), rng.uniform(*CAM_H_RANGE_M)
        name = room_name(config, k)
        scene_list[name] = []
        for i, (x, z) in enumerate(positions):
            if headings is None:
                cam_h, yaw = float(rng.uniform(*CAM_H_RANGE_M)), float(rng.uniform(-np.pi, np.pi))
            else:
                cam_h, yaw = float(carried_h + rng.normal(0.0, WALK_BOB_M)), float(headings[i] + mount)
            pose = pose_matrix(yaw_rotation(yaw), (x, -cam_h, z))
            image = render_panorama(spec, pose, cam_h, config.height, noise_seed=int(rng.integers(1 << 30)))
            if config.tilt_deg > 0:
                pitch, roll = np.radians(streams["tilt"].uniform(-config.tilt_deg, config.tilt_deg, 2))
                image = rotate_panorama(image, tilt_rotation(pitch, roll))
            label = footprint_boundaries(spec.footprint_xz, pose, cam_h, spec.room_height, 2 * config.height)
            written_h = cam_h * (1.0 + streams["cam_h_error"].normal(0.0, config.cam_h_error))
            written = np.array([written_xz[i][0], -written_h, written_xz[i][1]])
            written[[0, 2]] += offset
            noise = streams["pose_noise"].normal(0.0, config.pose_noise_m, 2)
            if streams["pose_noise"].random() < config.pose_noise_fraction:
                written[[0, 2]] += noise
            geometry = FrameGeometry(
                translation=written * config.pose_scale,
                quaternion=rotation_to_quaternion(yaw_rotation(yaw + yaw_errors[i])),
                cam_h=written_h,
            )
            frame = f"{name}_{i}"
            write_frame(out_dir, frame, image, geometry, label)
            scene_list[name].append(frame)
            if progress is not None:
                progress(k * config.views + i + 1)
    existing = _existing_scene_list(out_dir, config.split)
    existing.update(scene_list)
    metadata = {"poses": "up-to-scale"} if config.pose_scale != 1.0 else _existing_metadata(out_dir, config.split)
    write_scene_list(out_dir, config.split, existing, metadata)
    return scene_list


def _existing_metadata(out_dir: Path, split: str) -> dict | None:
    """The split's current ``"_metadata"`` (None if there is no scene list), kept when a split is extended."""
    return read_scene_metadata(out_dir, split) if scene_list_path(out_dir, split).exists() else None


def _existing_scene_list(out_dir: Path, split: str) -> dict[str, list[str]]:
    """The split's current scene list, empty if there is none (a corrupt one raises: never overwrite it)."""
    return dict(read_scene_list(out_dir, split)) if scene_list_path(out_dir, split).exists() else {}
