"""Vectorised ray casting of equirectangular panoramas of a :class:`RoomSpec`.

Every column of a gravity-aligned panorama shares one horizontal direction, so the room shell
costs one ray-polygon intersection per column: a pixel of latitude ``phi`` meets the floor at
horizontal distance ``cam_h / tan(phi)``, the ceiling at ``(room_height - cam_h) / tan(-phi)``,
and the nearest wall at the column's wall distance, whichever comes first. Furniture boxes are
intersected per column the same way (side faces and the top face). The visible floor-wall
boundary is therefore exactly the ground-truth label of :func:`footprint_boundaries` (nearest
wall, furniture ignored), which the tests check pixel by pixel on a flat-shaded rendering.

Shading groups the pixels by the patch they show (one material on one plane) with one sort, so
that each material is evaluated on a slice rather than under a mask of the whole image, and the
lights are summed in one compiled pass (numba): together with the compiled noise of
:mod:`mlc.synth.textures`, about twice the frames per second of masks and numpy temporaries, with
the same pixels (docs/experiments/models.md, "Synthetic renderer").
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numba
import numpy as np

from mlc.geometry import column_longitudes, row_latitudes
from mlc.synth.layout import ray_edge_distances, ray_polygon_hits
from mlc.synth.rooms import Doorway, RoomSpec
from mlc.synth.textures import Material, albedo

# Surface classes of a rendered pixel. Not the boundary rows of mlc.geometry (CEILING, FLOOR = 0, 1):
# the prefix keeps the two apart.
SURFACE_FLOOR, SURFACE_CEILING, SURFACE_WALL, SURFACE_BOX_SIDE, SURFACE_BOX_TOP = 0, 1, 2, 3, 4
# Flat shading (for tests): one plain colour per surface class.
FLAT_COLORS = {SURFACE_FLOOR: (200, 40, 40), SURFACE_CEILING: (40, 200, 40), SURFACE_WALL: (40, 40, 200)}
LIGHT_FALLOFF_M = 2.5


def _ray_convex_span(
    origin_xz: np.ndarray, directions_xz: np.ndarray, polygon_xz: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Entry and exit distances of rays through a convex polygon the origin is outside of, and the entry edge.

    Returns (R,) ``t_in``, ``t_out`` (``inf`` for a miss) and the entry edge index (-1 for a miss).
    """
    t = ray_edge_distances(origin_xz, directions_xz, polygon_xz)
    entry_edge = t.argmin(axis=1)
    t_in = t[np.arange(len(t)), entry_edge]
    hit = np.isfinite(t_in)
    t_out = np.where(np.isfinite(t), t, -np.inf).max(axis=1)
    return t_in, np.where(hit, t_out, np.inf), np.where(hit, entry_edge, -1)


