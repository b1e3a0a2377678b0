"""The floor plan of a building: its rooms' footprints (:class:`mlc.footprints.Footprint`) in the
one world frame of their poses, as GeoJSON and as an SVG drawing.

GeoJSON: a FeatureCollection with one ``Polygon`` per room, its ring ``[x, z]`` in the units of
the poses (metres for metric poses), closed and counter-clockwise, one vertex per corner;
``properties.room`` is the room's name, with its height, area, perimeter, corners, dimensions (the
sides of its smallest enclosing rectangle, longer first), supporting frames and what the caller
adds (the model). Then one ``LineString`` per wall, from corner to corner counter-clockwise, with
``properties.room``, ``wall`` (its index from the ring's first corner) and ``length``. The
coordinates are not longitude and latitude: the collection says so in ``"frame"``.

SVG: the rooms seen from above (world y is down), world ``x`` to the right and ``z`` up, as
:mod:`mlc.pictures` draws top views; each room filled, its walls drawn as lines with their lengths
written along them, labelled with its name, area and height, with a scale bar and the axes.

``building.glb``: the same rooms in 3D (:mod:`mlc.building_model`).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from html import escape
from pathlib import Path

import numpy as np
import shapely
from shapely.geometry.polygon import orient

from mlc.atomic import write_text_atomic
from mlc.building_model import write_building_model
from mlc.footprints import Footprint
from mlc.layouts import read_layouts

FRAME = (
    "world frame of the MVL poses: [x, z], x right and z forward of the poses' axes, y down; metres for metric poses"
)
PLAN_WIDTH = 1000  # pixels across the drawing (the rooms' larger extent), plus the margins
MARGIN = 60
FILLS = (
    "#8dd3c7",
    "#ffffb3",
    "#bebada",
    "#fb8072",
    "#80b1d3",
    "#fdb462",
    "#b3de69",
    "#fccde5",
    "#d9d9d9",
    "#bc80bd",
    "#ccebc5",
    "#ffed6f",
)


def plan_geojson(rooms: Mapping[str, Footprint], properties: Mapping[str, Mapping[str, object]] | None = None) -> dict:
    """The GeoJSON FeatureCollection of ``rooms`` (by name), each with its ``properties`` added, then their walls."""
    features, walls = [], []
    for name, room in rooms.items():
        polygon = orient(shapely.Polygon(room.polygon), 1.0)
        ring = np.asarray(polygon.exterior.coords)  # closed, counter-clockwise (RFC 7946)
        extra = dict((properties or {}).get(name, {}))
        features.append(
            {
                "type": "Feature",
                "geometry": {"type": "Polygon", "coordinates": [ring.round(4).tolist()]},
                "properties": {
                    "room": name,
                    "height": rounded(room.height),
                    "area": rounded(room.area),
                    "perimeter": rounded(polygon.length),
                    "corners": len(ring) - 1,
                    "dimensions": room_dimensions(polygon),
                    "support": len(room.support),
                    **extra,
                },
            }
        )
        walls += [
            {
                "type": "Feature",
                "geometry": {"type": "LineString", "coordinates": [start.round(4).tolist(), end.round(4).tolist()]},
                "properties": {"room": name, "wall": index, "length": rounded(float(np.linalg.norm(end - start)))},
            }
            for index, (start, end) in enumerate(zip(ring[:-1], ring[1:]))
        ]
    return {"type": "FeatureCollection", "frame": FRAME, "features": features + walls}


def room_dimensions(polygon: shapely.Polygon) -> list[float | None]:
    """The sides of the smallest rectangle around ``polygon``, the longer first: a room's length and width."""
    corners = np.asarray(polygon.minimum_rotated_rectangle.exterior.coords)
    sides = sorted(np.linalg.norm(np.diff(corners[:3], axis=0), axis=1), reverse=True)
    return [rounded(float(side)) for side in sides]


def rounded(value: float, digits: int = 3) -> float | None:
    return round(float(value), digits) if math.isfinite(value) else None


def shared_prefix(names: list[str]) -> str:
    """What the names of two or more rooms share up to a separator (``_``, ``-`` or ``.``): left out of their labels."""
    if len(names) < 2:
        return ""
    common = os.path.commonprefix(names)
    cut = max(common.rfind(mark) for mark in "_-.") + 1
    return common[:cut] if all(len(name) > cut for name in names) else ""


