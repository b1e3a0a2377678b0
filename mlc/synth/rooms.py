"""Random rooms of three domains: footprints, furniture, materials and lights.

``source`` rooms are Manhattan (rectangles, L, T and U shapes), bright, with light plaster
walls, wooden floors and little furniture. ``target`` rooms are mostly non-Manhattan (convex
polygons with angled walls, sheared L and T shapes) and cluttered, with other palettes
(wallpaper, dark plaster, tiles, carpet), dim warm light and a noisier sensor: a real domain
shift for a model trained on the source, with geometry as exact as the source's. ``nonconvex``
rooms look like the target's but every footprint hides walls from some camera positions (L, T
and U shapes, and two rooms joined through a wide opening), with more furniture: the rooms
where a per-column median of the views mixes the wall a camera sees with walls behind it.
``shifted`` rooms are the next building of a target capture, not its own style: larger (1.2-1.6
times the footprint), more often Manhattan, pale walls, wooden floors and cool light, to hold
out rooms from another distribution than the adapted ones.

Coordinates: the footprint lives in the world's top view (x, z) in metres, counter-clockwise
seen from above; the floor is the world plane y = 0 and y points down.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
import shapely
from shapely.geometry.polygon import orient

from mlc.synth.textures import Material

Domain = Literal["source", "target", "nonconvex", "shifted"]
DOMAINS: tuple[str, ...] = ("source", "target", "nonconvex", "shifted")
ROOM_HEIGHT_RANGE = (2.4, 3.4)
MIN_WALL_LENGTH = 0.8
LIGHT_INSET = 0.4  # metres between a wall and the lights


@dataclass(frozen=True)
class Box:
    """A piece of furniture: a box standing on the floor, footprint (4, 2) in (x, z), height in metres."""

    footprint_xz: np.ndarray
    height: float
    material: Material


@dataclass(frozen=True)
class Light:
    """A point light: world position (3,), intensity and RGB colour."""

    position: np.ndarray
    intensity: float
    color: tuple[float, float, float]


@dataclass(frozen=True)
class Sensor:
    """Camera response: exposure gain, Gaussian noise (std, in [0, 1] units) and blur (pixels at 512 rows)."""

    exposure: float
    noise_std: float
    blur_px: float


@dataclass(frozen=True)
class Doorway:
    """An opening in wall ``edge`` of a room, from ``start`` to ``start + width`` metres along it and
    ``height`` tall, through which the space beyond (a convex footprint ``beyond_xz`` (K, 2) on the
    wall's far side, counter-clockwise, walls of material ``wall``; the same floor, the room's
    ceiling height) is seen."""

    edge: int
    start: float
    width: float
    height: float
    beyond_xz: np.ndarray
    wall: Material


@dataclass(frozen=True)
class RoomSpec:
    """Everything needed to render a room from any camera inside it."""

    footprint_xz: np.ndarray
    room_height: float
    floor: Material
    ceiling: Material
    walls: tuple[Material, ...]  # one per footprint edge
    furniture: tuple[Box, ...]
    lights: tuple[Light, ...]
    ambient: float
    sensor: Sensor
    seed: int
    doorways: tuple[Doorway, ...] = ()  # openings to the next room or a corridor; the label stays this room's


@dataclass(frozen=True)
class DomainStyle:
    """What makes a domain: shapes, clutter, palettes, light and sensor."""

    manhattan_fraction: float
    furniture_range: tuple[int, int]
    wall_kinds: tuple[str, ...]
    floor_kinds: tuple[str, ...]
    ceiling_kinds: tuple[str, ...]
    wall_palette: tuple[tuple[float, float, float], ...]
    floor_palette: tuple[tuple[float, float, float], ...]
    light_count: tuple[int, int]
    light_intensity: tuple[float, float]
    light_color: tuple[float, float, float]
    ambient: tuple[float, float]
    exposure: tuple[float, float]
    noise_std: tuple[float, float]
    blur_px: tuple[float, float]
    nonconvex_only: bool = False  # every footprint from nonconvex_footprint (manhattan_fraction unused)
    size_scale: tuple[float, float] = (1.0, 1.0)  # the footprint's scale is drawn from this range


STYLES: dict[str, DomainStyle] = {
    "source": DomainStyle(
        manhattan_fraction=1.0,
        furniture_range=(0, 1),
        wall_kinds=("plaster",),
        floor_kinds=("wood",),
        ceiling_kinds=("plaster",),
        wall_palette=((0.92, 0.9, 0.85), (0.88, 0.88, 0.9), (0.95, 0.93, 0.88), (0.85, 0.87, 0.84)),
        floor_palette=((0.62, 0.45, 0.3), (0.72, 0.56, 0.38), (0.55, 0.4, 0.28)),
        light_count=(1, 2),
        light_intensity=(0.6, 0.9),
        light_color=(1.0, 1.0, 1.0),
        ambient=(0.35, 0.5),
        exposure=(0.9, 1.05),
        noise_std=(0.002, 0.006),
        blur_px=(0.0, 0.5),
    ),
    "target": DomainStyle(
        manhattan_fraction=0.3,
        furniture_range=(2, 5),
        wall_kinds=("wallpaper", "plaster", "wallpaper"),
        floor_kinds=("tiles", "carpet", "tiles"),
        ceiling_kinds=("plaster", "wood"),
        wall_palette=((0.55, 0.7, 0.68), (0.75, 0.55, 0.55), (0.7, 0.72, 0.5), (0.5, 0.58, 0.75), (0.6, 0.55, 0.5)),
        floor_palette=((0.25, 0.25, 0.27), (0.8, 0.78, 0.72), (0.45, 0.2, 0.18), (0.3, 0.35, 0.45)),
        light_count=(1, 4),
        light_intensity=(0.6, 1.1),
        light_color=(1.0, 0.8, 0.55),
        ambient=(0.28, 0.42),
        exposure=(0.7, 1.3),
        noise_std=(0.008, 0.02),
        blur_px=(0.3, 1.0),
    ),
}
# The target's look, in footprints that hide walls, with more clutter.
STYLES["nonconvex"] = replace(STYLES["target"], furniture_range=(3, 6), nonconvex_only=True)
# Another building than the target's: bigger rooms, another palette and light, the same sensor.
STYLES["shifted"] = replace(
    STYLES["target"],
    manhattan_fraction=0.6,
    furniture_range=(2, 6),
    wall_kinds=("plaster", "plaster", "wallpaper"),
    floor_kinds=("wood", "carpet"),
    wall_palette=((0.86, 0.84, 0.8), (0.78, 0.8, 0.82), (0.9, 0.86, 0.76), (0.7, 0.72, 0.74)),
    floor_palette=((0.5, 0.36, 0.24), (0.64, 0.5, 0.36), (0.42, 0.42, 0.45)),
    light_color=(0.92, 0.96, 1.0),
    size_scale=(1.2, 1.6),
)


def polygon_coords(polygon: shapely.Polygon) -> np.ndarray:
    """Counter-clockwise vertices (K, 2) without the closing repeat or collinear points."""
    polygon = orient(shapely.simplify(polygon, 1e-6), sign=1.0)
    return np.asarray(polygon.exterior.coords)[:-1]


def manhattan_footprint(rng: np.random.Generator) -> np.ndarray:
    """A rectangle, or an L, T or U shape, with walls along x and z."""
    width, depth = rng.uniform(3.5, 7.5), rng.uniform(3.0, 6.5)
    shape = rng.choice(["rectangle", "L", "T", "U"], p=[0.4, 0.3, 0.15, 0.15])
    return _manhattan_shape(str(shape), width, depth, rng)


def nonconvex_footprint(rng: np.random.Generator) -> np.ndarray:
    """An L, T or U shape, or two rooms joined through a wide opening (a passage 1.2-2.2 m wide
    through a 0.2-0.4 m wall), rotated, and sheared in half of the cases."""
    shape = str(rng.choice(["L", "T", "U", "two rooms"]))
    if shape == "two rooms":
        first_w, first_d = rng.uniform(3.0, 5.0), rng.uniform(3.0, 5.0)
        second_w, second_d = rng.uniform(2.5, 4.5), rng.uniform(2.5, 5.0)
        wall = rng.uniform(0.2, 0.4)
        second_z = rng.uniform(-1.0, 1.0)  # the second room is shifted along the shared wall
        low, high = max(0.0, second_z) + 0.1, min(first_d, second_z + second_d) - 0.1  # where both rooms have the wall
        opening = min(rng.uniform(1.2, 2.2), high - low)
        offset = rng.uniform(low, high - opening)
        polygon = shapely.union_all(
            [
                shapely.box(0, 0, first_w, first_d),
                shapely.box(first_w - 0.01, offset, first_w + wall + 0.01, offset + opening),  # overlaps: one polygon
                shapely.box(first_w + wall, second_z, first_w + wall + second_w, second_z + second_d),
            ]
        )
        coords = polygon_coords(polygon)
    else:
        coords = _manhattan_shape(shape, rng.uniform(4.5, 8.0), rng.uniform(4.0, 7.0), rng)
    shear = rng.uniform(0.2, 0.5) * rng.choice([-1, 1]) if rng.random() < 0.5 else 0.0
    angle = rng.uniform(0, np.pi)
    rotation = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    return coords @ np.array([[1.0, 0.0], [shear, 1.0]]).T @ rotation.T


def _manhattan_shape(shape: str, width: float, depth: float, rng: np.random.Generator) -> np.ndarray:
    """A ``width`` x ``depth`` rectangle, or an L, T or U cut from it (cut sizes drawn from ``rng``)."""
    outer = shapely.box(0, 0, width, depth)
    if shape == "rectangle":
        polygon = outer
    elif shape == "L":
        cut_w, cut_d = rng.uniform(0.3, 0.55) * width, rng.uniform(0.3, 0.55) * depth
        polygon = outer.difference(shapely.box(width - cut_w, depth - cut_d, width, depth))
    elif shape == "T":
        side_w, side_d = rng.uniform(0.2, 0.35) * width, rng.uniform(0.3, 0.5) * depth
        polygon = outer.difference(shapely.box(0, 0, side_w, side_d)).difference(
            shapely.box(width - side_w, 0, width, side_d)
        )
    else:
        notch_w, notch_d = rng.uniform(0.25, 0.4) * width, rng.uniform(0.25, 0.4) * depth
        left = (width - notch_w) / 2
        polygon = outer.difference(shapely.box(left, depth - notch_d, left + notch_w, depth))
    return polygon_coords(polygon)


def non_manhattan_footprint(rng: np.random.Generator) -> np.ndarray:
    """A convex polygon with angled walls, or a sheared and rotated L or T shape."""
    if rng.random() < 0.6:
        for _ in range(100):
            angles = np.sort(rng.uniform(0, 2 * np.pi, rng.integers(5, 8)))
            radii = rng.uniform(2.3, 3.8) * np.stack([np.cos(angles), rng.uniform(0.7, 1.0) * np.sin(angles)], axis=1)
            hull = shapely.MultiPoint(radii).convex_hull
            coords = polygon_coords(hull)
            # Points bunched on one side of the ellipse give a sliver with no room for the lights.
            roomy = not hull.buffer(-LIGHT_INSET).is_empty
            if len(coords) >= 5 and _shortest_wall(coords) >= MIN_WALL_LENGTH and roomy:
                return coords
        raise RuntimeError("could not draw a convex footprint")  # pragma: no cover - 100 tries
    coords = manhattan_footprint(rng)
    while len(coords) == 4:
        coords = manhattan_footprint(rng)
    shear = rng.uniform(0.2, 0.5) * rng.choice([-1, 1])
    angle = rng.uniform(0, np.pi)
    rotation = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    return coords @ np.array([[1.0, 0.0], [shear, 1.0]]).T @ rotation.T


def _shortest_wall(coords: np.ndarray) -> float:
    return float(np.linalg.norm(np.roll(coords, -1, axis=0) - coords, axis=1).min())


def random_material(
    rng: np.random.Generator, kinds: tuple[str, ...], palette: tuple, scale: tuple[float, float]
) -> Material:
    base = np.asarray(palette[rng.integers(len(palette))])
    accent = np.clip(base * rng.uniform(0.55, 0.85) + rng.uniform(-0.05, 0.05, 3), 0, 1)
    return Material(
        kind=str(rng.choice(kinds)),
        base=tuple(base),
        accent=tuple(accent),
        scale=float(rng.uniform(*scale)),
        seed=int(rng.integers(1 << 30)),
    )


def _furniture(
    rng: np.random.Generator, footprint: np.ndarray, count: int, room_height: float, style: DomainStyle
) -> tuple[Box, ...]:
    """Boxes against walls (most) and free-standing ones, inside the room and apart from each other."""
    room = shapely.Polygon(footprint).buffer(-0.01)
    placed: list[shapely.Polygon] = []
    boxes = []
    for _ in range(30 * count):
        if len(boxes) == count:
            break
        width, depth = rng.uniform(0.6, 2.0), rng.uniform(0.35, 0.9)
        height = rng.uniform(1.5, min(2.1, room_height - 0.3)) if rng.random() < 0.3 else rng.uniform(0.4, 1.0)
        if rng.random() < 0.75:
            k = rng.integers(len(footprint))
            start, end = footprint[k], footprint[(k + 1) % len(footprint)]
            length = np.linalg.norm(end - start)
            if length < width + 0.3:
                continue
            corners = against_wall(start, end, rng.uniform(0.1, length - width - 0.1), width, depth)
        else:
            centre = np.array(room.representative_point().coords[0]) + rng.uniform(-2, 2, 2)
            angle = rng.uniform(0, np.pi)
            axes = np.array([[np.cos(angle), np.sin(angle)], [-np.sin(angle), np.cos(angle)]])
            half = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * [width / 2, depth / 2]
            corners = centre + half @ axes
        candidate = shapely.Polygon(corners)
        if not room.contains(candidate) or any(candidate.distance(other) < 0.05 for other in placed):
            continue
        placed.append(candidate)
        material = random_material(
            rng, ("wood", "carpet", "plaster"), style.floor_palette + style.wall_palette, (0.1, 0.3)
        )
        boxes.append(Box(footprint_xz=polygon_coords(candidate), height=float(height), material=material))
    return tuple(boxes)


def against_wall(start: np.ndarray, end: np.ndarray, offset: float, width: float, depth: float) -> np.ndarray:
    """The corners (4, 2) of a ``width`` x ``depth`` box standing against the wall from ``start`` to
    ``end`` (a counter-clockwise edge), ``offset`` metres along it, 2 cm off it."""
    along = (end - start) / np.linalg.norm(end - start)
    inward = np.array([-along[1], along[0]])  # left of a counter-clockwise edge
    p0 = start + along * offset + inward * 0.02
    return np.array([p0, p0 + along * width, p0 + along * width + inward * depth, p0 + inward * depth])


def random_room(domain: Domain, rng: np.random.Generator) -> RoomSpec:
    """A random room of the given domain."""
    if domain not in STYLES:
        raise ValueError(f"domain must be one of {DOMAINS}, got {domain!r}")
    style = STYLES[domain]
    if style.nonconvex_only:
        footprint = nonconvex_footprint(rng)
    else:
        footprint = (
            manhattan_footprint(rng) if rng.random() < style.manhattan_fraction else non_manhattan_footprint(rng)
        )
    footprint = footprint - footprint.mean(axis=0)
    if style.size_scale != (1.0, 1.0):  # no draw for the other domains: their rooms stay as they were
        footprint = footprint * rng.uniform(*style.size_scale)
    room_height = float(rng.uniform(*ROOM_HEIGHT_RANGE))
    wall_material = random_material(rng, style.wall_kinds, style.wall_palette, (0.15, 0.5))
    # Walls share a material; some rooms get one accent wall of another.
    walls = [wall_material] * len(footprint)
    if rng.random() < 0.3:
        walls[rng.integers(len(walls))] = random_material(rng, style.wall_kinds, style.wall_palette, (0.15, 0.5))
    floor = random_material(rng, style.floor_kinds, style.floor_palette, (0.12, 0.45))
    ceiling = random_material(rng, style.ceiling_kinds, ((0.93, 0.93, 0.92), (0.85, 0.83, 0.8)), (0.5, 1.5))
    furniture = _furniture(
        rng, footprint, int(rng.integers(style.furniture_range[0], style.furniture_range[1] + 1)), room_height, style
    )
    polygon = shapely.Polygon(footprint).buffer(-LIGHT_INSET)
    lights = []
    for _ in range(int(rng.integers(style.light_count[0], style.light_count[1] + 1))):
        x, z = np.array(polygon.representative_point().coords[0]) if not lights else _random_point_inside(polygon, rng)
        lights.append(
            Light(
                position=np.array([x, -(room_height - 0.15), z]),
                intensity=float(rng.uniform(*style.light_intensity)),
                color=style.light_color,
            )
        )
    sensor = Sensor(
        exposure=float(rng.uniform(*style.exposure)),
        noise_std=float(rng.uniform(*style.noise_std)),
        blur_px=float(rng.uniform(*style.blur_px)),
    )
    return RoomSpec(
        footprint_xz=footprint,
        room_height=room_height,
        floor=floor,
        ceiling=ceiling,
        walls=tuple(walls),
        furniture=furniture,
        lights=tuple(lights),
        ambient=float(rng.uniform(*style.ambient)),
        sensor=sensor,
        seed=int(rng.integers(1 << 30)),
    )


def _random_point_inside(polygon: shapely.Polygon, rng: np.random.Generator) -> np.ndarray:
    min_x, min_z, max_x, max_z = polygon.bounds
    while True:
        point = rng.uniform((min_x, min_z), (max_x, max_z))
        if shapely.contains_xy(polygon, point[0], point[1]):
            return point
