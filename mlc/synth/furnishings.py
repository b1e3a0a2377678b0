"""What real rooms add to a drawn one: furniture lining the walls, and doorways onto the space beyond.

Both change the images, never the labels: the label is the drawn room's layout, amodal behind the
furniture (the public datasets label the walls, not the sofa in front of them) and closed across
a doorway (the opening is part of this room's wall). Each draws from the stream it is given, and
nothing when off, so a room without them is the room :func:`mlc.synth.rooms.random_room` drew.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import shapely

from mlc.synth.rooms import STYLES, Box, Doorway, RoomSpec, against_wall, polygon_coords, random_material

CLUTTER_WIDTH_M, CLUTTER_DEPTH_M = (0.8, 2.2), (0.4, 0.9)  # sofas, beds, sideboards, desks
CLUTTER_HEIGHT_M, CLUTTER_TALL_M, CLUTTER_TALL_SHARE = (0.4, 1.0), (1.6, 2.1), 0.25  # and some wardrobes


def add_clutter(spec: RoomSpec, share: float, rng: np.random.Generator) -> RoomSpec:
    """``spec`` with boxes added against its walls until about ``share`` of the wall length is
    lined (less where the walls are full): the sofas, beds and cabinets of furnished rooms, which
    hide the wall's foot from every camera. The labels stay amodal (the room's walls)."""
    if not 0 <= share <= 1:
        raise ValueError(f"clutter must be a share of the wall length in [0, 1], got {share}")
    footprint = spec.footprint_xz
    edges = np.roll(footprint, -1, axis=0) - footprint
    lengths = np.linalg.norm(edges, axis=1)
    room = shapely.Polygon(footprint).buffer(-0.01)
    placed = [shapely.Polygon(box.footprint_xz) for box in spec.furniture]
    added: list[Box] = []
    lined = 0.0
    for _ in range(200):
        if lined >= share * lengths.sum():
            break
        k = int(rng.choice(len(footprint), p=lengths / lengths.sum()))
        width, depth = rng.uniform(*CLUTTER_WIDTH_M), rng.uniform(*CLUTTER_DEPTH_M)
        if lengths[k] < width + 0.2:
            continue
        corners = against_wall(
            footprint[k], footprint[(k + 1) % len(footprint)], rng.uniform(0.1, lengths[k] - width - 0.1), width, depth
        )
        candidate = shapely.Polygon(corners)
        if not room.contains(candidate) or any(candidate.distance(other) < 0.05 for other in placed):
            continue
        tall = rng.random() < CLUTTER_TALL_SHARE
        height = min(rng.uniform(*(CLUTTER_TALL_M if tall else CLUTTER_HEIGHT_M)), spec.room_height - 0.3)
        material = random_material(
            rng,
            ("wood", "carpet", "plaster"),
            STYLES["target"].floor_palette + STYLES["target"].wall_palette,
            (0.1, 0.3),
        )
        placed.append(candidate)
        added.append(Box(footprint_xz=polygon_coords(candidate), height=float(height), material=material))
        lined += width
    return replace(spec, furniture=spec.furniture + tuple(added))


DOOR_WIDTH_M, DOOR_HEIGHT_M = (0.8, 1.8), (2.0, 2.3)  # doors and wide openings
OPENING_SHARE = 0.3  # of the doorways: openings up to the ceiling (to a corridor or an open-plan room)
BEYOND_DEPTH_M, BEYOND_SIDE_M = (1.5, 4.0), (0.3, 2.5)  # the space beyond: depth, and reach past each jamb


def add_doorways(spec: RoomSpec, count: int, rng: np.random.Generator) -> RoomSpec:
    """``spec`` with up to ``count`` doorways in walls long enough for one, clear of the furniture
    against them, each opening onto a rectangular space beyond that does not overlap the room
    (fewer where the walls leave no place)."""
    if count < 0:
        raise ValueError(f"doorways must be at least 0, got {count}")
    footprint = spec.footprint_xz
    room = shapely.Polygon(footprint)
    boxes = shapely.union_all([shapely.Polygon(b.footprint_xz) for b in spec.furniture])
    lengths = np.linalg.norm(np.roll(footprint, -1, axis=0) - footprint, axis=1)
    doorways: list[Doorway] = []
    taken = shapely.GeometryCollection()
    for _ in range(30 * count):
        if len(doorways) == count:
            break
        k = int(rng.choice(len(footprint), p=lengths / lengths.sum()))
        width = rng.uniform(*DOOR_WIDTH_M)
        if lengths[k] < width + 0.4:
            continue
        start = rng.uniform(0.2, lengths[k] - width - 0.2)
        opening = rng.random() < OPENING_SHARE
        height = spec.room_height if opening else min(rng.uniform(*DOOR_HEIGHT_M), spec.room_height - 0.1)
        along = (footprint[(k + 1) % len(footprint)] - footprint[k]) / lengths[k]
        outward = np.array([along[1], -along[0]])  # right of a counter-clockwise edge
        before, after, depth = rng.uniform(*BEYOND_SIDE_M), rng.uniform(*BEYOND_SIDE_M), rng.uniform(*BEYOND_DEPTH_M)
        near, far = footprint[k] + along * (start - before), footprint[k] + along * (start + width + after)
        beyond = shapely.Polygon([near, far, far + outward * depth, near + outward * depth])
        gap = shapely.LineString([footprint[k] + along * start, footprint[k] + along * (start + width)])
        clear = gap.buffer(0.1).intersection(boxes).is_empty and (taken.is_empty or gap.distance(taken) > 0.3)
        if clear and beyond.intersection(room).area < 1e-6 and beyond.intersection(taken).area < 1e-6:
            wall = random_material(rng, ("plaster", "wallpaper"), STYLES["target"].wall_palette, (0.15, 0.5))
            doorways.append(Doorway(k, float(start), float(width), float(height), polygon_coords(beyond), wall))
            taken = shapely.union_all([taken, gap, beyond])
    return replace(spec, doorways=tuple(doorways))