def scale_bar_length(span: float) -> float:
    """A round length (1, 2 or 5 times a power of ten) of about a fifth of ``span``."""
    target = max(span / 5, 1e-9)
    power = 10 ** math.floor(math.log10(target))
    return max(step * power for step in (1, 2, 5) if step * power <= target)


def plan_svg(rooms: Mapping[str, Footprint], title: str = "", units: str = "m") -> str:
    """An SVG drawing of ``rooms``: filled footprints with their names, areas and heights, a scale bar and the axes.

    Long because it writes one SVG document, element by element, in drawing order."""
    if not rooms:
        return (
            f'<svg xmlns="http://www.w3.org/2000/svg" width="{PLAN_WIDTH}" height="200"><text x="20" y="100"'
            ' font-family="sans-serif" font-size="18">No room has a footprint.</text></svg>\n'
        )
    points = np.vstack([room.polygon for room in rooms.values()])
    low, high = points.min(axis=0), points.max(axis=0)
    span = max(float((high - low).max()), 1e-6)
    pixels = PLAN_WIDTH / span  # per unit
    width, height = int((high[0] - low[0]) * pixels) + 2 * MARGIN, int((high[1] - low[1]) * pixels) + 2 * MARGIN + 40

    def place(xz: np.ndarray) -> np.ndarray:
        return np.stack([MARGIN + (xz[:, 0] - low[0]) * pixels, MARGIN + 30 + (high[1] - xz[:, 1]) * pixels], axis=1)

    text_size = max(10, min(18, int(pixels * 0.35)))
    prefix = shared_prefix(list(rooms))
    title = f"{title} · rooms {prefix}*" if prefix and title else title
    shapes, walls, labels = [], [], []  # drawn in this order: no fill hides a wall or a length
    for index, (name, room) in enumerate(rooms.items()):
        corners = " ".join(f"{x:.1f},{y:.1f}" for x, y in place(room.polygon))
        shapes.append(f'<polygon points="{corners}" fill="{FILLS[index % len(FILLS)]}" fill-opacity="0.75"/>')
        lines, lengths = wall_lines(place(room.polygon), room.polygon, units)
        walls += lines
        labels += lengths
        anchor = shapely.Polygon(room.polygon).point_on_surface()
        x, y = place(np.array([[anchor.x, anchor.y]]))[0]
        details = f"{room.area:.1f} {units}²" + (
            f" · h {room.height:.2f} {units}" if math.isfinite(room.height) else ""
        )
        labels.append(
            f'<text x="{x:.1f}" y="{y:.1f}" text-anchor="middle" font-size="{text_size}"'
            f' font-weight="bold">{escape(name.removeprefix(prefix))}</text><text x="{x:.1f}"'
            f' y="{y + text_size * 1.2:.1f}" text-anchor="middle"'
            f' font-size="{text_size * 0.85:.0f}">{escape(details)}</text>'
        )
    bar = scale_bar_length(span)
    bar_x, bar_y, bar_pixels = MARGIN, height - 25, bar * pixels
    bar_label = f"{bar:g} {units}"
    scale = (
        f'<g stroke="#000" stroke-width="2"><line x1="{bar_x}" y1="{bar_y}" x2="{bar_x + bar_pixels:.1f}"'
        f' y2="{bar_y}"/><line x1="{bar_x}" y1="{bar_y - 6}" x2="{bar_x}" y2="{bar_y + 6}"/><line'
        f' x1="{bar_x + bar_pixels:.1f}" y1="{bar_y - 6}" x2="{bar_x + bar_pixels:.1f}" y2="{bar_y + 6}"/></g><text'
        f' x="{bar_x + bar_pixels / 2:.1f}" y="{bar_y - 9}" text-anchor="middle"'
        f' font-size="14">{escape(bar_label)}</text>'
    )
    axes_x, axes_y = width - MARGIN, height - 25
    axes = (
        f'<g stroke="#555" stroke-width="1.5" fill="none"><path d="M{axes_x - 40},{axes_y} h40 m-6,-4 l6,4'
        f' l-6,4"/><path d="M{axes_x - 40},{axes_y} v-40 m-4,6 l4,-6 l4,6"/></g><text x="{axes_x + 4}" y="{axes_y + 5}"'
        f' font-size="13" fill="#555">x</text><text x="{axes_x - 44}" y="{axes_y - 44}" font-size="13"'
        ' fill="#555">z</text>'
    )
    heading = f'<text x="{MARGIN}" y="30" font-size="18" font-weight="bold">{escape(title)}</text>' if title else ""
    return (
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" viewBox="0 0 {width} {height}"'
        f' font-family="sans-serif">\n<rect width="100%" height="100%" fill="#fff"/>\n{heading}\n'
        + "\n".join(shapes + walls)
        + "\n"
        + "\n".join(labels)
        + f"\n{scale}\n{axes}\n</svg>\n"
    )


