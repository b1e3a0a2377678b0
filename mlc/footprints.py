"""A room's footprint from its frames: the multi-view consensus of their boundaries votes on a
top-view grid in the world of the poses, each frame for the floor it sees before its walls and
against the cells just behind them (:func:`fuse_room`), so that L, T and U rooms that no single
frame sees whole come out whole (architecture section 10).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import shapely
from shapely.geometry.polygon import orient

from mlc.ceiling_edges import EdgeMap, height_from_edges
from mlc.geometry import (
    CEILING,
    FLOOR,
    boundaries_to_world,
    check_boundaries,
    column_longitudes,
    floor_distances,
    invert_pose,
    longitude_to_column,
    longitude_wall_distances,
)
from mlc.metrics import floor_polygon
from mlc.pseudo_labels import Aggregate, multiview_pseudo_labels
from mlc.recipe import LAYOUT_AGGREGATE
from mlc.walls import fit_walls

# Outlines are simplified to within this fraction of the camera height (5 cm at 1.6 m): what is
# left are the corners, and the tolerance scales with the poses' units.
CORNER_TOLERANCE = 0.03
# LAYOUT_AGGREGATE (mlc.recipe), the consensus whose votes, with each frame's own walls (voting_boundaries), make a
# room's footprint, was measured before the frames' own walls joined it, on the champions of the target domain
# (docs/experiments/floor-plans.md; dev seeds 0-2): mean footprint 2D IoU 70.3% with the median, 70.2
# ray casting, 70.1 the mean, 69.8 the frames' own boundaries, 68.0 the mode (adaptation's
# default, whose row-resolution histogram costs a footprint most where views disagree).


@dataclass(frozen=True)
class Footprint:
    """A room's footprint in the world of its poses: ``polygon`` (K, 2) ``(x, z)``, counter-clockwise,
    not closed, one corner per corner of its walls; ``height`` floor to ceiling; ``area``; ``support``:
    the frames whose consensus outline makes it (indices into the room's frames); ``floor_y``: the
    world ``y`` of its floor (y points down)."""

    polygon: np.ndarray
    height: float
    area: float
    support: tuple[int, ...]
    floor_y: float


def simplified_ring(polygon: shapely.Polygon | None, cam_h: float) -> np.ndarray:
    """The exterior of ``polygon`` simplified to its corners, ``(K, 2)`` counter-clockwise and not closed (empty for
    None)."""
    if polygon is None or polygon.is_empty:
        return np.zeros((0, 2))
    simple = orient(polygon.simplify(CORNER_TOLERANCE * cam_h, preserve_topology=True), 1.0)
    return np.asarray(simple.exterior.coords)[:-1]


def world_outline(phi: np.ndarray, pose: np.ndarray, cam_h: float) -> shapely.Polygon | None:
    """One frame's floor outline ``(2, W)`` in the world's top view ``(x, z)``; None if it is no polygon."""
    if floor_polygon(phi, cam_h) is None:
        return None
    floor = boundaries_to_world(np.asarray(phi)[None], pose[None], np.array([cam_h]))[0, FLOOR]
    polygon = shapely.Polygon(floor[:, [0, 2]])
    return polygon if polygon.is_valid else None


# The footprint's grid: cells of this fraction of the camera height (4 cm at 1.6 m), at most
# MAX_CELLS of them (coarser cells beyond: a wild prediction puts walls kilometres away).
CELL = 0.025
MAX_CELLS = 2_000_000
# Behind a wall a frame sees, this far (a fraction of the camera height, 40 cm at 1.6 m), is outside the room.
WALL_BAND = 0.25
# Walls farther than this many camera heights (80 m at 1.6 m; as mlc.metrics caps depth) are not voted on.
MAX_WALL = 50.0


def fuse_room(
    phi_coords: np.ndarray,
    poses: np.ndarray,
    cam_h: np.ndarray,
    aggregate: Aggregate | None = LAYOUT_AGGREGATE,
    edges: Sequence[EdgeMap] = (),
) -> Footprint | None:
    """The footprint of a room from its frames' boundaries ``(N, 2, W)``, poses ``(N, 4, 4)`` and
    camera heights ``(N,)``, or None when no frame sees a floor: the walls fitted to the fused region
    of :func:`fused_region` (:func:`mlc.walls.fit_walls`), and its height (:func:`room_height`, from the frames'
    image ``edges`` where given)."""
    phi_coords, cam_h = check_boundaries(phi_coords, cam_h)
    voting = voting_boundaries(phi_coords, poses, cam_h, aggregate)
    region = fused_region(voting, poses, cam_h)
    if region is None:
        return None
    ring = fit_walls(np.asarray(region.exterior.coords), float(np.median(cam_h)))
    polygon = shapely.Polygon(ring)
    return Footprint(
        polygon=ring,
        height=room_height(phi_coords, poses, cam_h, ring, edges),
        area=float(polygon.area),
        support=supporting_frames(voting, poses, cam_h, polygon),
        floor_y=float(np.median(poses[:, 1, 3] + cam_h)),
    )


def voting_boundaries(
    phi_coords: np.ndarray, poses: np.ndarray, cam_h: np.ndarray, aggregate: Aggregate | None
) -> np.ndarray:
    """The boundaries ``(N, 2, W)`` each frame votes with: per column the nearer floor boundary of its own and of
    the frames' consensus (``aggregate``; None: its own alone).

    The consensus brings in walls a frame cannot see behind its furniture, but where other frames cannot see a
    wall this one sees (the inner walls of a U room's notch, seen from one arm) their re-projected walls lie
    beyond it and pull the consensus out; a wall a frame sees in front of it stands. Chosen on the dev seeds
    (docs/experiments/floor-plans.md): corner F1 within 15 cm 0.94 against the consensus's 0.84 on source rooms, median
    footprint IoU 0.685 against 0.669 on the target champions."""
    if aggregate is None:
        return phi_coords
    voting = multiview_pseudo_labels(phi_coords, poses, cam_h, aggregate).phi.copy()
    voting[:, FLOOR] = np.fmax(voting[:, FLOOR], phi_coords[:, FLOOR])  # below the horizon nearer is lower
    return voting


def fused_region(voting: np.ndarray, poses: np.ndarray, cam_h: np.ndarray) -> shapely.Polygon | None:
    """The floor region that the boundaries ``voting`` ``(N, 2, W)`` agree on, as raster evidence, or None
    when no frame sees a floor.

    They vote on a top-view grid: each frame counts a cell as floor when it lies before the wall
    in its column and as outside when it lies just behind it (``WALL_BAND``); beyond that it has
    no say, so that a wall one frame cannot see past does not hide the floor others see. The cells
    with more floor votes than outside votes make the region (its largest part, holes filled).
    """
    walls = floor_distances(voting[:, FLOOR], cam_h)  # (N, W)
    with np.errstate(invalid="ignore"):
        walls[~(walls <= MAX_WALL * cam_h[:, None])] = np.nan  # a wall on the horizon says nothing
    if not np.isfinite(walls).any():
        return None
    unit = float(np.median(cam_h))
    floor = np.where(np.isfinite(walls)[..., None], boundaries_to_world(voting, poses, cam_h)[:, FLOOR], np.nan)
    grid = FootprintGrid.around(floor, CELL * unit, WALL_BAND * unit)
    votes = sum(grid.frame_votes(pose, h, wall, WALL_BAND * unit) for pose, h, wall in zip(poses, cam_h, walls))
    return grid.largest_region(votes > 0)


def room_height(
    phi_coords: np.ndarray, poses: np.ndarray, cam_h: np.ndarray, ring: np.ndarray, edges: Sequence[EdgeMap] = ()
) -> float:
    """A room's floor-to-ceiling height with walls ``ring`` ``(K, 2)``: where the ceiling's line along them falls on
    the edges of the frames' images (:func:`mlc.ceiling_edges.height_from_edges`), which do not share the model's
    bias; where no image edge answers (no ``edges`` given, or none along the walls), where the frames' ceiling
    boundaries ``(N, 2, W)`` meet the walls (:func:`height_at_walls`)."""
    height = height_from_edges(edges, poses, cam_h, ring)
    return height if np.isfinite(height) else height_at_walls(phi_coords, poses, cam_h, ring)


def height_at_walls(phi_coords: np.ndarray, poses: np.ndarray, cam_h: np.ndarray, ring: np.ndarray) -> float:
    """The room's floor-to-ceiling height at which its frames' ceiling boundaries ``(N, 2, W)`` meet the walls
    ``ring`` ``(K, 2)`` (world ``(x, z)``): per column, the distance to the wall its ray meets times the
    tangent of its ceiling boundary, plus the frame's camera height; the median over every column of every
    frame, so that a few columns the model got wrong weigh nothing. NaN when no ceiling column meets a wall.

    It trusts the fused walls rather than each frame's floor boundary, which furniture hides and the
    model guesses; the ceiling boundary is rarely hidden."""
    if len(ring) < 3:
        return float("nan")
    heights, theta = [], column_longitudes(phi_coords.shape[-1])
    for phi, pose, h in zip(phi_coords, poses, cam_h):
        distance = longitude_wall_distances(pose, theta, ring)
        with np.errstate(invalid="ignore"):
            above = distance * np.tan(-phi[CEILING])
        heights.append(h + above[np.isfinite(above) & (phi[CEILING] < 0)])
    heights = np.concatenate(heights)
    return float(np.median(heights)) if len(heights) else float("nan")


def supporting_frames(
    phi_coords: np.ndarray, poses: np.ndarray, cam_h: np.ndarray, footprint: shapely.Polygon
) -> tuple[int, ...]:
    """The frames whose floor outline (to its corners) lies mostly (by area) inside ``footprint``."""
    outlines = [
        None if (outline := world_outline(phi, pose, h)) is None else outline.simplify(CORNER_TOLERANCE * h)
        for phi, pose, h in zip(phi_coords, poses, cam_h)
    ]
    return tuple(
        i
        for i, outline in enumerate(outlines)
        if outline is not None and outline.intersection(footprint).area >= 0.5 * outline.area
    )


@dataclass(frozen=True)
class FootprintGrid:
    """A top-view grid of square cells ``size`` wide whose first cell's corner is ``origin`` ``(x, z)``: ``shape`` (rows
    along z, columns along x)."""

    origin: np.ndarray
    size: float
    shape: tuple[int, int]

    @classmethod
    def around(cls, floor_points: np.ndarray, size: float, margin: float) -> FootprintGrid:
        """A grid over the bulk of the floor points ``(..., 3)`` (1st to 99th percentile, so that a
        wild point cannot stretch it) plus ``margin``; cells grow beyond ``MAX_CELLS``."""
        xz = floor_points.reshape(-1, 3)[:, [0, 2]]
        xz = xz[np.isfinite(xz).all(axis=1)]
        low, high = np.percentile(xz, 1, axis=0) - margin, np.percentile(xz, 99, axis=0) + margin
        size = max(size, float(np.sqrt(np.prod(high - low) / MAX_CELLS)))
        columns, rows = np.maximum(1, np.ceil((high - low) / size).astype(int))
        return cls(origin=low, size=size, shape=(int(rows), int(columns)))

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        rows, columns = self.shape
        x = self.origin[0] + (np.arange(columns) + 0.5) * self.size
        z = self.origin[1] + (np.arange(rows) + 0.5) * self.size
        return np.meshgrid(x, z)

    def frame_votes(self, pose: np.ndarray, cam_h: float, walls: np.ndarray, band: float) -> np.ndarray:
        """One frame's votes per cell: +1 before its wall, -1 up to ``band`` behind it, 0 elsewhere or where it sees no
        wall."""
        x, z = self.centres()
        world_to_camera = invert_pose(pose)
        floor_y = pose[1, 3] + cam_h  # the floor plane, world y down
        x_cam = (
            world_to_camera[0, 0] * x
            + world_to_camera[0, 2] * z
            + (world_to_camera[0, 1] * floor_y + world_to_camera[0, 3])
        )
        z_cam = (
            world_to_camera[2, 0] * x
            + world_to_camera[2, 2] * z
            + (world_to_camera[2, 1] * floor_y + world_to_camera[2, 3])
        )
        wall = walls[longitude_to_column(np.arctan2(x_cam, z_cam), len(walls))]
        distance = np.hypot(x_cam, z_cam)
        with np.errstate(invalid="ignore"):
            return (distance <= wall).astype(np.int16) - ((distance > wall) & (distance <= wall + band)).astype(
                np.int16
            )

    def largest_region(self, inside: np.ndarray) -> shapely.Polygon | None:
        """The outline of the largest connected region of ``inside`` cells, holes filled, in world ``(x, z)``."""
        # An opening and a closing of one cell take off the single cells that noisy votes leave along the walls.
        kernel = np.ones((3, 3), np.uint8)
        inside = cv2.morphologyEx(
            cv2.morphologyEx(inside.astype(np.uint8), cv2.MORPH_OPEN, kernel), cv2.MORPH_CLOSE, kernel
        )
        contours, _ = cv2.findContours(inside, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        contours = [c[:, 0, :] for c in contours if len(c) >= 3]
        if not contours:
            return None
        cells = max(contours, key=lambda c: shapely.Polygon(c).area)
        # The contour runs through the centres of the region's edge cells: half a cell inside its edge.
        polygon = shapely.Polygon(self.origin + (cells + 0.5) * self.size).buffer(self.size / 2, join_style="mitre")
        return max(getattr(polygon, "geoms", [polygon]), key=lambda part: part.area)