def _edge_frames(polygon_xz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit direction (K, 2) of each edge and its left normal (inward for a counter-clockwise polygon)."""
    edges = np.roll(polygon_xz, -1, axis=0) - polygon_xz
    along = edges / np.linalg.norm(edges, axis=1, keepdims=True)
    return along, np.stack([-along[:, 1], along[:, 0]], axis=1)


def render_panorama(
    spec: RoomSpec, pose: np.ndarray, cam_h: float, height: int, *, flat: bool = False, noise_seed: int = 0
) -> np.ndarray:
    """Render an ``(height, 2 * height, 3)`` uint8 RGB panorama from a gravity-aligned camera.

    ``pose``: camera-to-world; ``cam_h``: camera height above the floor (the floor is the world
    plane y = camera y + cam_h). ``flat``: plain colours per surface class, no furniture, no
    lights, no sensor effects (for checking labels against pixels).
    """
    pose = np.asarray(pose, dtype=np.float64)
    if abs(pose[1, 1] - 1.0) > 1e-9:
        raise ValueError("render_panorama needs a gravity-aligned pose (rotation about the y axis only)")
    if not 0 < cam_h < spec.room_height:
        raise ValueError(f"cam_h must lie between the floor and the ceiling: 0 < {cam_h} < {spec.room_height}")
    width = 2 * height
    theta = column_longitudes(width)
    directions = np.stack([np.sin(theta), np.zeros(width), np.cos(theta)], axis=1) @ pose[:3, :3].T
    dir_xz = directions[:, [0, 2]]
    origin = pose[[0, 2], 3]
    wall_distance, wall_index = ray_polygon_hits(origin, dir_xz, spec.footprint_xz)
    if not np.all(np.isfinite(wall_distance)):
        raise ValueError("the camera is not inside the room")

    tan_phi = np.tan(row_latitudes(height))[:, None]  # (H, 1); positive below the horizon
    with np.errstate(divide="ignore"):
        plane_distance = np.where(tan_phi > 0, cam_h / tan_phi, (spec.room_height - cam_h) / -tan_phi)
    hits_wall = plane_distance > wall_distance[None]
    distance = np.where(hits_wall, wall_distance[None], plane_distance)  # horizontal, (H, W)
    surface = np.where(hits_wall, SURFACE_WALL, np.where(tan_phi > 0, SURFACE_FLOOR, SURFACE_CEILING))
    element = np.where(hits_wall, wall_index[None], 0)  # wall, or box, index
    for first_wall, doorway in zip(_first_walls_beyond(spec), spec.doorways):
        distance, surface, element = _through_doorway(
            doorway,
            first_wall,
            spec,
            origin,
            dir_xz,
            wall_distance,
            wall_index,
            tan_phi,
            cam_h,
            plane_distance,
            (distance, surface, element),
        )

    if flat:
        image = np.zeros((height, width, 3), dtype=np.uint8)
        for kind, color in FLAT_COLORS.items():
            image[surface == kind] = color
        return image

    distance, surface, element, box_edge = _in_front_of_furniture(
        spec, origin, dir_xz, tan_phi, cam_h, distance, surface, element
    )

    # World coordinates of every visible point (y down; floor at floor_y).
    x = origin[0] + distance * dir_xz[None, :, 0]
    z = origin[1] + distance * dir_xz[None, :, 1]
    drop = distance * tan_phi  # below the camera
    floor_y = pose[1, 3] + cam_h
    above_floor = cam_h - drop
    patches, index = _patches(spec, surface, element, box_edge)
    color = _albedo(patches, index, x, z, above_floor)
    image = _lit(spec, color, patches, index, (x, floor_y - above_floor, z))
    return _sensor(spec, image, noise_seed)


def _first_walls_beyond(spec: RoomSpec) -> list[int]:
    """The wall number of each doorway's first wall beyond: the room's walls come first, then each
    space beyond's, doorway by doorway."""
    counts = [len(spec.footprint_xz), *(len(d.beyond_xz) for d in spec.doorways)]
    return list(np.cumsum(counts)[:-1])


def _through_doorway(
    doorway: Doorway,
    first_wall: int,
    spec: RoomSpec,
    origin: np.ndarray,
    dir_xz: np.ndarray,
    wall_distance: np.ndarray,
    wall_index: np.ndarray,
    tan_phi: np.ndarray,
    cam_h: float,
    plane_distance: np.ndarray,
    seen: tuple[np.ndarray, np.ndarray, np.ndarray],
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``seen`` (distance, surface, element per pixel) where the pixels whose ray crosses the wall's
    line inside ``doorway`` go on to the floor, ceiling or far walls of the space beyond."""
    distance, surface, element = (array.copy() for array in seen)
    along, _ = _edge_frames(spec.footprint_xz)
    hits = origin + wall_distance[:, None] * dir_xz
    u = (hits - spec.footprint_xz[doorway.edge]) @ along[doorway.edge]
    columns = np.flatnonzero((wall_index == doorway.edge) & (u >= doorway.start) & (u <= doorway.start + doorway.width))
    if not len(columns):
        return distance, surface, element
    t = ray_edge_distances(origin, dir_xz[columns], doorway.beyond_xz)
    exits = np.where(np.isfinite(t), t, -np.inf)
    t_out, exit_wall = exits.max(axis=1), exits.argmax(axis=1)
    # Height above the floor where each pixel's ray crosses the wall's line: below the floor, the
    # floor was hit first; above the doorway's top, the wall over it is what is seen.
    crossing = cam_h - wall_distance[columns][None] * tan_phi
    through = (crossing >= 0) & (crossing < doorway.height)
    far_wall = plane_distance > t_out[None]
    beyond_surface = np.where(far_wall, SURFACE_WALL, np.where(tan_phi > 0, SURFACE_FLOOR, SURFACE_CEILING))
    distance[:, columns] = np.where(through, np.where(far_wall, t_out[None], plane_distance), distance[:, columns])
    surface[:, columns] = np.where(through, beyond_surface, surface[:, columns])
    element[:, columns] = np.where(through & far_wall, first_wall + exit_wall[None], element[:, columns])
    return distance, surface, element


def _walls(spec: RoomSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[Material]]:
    """Every wall the renderer can show, numbered as ``element`` numbers them: the room's, then
    each doorway's walls beyond. Their starts (M, 2), directions and normals (towards the inside
    of their space), and materials."""
    polygons = [spec.footprint_xz, *(d.beyond_xz for d in spec.doorways)]
    materials = [*spec.walls, *(d.wall for d in spec.doorways for _ in d.beyond_xz)]
    frames = [_edge_frames(polygon) for polygon in polygons]
    starts = np.concatenate(polygons)
    return starts, np.concatenate([f[0] for f in frames]), np.concatenate([f[1] for f in frames]), materials


def _in_front_of_furniture(
    spec: RoomSpec,
    origin: np.ndarray,
    dir_xz: np.ndarray,
    tan_phi: np.ndarray,
    cam_h: float,
    distance: np.ndarray,
    surface: np.ndarray,
    element: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The pixels where a box's side or top is nearer than the room's surfaces: their distance,
    surface class, box index and (sides) the box edge hit."""
    distance, surface, element, box_edge = distance.copy(), surface.copy(), element.copy(), np.zeros_like(element)
    for b, box in enumerate(spec.furniture):
        t_in, t_out, entry = _ray_convex_span(origin, dir_xz, box.footprint_xz)
        # Only the columns whose ray meets the box can show it: a box covers a few of them.
        columns = np.flatnonzero(np.isfinite(t_in))
        if not len(columns):
            continue
        t_in, t_out, entry, near = t_in[columns], t_out[columns], entry[columns], distance[:, columns]
        drop_in = t_in[None] * tan_phi  # how far below the camera the ray is on entering
        top_drop = cam_h - box.height
        side = (drop_in >= top_drop) & (drop_in <= cam_h) & (t_in[None] < near)
        with np.errstate(divide="ignore", invalid="ignore"):
            top_distance = np.where(tan_phi > 0, top_drop / tan_phi, np.inf)  # (H, 1)
        top = (top_drop > 0) & (drop_in < top_drop) & (top_distance <= t_out[None]) & (top_distance < near) & ~side
        distance[:, columns] = np.where(side, t_in[None], np.where(top, top_distance, near))
        surface[:, columns] = np.where(side, SURFACE_BOX_SIDE, np.where(top, SURFACE_BOX_TOP, surface[:, columns]))
        element[:, columns] = np.where(side | top, b, element[:, columns])
        box_edge[:, columns] = np.where(side, entry[None], box_edge[:, columns])
    return distance, surface, element, box_edge


@dataclass(frozen=True)
class _Patch:
    """One material on one plane: what a group of pixels shows. On a vertical plane (a wall or a box
    side) the texture's ``u`` runs along ``along`` from ``start`` and ``v`` is the height above the
    floor; on a horizontal one (``start`` None) they are world x and z."""

    material: Material
    normal: tuple[float, float, float]  # towards the camera's side
    start: np.ndarray | None = None
    along: np.ndarray | None = None
    shade: float = 1.0


def _patches(
    spec: RoomSpec, surface: np.ndarray, element: np.ndarray, box_edge: np.ndarray
) -> tuple[list[_Patch], np.ndarray]:
    """Every patch the room can show, and each pixel's patch number: floor, ceiling, the walls in
    ``element``'s numbering, then each box's top and sides."""
    starts, along, inward, materials = _walls(spec)
    patches = [_Patch(spec.floor, (0.0, -1.0, 0.0)), _Patch(spec.ceiling, (0.0, 1.0, 0.0))]
    patches += [
        _Patch(materials[k], (inward[k, 0], 0.0, inward[k, 1]), starts[k], along[k]) for k in range(len(materials))
    ]
    first_patch_of_box = []
    for box in spec.furniture:
        first_patch_of_box.append(len(patches))
        patches.append(_Patch(box.material, (0.0, -1.0, 0.0)))
        box_along, box_inward = _edge_frames(box.footprint_xz)
        # Slightly darker than the top: furniture sides catch less light.
        patches += [
            _Patch(box.material, (-box_inward[k, 0], 0.0, -box_inward[k, 1]), box.footprint_xz[k], box_along[k], 0.85)
            for k in range(len(box.footprint_xz))
        ]
    index = np.where(surface == SURFACE_CEILING, 1, 0).astype(np.int16)
    walls, tops, sides = surface == SURFACE_WALL, surface == SURFACE_BOX_TOP, surface == SURFACE_BOX_SIDE
    first = np.asarray(first_patch_of_box, dtype=np.int16)
    index[walls] = 2 + element[walls]
    index[tops] = first[element[tops]]
    index[sides] = first[element[sides]] + 1 + box_edge[sides]
    return patches, index


def _albedo(
    patches: list[_Patch], index: np.ndarray, x: np.ndarray, z: np.ndarray, above_floor: np.ndarray
) -> np.ndarray:
    """Per pixel (H, W, 3), the colour of its patch's material at the visible point."""
    # The pixels sorted by patch once (a radix sort: the numbers are int16), so that each patch is
    # a slice rather than a mask over the whole image.
    order = np.argsort(index.ravel(), kind="stable")
    ends = np.cumsum(np.bincount(index.ravel(), minlength=len(patches)))
    x, z, above_floor = (values.ravel()[order] for values in (x, z, above_floor))
    by_patch = np.empty((index.size, 3))  # every pixel is in one patch
    for patch, begin, end in zip(patches, [0, *ends[:-1]], ends):
        if begin == end:
            continue
        if patch.start is None:
            u, v = x[begin:end], z[begin:end]
        else:
            u = (x[begin:end] - patch.start[0]) * patch.along[0] + (z[begin:end] - patch.start[1]) * patch.along[1]
            v = above_floor[begin:end]
        by_patch[begin:end] = patch.shade * albedo(patch.material, u, v)
    color = np.empty_like(by_patch)
    color[order] = by_patch
    return color.reshape(index.shape + (3,))


def _lit(
    spec: RoomSpec,
    color: np.ndarray,
    patches: list[_Patch],
    index: np.ndarray,
    points: tuple[np.ndarray, np.ndarray, np.ndarray],
) -> np.ndarray:
    """Ambient plus Lambertian lights with distance falloff, times the exposure. ``index``: each
    pixel's patch (whose normal it has), ``points``: the visible points' world x, y and z (H, W)."""
    lights = np.array([[*light.position, light.intensity, *light.color] for light in spec.lights]).reshape(-1, 7)
    normals = np.array([patch.normal for patch in patches])
    return _shaded(color, normals, index, *points, lights, spec.ambient, spec.sensor.exposure)


@numba.njit(cache=True)
def _shaded(
    color: np.ndarray,
    normals: np.ndarray,
    index: np.ndarray,
    xs: np.ndarray,
    ys: np.ndarray,
    zs: np.ndarray,
    lights: np.ndarray,
    ambient: float,
    exposure: float,
) -> np.ndarray:  # pragma: no cover - compiled
    """``color`` (H, W, 3) lit by ``lights`` (L, 7: position, intensity, RGB colour): compiled, one
    pass over the pixels, where numpy took 6 times as long through its temporaries."""
    height, width = color.shape[0], color.shape[1]
    image = np.empty_like(color)
    for row in range(height):
        for column in range(width):
            x, y, z = xs[row, column], ys[row, column], zs[row, column]
            normal = normals[index[row, column]]
            red = green = blue = ambient  # scalars: a small array per pixel would cost more than the light
            for light in range(lights.shape[0]):
                dx, dy, dz = lights[light, 0] - x, lights[light, 1] - y, lights[light, 2] - z
                squared = dx * dx + dy * dy + dz * dz
                facing = normal[0] * dx + normal[1] * dy + normal[2] * dz
                lambert = max(facing / max(np.sqrt(squared), 1e-6), 0.0)
                weight = lights[light, 3] * lambert / (1.0 + squared / LIGHT_FALLOFF_M**2)
                red += weight * lights[light, 4]
                green += weight * lights[light, 5]
                blue += weight * lights[light, 6]
            image[row, column, 0] = color[row, column, 0] * red * exposure
            image[row, column, 1] = color[row, column, 1] * green * exposure
            image[row, column, 2] = color[row, column, 2] * blue * exposure
    return image


def _sensor(spec: RoomSpec, image: np.ndarray, noise_seed: int) -> np.ndarray:
    """Blur (scaled with the image height) and noise of the sensor, as uint8."""
    height = image.shape[0]
    rng = np.random.default_rng(noise_seed)
    if spec.sensor.blur_px > 0:
        image = cv2.GaussianBlur(image, (0, 0), spec.sensor.blur_px * height / 512)
    image = image + rng.normal(0.0, spec.sensor.noise_std, image.shape)
    return (np.clip(image, 0.0, 1.0) * 255 + 0.5).astype(np.uint8)
