"""Layouts as users take them: per frame its corners and metric floor outline, per room its footprint.

A room's layout is the multi-view consensus of its frames (:func:`mlc.pseudo_labels.multiview_pseudo_labels`
with the chosen aggregate) in the world of the poses: its walls and height (:mod:`mlc.footprints`).

A frame's layout is that room seen from its camera (every corner, those another wall hides from it
included, as the room's corners are) when the camera stands inside it; otherwise (a room that could
not be fused, a camera the fusion puts outside its room, one panorama served alone) the walls fitted
to the frame's own floor boundary (:func:`mlc.walls.fit_walls`) and their height from the frame's own
image edges (:func:`mlc.footprints.room_height`). Each corner has a ceiling and a floor point in the image, in
HorizonNet's order and normalisation (``uv``: per corner, left to right, the ceiling point then the
floor point, ``u = x / W``, ``v = y / H`` of pixel coordinates).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import shapely

from mlc.camera_heights import with_consistent_heights
from mlc.ceiling_edges import EdgeMap, edge_map
from mlc.footprints import Footprint, fuse_room, room_height
from mlc.geometry import CEILING, FLOOR, invert_pose, latitude_rows, longitude_columns, transform_points
from mlc.inference import predict_panoramas
from mlc.metrics import floor_polygon
from mlc.models.horizonnet import HorizonNet
from mlc.pseudo_labels import Aggregate
from mlc.scenes.images import read_rgb
from mlc.scenes.mvl import Room
from mlc.tables import boundary_columns, fixed_vectors, read_partition
from mlc.walls import fit_walls


@dataclass(frozen=True)
class FrameLayout:
    """One frame's layout from its own boundaries, in the units of its ``cam_h``.

    ``corners``: (2K, 2) HorizonNet ``uv`` (ceiling then floor point of each corner, by ``u``);
    ``outline``: (K, 2) the floor corners in the camera's top view ``(x, z)``; both empty when the
    floor boundary does not make a polygon. ``ceiling_height``: ceiling above the camera (NaN if
    unknown); ``room_height`` adds the camera height.
    """

    corners: np.ndarray
    outline: np.ndarray
    cam_h: float
    ceiling_height: float

    @property
    def room_height(self) -> float:
        return self.cam_h + self.ceiling_height

    def horizonnet_json(self) -> dict:
        """The layout as HorizonNet's inference writes it (``z0`` the ceiling at 50, ``z1`` the floor
        in the same units, ``uv`` the corners), with the metric values beside it."""
        z1 = -50.0 * self.cam_h / self.ceiling_height if self.ceiling_height > 0 else None
        return {
            "z0": 50.0,
            "z1": z1,
            "uv": json_pairs(self.corners),
            "cam_h": self.cam_h,
            "ceiling_height": finite_or_none(self.ceiling_height),
            "floor_outline_xz": self.outline.tolist(),
        }


def finite_or_none(value: float) -> float | None:
    """A number for JSON: None where it is not finite (NaN is not JSON)."""
    return float(value) if np.isfinite(value) else None


def json_pairs(points: np.ndarray) -> list[list[float | None]]:
    """``(K, 2)`` points for JSON, None where a value is not finite (a corner's ceiling point where the ceiling is
    not seen)."""
    return [[finite_or_none(value) for value in point] for point in np.asarray(points)]


def frame_layout(
    phi: np.ndarray, cam_h: float, room: tuple[np.ndarray, float] | None = None, edges: EdgeMap | None = None
) -> FrameLayout:
    """The corners and floor outline of one frame's boundaries ``(2, W)`` (radians, architecture section 3):
    those of ``room`` (its corners ``(K, 2)`` in this camera's top view and its height) when given, else the
    walls fitted to the frame's own floor outline and their height (:func:`mlc.footprints.room_height`, from the
    frame's image ``edges`` where given)."""
    phi = np.asarray(phi, dtype=np.float64)
    if room is None:
        floor = floor_polygon(phi, cam_h)
        outline = np.zeros((0, 2)) if floor is None else fit_walls(np.asarray(floor.exterior.coords), cam_h)
        height = room_height(phi[None], np.eye(4)[None], np.array([cam_h]), outline, () if edges is None else (edges,))
    else:
        outline, height = room
    ceiling = height - cam_h
    if len(outline) == 0:
        return FrameLayout(
            corners=np.zeros((0, 2), np.float32), outline=outline, cam_h=float(cam_h), ceiling_height=ceiling
        )
    width = phi.shape[1]
    distance = np.hypot(outline[:, 0], outline[:, 1])
    theta = np.arctan2(outline[:, 0], outline[:, 1])
    order = np.argsort(np.mod(theta + np.pi, 2 * np.pi))
    distance, theta = distance[order], theta[order]
    height = width // 2
    u = np.mod(longitude_columns(theta, width), width) / width  # HorizonNet's uv: pixel coordinates over the image size
    v_floor = latitude_rows(np.arctan2(cam_h, distance), height) / height
    v_ceiling = (
        latitude_rows(-np.arctan2(ceiling, distance), height) / height if ceiling > 0 else np.full_like(u, np.nan)
    )
    corners = np.stack([np.repeat(u, 2), np.stack([v_ceiling, v_floor], axis=1).reshape(-1)], axis=1)
    return FrameLayout(
        corners=corners.astype(np.float32), outline=outline[order], cam_h=float(cam_h), ceiling_height=ceiling
    )


def room_in_view(footprint: Footprint, pose: np.ndarray, cam_h: float) -> tuple[np.ndarray, float] | None:
    """The fused room's corners ``(K, 2)`` in the top view of the camera at ``pose`` and its height, or None
    when the camera stands outside the room (the fusion and this frame disagree)."""
    floor_y = pose[1, 3] + cam_h  # world y points down
    ring = np.asarray(footprint.polygon, dtype=np.float64)
    world = np.stack([ring[:, 0], np.full(len(ring), floor_y), ring[:, 1]], axis=1)
    outline = transform_points(world, invert_pose(pose))[:, [0, 2]]
    room = shapely.Polygon(outline)
    if not room.is_valid or not room.contains(shapely.Point(0.0, 0.0)):
        return None
    return outline, footprint.height


def panorama_layouts(model: HorizonNet, images: np.ndarray, cam_h: np.ndarray) -> dict:
    """Layouts of equirectangular RGB panoramas ``(N, H, 2H, 3)`` uint8 with camera heights ``(N,)``
    (metres): what a served layout model answers (:mod:`flows.serving`).

    ``phi_coords`` (N, 2, W) float32 radians at the input's width (row 0 ceiling, row 1 floor);
    per image ``corners`` (HorizonNet ``uv`` pairs) and ``floor_polygon`` (the corners' ``[x, z]``
    in metres in the camera's top view, x right, z forward); ``room_height`` and
    ``ceiling_height`` (above the camera) in metres, None where the ceiling is not seen (NaN is not JSON,
    and the served answer is JSON), ``cam_h``.
    """
    images = np.asarray(images)
    if images.ndim != 4 or images.shape[-1] != 3 or images.dtype != np.uint8:
        raise ValueError(f"panoramas must be uint8 RGB of shape (N, H, W, 3), got {images.dtype} {images.shape}")
    if images.shape[2] != 2 * images.shape[1]:
        raise ValueError(
            f"panoramas must be equirectangular, W = 2 H: got H = {images.shape[1]}, W = {images.shape[2]}"
        )
    cam_h = np.broadcast_to(np.asarray(cam_h, dtype=np.float64), (len(images),))
    if not np.all(cam_h > 0):
        raise ValueError(f"camera heights must be positive, got {cam_h.tolist()}")
    phi = predict_panoramas(model, images)
    layouts = [
        frame_layout(boundaries, height, edges=edge_map(image)) for boundaries, height, image in zip(phi, cam_h, images)
    ]
    return {
        "phi_coords": phi,
        "corners": [json_pairs(layout.corners) for layout in layouts],
        "floor_polygon": [layout.outline.tolist() for layout in layouts],
        "room_height": [finite_or_none(layout.room_height) for layout in layouts],
        "ceiling_height": [finite_or_none(layout.ceiling_height) for layout in layouts],
        "cam_h": cam_h.copy(),
    }


def layouts_table(
    room: str,
    frames: Sequence[str],
    phi_coords: np.ndarray,
    frame_layouts: Sequence[FrameLayout],
    footprint: Footprint | None,
    model_sha256: str,
    scale: float | None,
) -> pa.Table:
    """The ``layouts`` rows of one room (one model's layouts): a ``frame`` row per frame (its
    boundaries (N, 2, W), HorizonNet corners, floor outline in its camera's top view, camera and
    ceiling heights) and one ``room`` row (its footprint in the world, height, area, the frames
    that support it, the scale of its translations (null when they are up to scale), and its floor's world y)."""
    pairs = pa.list_(pa.list_(pa.float64(), 2))
    frame_rows = pa.table(
        {
            "room": pa.array([room] * len(frames), pa.string()),
            "kind": pa.array(["frame"] * len(frames), pa.string()),
            "frame": pa.array(list(frames), pa.string()),
            "model_sha256": pa.array([model_sha256] * len(frames), pa.string()),
            "phi_ceiling": fixed_vectors(phi_coords[:, CEILING].astype(np.float32), pa.float32()),
            "phi_floor": fixed_vectors(phi_coords[:, FLOOR].astype(np.float32), pa.float32()),
            "corners": pa.array([layout.corners.astype(np.float64).tolist() for layout in frame_layouts], pairs),
            "outline": pa.array([layout.outline.tolist() for layout in frame_layouts], pairs),
            "cam_h": pa.array([layout.cam_h for layout in frame_layouts], pa.float64()),
            "ceiling_height": pa.array([layout.ceiling_height for layout in frame_layouts], pa.float64()),
            "height": pa.array([layout.room_height for layout in frame_layouts], pa.float64()),
        }
    )
    room_row = pa.table(
        {
            "room": pa.array([room], pa.string()),
            "kind": pa.array(["room"], pa.string()),
            "model_sha256": pa.array([model_sha256], pa.string()),
            "footprint": pa.array([None if footprint is None else footprint.polygon.tolist()], pairs),
            "height": pa.array([None if footprint is None else footprint.height], pa.float64()),
            "area": pa.array([None if footprint is None else footprint.area], pa.float64()),
            "support": pa.array(
                [[] if footprint is None else [frames[i] for i in footprint.support]], pa.list_(pa.string())
            ),
            "scale": pa.array([scale], pa.float64()),
            "floor_y": pa.array([None if footprint is None else footprint.floor_y], pa.float64()),
        }
    )
    return pa.concat_tables([frame_rows, room_row], promote_options="default")


@dataclass(frozen=True)
class LayoutRows:
    """One room's ``layouts`` rows back: per frame its layout and boundaries ``(N, 2, W)`` (in the
    frames' order), the footprint (None if it has none) and the scale of its translations (None: up to scale)."""

    frames: dict[str, FrameLayout]
    phi_coords: np.ndarray
    footprint: Footprint | None
    scale: float | None


def read_layouts(tables_dir: Path, room: str) -> LayoutRows:
    """One room's ``layouts`` rows (:func:`layouts_table`)."""
    table = read_partition(tables_dir, "layouts", room)
    frame_rows = table.filter(pc.equal(table.column("kind"), "frame"))
    rows = frame_rows.to_pylist()
    (room_row,) = [row for row in table.to_pylist() if row["kind"] == "room"]
    layouts = {
        row["frame"]: FrameLayout(
            corners=np.array(row["corners"], np.float32).reshape(-1, 2),
            outline=np.array(row["outline"], np.float64).reshape(-1, 2),
            cam_h=row["cam_h"],
            ceiling_height=row["ceiling_height"] if row["ceiling_height"] is not None else float("nan"),
        )
        for row in rows
    }
    names = list(layouts)
    footprint = (
        None
        if room_row["footprint"] is None
        else Footprint(
            polygon=np.array(room_row["footprint"], np.float64),
            height=room_row["height"],
            area=room_row["area"],
            support=tuple(names.index(name) for name in room_row["support"]),
            floor_y=room_row["floor_y"],
        )
    )
    return LayoutRows(
        frames=layouts, phi_coords=boundary_columns(frame_rows, "phi"), footprint=footprint, scale=room_row["scale"]
    )


def room_layouts_table(
    room: Room,
    phi_coords: np.ndarray,
    aggregate: Aggregate | None,
    model_sha256: str,
    scale: float | None,
    refine_heights: bool = False,
) -> pa.Table:
    """The ``layouts`` rows of a room from its frames' boundaries ``(N, 2, W)``: each frame's layout
    and the fused footprint. ``room``'s translations are already multiplied by ``scale`` (None:
    they are up to scale and could not be recovered, and the footprint is in their units). ``refine_heights``:
    the camera heights the files give re-estimated by multi-view consistency first
    (:func:`mlc.camera_heights.consistent_heights`; off by default: on rooms whose written heights are right it
    costs target footprints, BENCHMARKS.md, camera heights); the rows record the heights used."""
    if refine_heights:
        room = with_consistent_heights(room, phi_coords)
    edges = [edge_map(read_rgb(frame.image_path)) for frame in room.frames]
    footprint = fuse_room(phi_coords, room.poses, room.cam_h, aggregate, edges)
    frame_layouts = [
        frame_layout(phi, h, None if footprint is None else room_in_view(footprint, pose, h), frame_edges)
        for phi, pose, h, frame_edges in zip(phi_coords, room.poses, room.cam_h, edges)
    ]
    return layouts_table(
        room.name, [frame.name for frame in room.frames], phi_coords, frame_layouts, footprint, model_sha256, scale
    )