def wall_lines(drawn: np.ndarray, ring: np.ndarray, units: str) -> tuple[list[str], list[str]]:
    """SVG lines for the walls of a room (its corners ``ring`` ``(K, 2)`` in the world, ``drawn`` on the page), and
    each wall's length written along its middle, inside the room, where the wall is long enough to hold it."""
    lines, lengths = [], []
    inward = 1.0 if shapely.LinearRing(ring).is_ccw else -1.0
    for (x1, y1), (x2, y2), start, end in zip(drawn, np.roll(drawn, -1, axis=0), ring, np.roll(ring, -1, axis=0)):
        lines.append(
            f'<line x1="{x1:.1f}" y1="{y1:.1f}" x2="{x2:.1f}" y2="{y2:.1f}" stroke="#222" stroke-width="3"'
            ' stroke-linecap="round"/>'
        )
        pixels, length = math.hypot(x2 - x1, y2 - y1), float(np.linalg.norm(end - start))
        if pixels < 45:
            continue
        angle = math.degrees(math.atan2(y2 - y1, x2 - x1))
        # The page's y points down, so (dy, -dx) turns left on the page: into a room counter-clockwise in the world.
        normal = inward * np.array([y2 - y1, -(x2 - x1)]) / pixels
        x, y = (x1 + x2) / 2 + 12 * normal[0], (y1 + y2) / 2 + 12 * normal[1]
        upright = angle + 180 if abs(angle) > 90 else angle
        lengths.append(
            f'<text x="{x:.1f}" y="{y:.1f}" text-anchor="middle" dominant-baseline="middle" font-size="12"'
            f' fill="#333" transform="rotate({upright:.1f} {x:.1f} {y:.1f})">{length:.2f} {escape(units)}</text>'
        )
    return lines, lengths


def write_plan(
    out_dir: Path,
    rooms: Mapping[str, Footprint],
    properties: Mapping[str, Mapping[str, object]] | None = None,
    title: str = "",
) -> tuple[Path, Path, Path]:
    """``out_dir/floor_plan.geojson``, ``out_dir/floor_plan.svg`` and ``out_dir/building.glb`` of ``rooms``, each
    written atomically."""
    geojson, svg = Path(out_dir) / "floor_plan.geojson", Path(out_dir) / "floor_plan.svg"
    write_text_atomic(geojson, json.dumps(plan_geojson(rooms, properties), indent=1, allow_nan=False) + "\n")
    write_text_atomic(svg, plan_svg(rooms, title))
    return geojson, svg, write_building_model(Path(out_dir) / "building.glb", rooms)


def write_layout_files(
    out_dir: Path, tables_dir: Path, rooms: Sequence[str], properties: Mapping[str, object], title: str
) -> dict[str, str]:
    """From the ``layouts`` rows of ``rooms``: the floor plan (``floor_plan.geojson``, ``floor_plan.svg``,
    ``building.glb``) and every frame's HorizonNet JSON (``horizonnet/<frame>.json``) in ``out_dir``. ``properties``
    go into every room's GeoJSON properties, beside its scale. Returns the paths written."""
    footprints, room_properties = {}, {}
    for name in rooms:
        rows = read_layouts(tables_dir, name)
        for frame, layout in rows.frames.items():
            write_text_atomic(
                Path(out_dir) / "horizonnet" / f"{frame}.json",
                json.dumps(layout.horizonnet_json(), allow_nan=False) + "\n",
            )
        if rows.footprint is not None:
            footprints[name] = rows.footprint
            room_properties[name] = {
                **properties,
                "scale": rows.scale,
                "units": "m" if rows.scale is not None else "up to scale",
            }
    write_plan(Path(out_dir), footprints, room_properties, title)
    return layout_file_paths(Path(out_dir))


def layout_file_paths(out_dir: Path) -> dict[str, str]:
    """Where :func:`write_layout_files` writes, by kind."""
    return {
        "floor_plan_geojson": str(Path(out_dir) / "floor_plan.geojson"),
        "floor_plan_svg": str(Path(out_dir) / "floor_plan.svg"),
        "building_glb": str(Path(out_dir) / "building.glb"),
        "horizonnet": str(Path(out_dir) / "horizonnet"),
    }
