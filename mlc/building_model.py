"""The building in 3D: every room's floor, walls and ceiling as one glTF binary (``building.glb``).

One node per room, named after the room, with three meshes (``<room>/floor``, ``<room>/walls``,
``<room>/ceiling``). Their vertices are in the world of the poses, as the GeoJSON plan's: ``x`` and
``z`` as its rings, ``y`` down (the poses' convention), the floor at the room's ``floor_y`` and the
ceiling ``height`` above it. glTF's ``y`` points up, so the root node ``building`` turns everything by
180 degrees about ``x``: any glTF viewer (Blender, https://gltf-viewer.donmccurdy.com, ``trimesh``)
shows the rooms upright, and a room's mesh read without the root's turn is in pose coordinates.
Faces are double-sided, so that the rooms can be looked into from above as from inside.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import shapely
import trimesh
from shapely.geometry.polygon import orient

from mlc.atomic import write_bytes_atomic
from mlc.footprints import Footprint

SURFACES = {"floor": (176, 152, 120, 255), "walls": (232, 228, 220, 255), "ceiling": (250, 250, 250, 110)}
# A room whose height is unknown is drawn this high (metres, or units of up-to-scale poses) so that it still shows.
UNKNOWN_HEIGHT = 2.5
UPRIGHT = trimesh.transformations.rotation_matrix(math.pi, [1.0, 0.0, 0.0])  # pose world (y down) to glTF (y up)


def room_surfaces(room: Footprint) -> dict[str, trimesh.Trimesh]:
    """The floor, walls and ceiling of ``room`` in the world of its poses (``y`` down)."""
    ring = np.asarray(orient(shapely.Polygon(room.polygon), 1.0).exterior.coords)[:-1]
    height = room.height if math.isfinite(room.height) else UNKNOWN_HEIGHT
    floor_y, ceiling_y = room.floor_y, room.floor_y - height

    def lifted(points: np.ndarray, y: float) -> np.ndarray:
        return np.column_stack([points[:, 0], np.full(len(points), y), points[:, 1]])

    triangles = shapely.constrained_delaunay_triangles(shapely.Polygon(ring)).geoms
    flat = np.vstack([np.asarray(triangle.exterior.coords)[:3] for triangle in triangles])  # 3 points a triangle
    flat_faces = np.arange(len(flat)).reshape(-1, 3)  # the ceiling takes them the other way round
    floor = trimesh.Trimesh(lifted(flat, floor_y), flat_faces)
    ceiling = trimesh.Trimesh(lifted(flat, ceiling_y), flat_faces[:, ::-1])
    count = len(ring)
    corners = np.vstack([lifted(ring, floor_y), lifted(ring, ceiling_y)])  # bottom corners, then top corners
    following = (np.arange(count) + 1) % count
    bottom, top = np.arange(count), np.arange(count) + count
    faces = np.vstack(
        [np.column_stack([bottom, following, following + count]), np.column_stack([bottom, following + count, top])]
    )
    return {"floor": floor, "walls": trimesh.Trimesh(corners, faces), "ceiling": ceiling}


def building_scene(rooms: Mapping[str, Footprint]) -> trimesh.Scene:
    """A scene of ``rooms`` (by name): the root ``building`` turned upright, under it one node per room."""
    scene = trimesh.Scene()
    scene.graph.update(frame_from=scene.graph.base_frame, frame_to="building", matrix=UPRIGHT)
    for name, room in rooms.items():
        if len(room.polygon) < 3:
            continue
        scene.graph.update(frame_from="building", frame_to=name, matrix=np.eye(4))
        for surface, mesh in room_surfaces(room).items():
            mesh.visual = trimesh.visual.TextureVisuals(
                material=trimesh.visual.material.PBRMaterial(
                    name=surface,
                    baseColorFactor=SURFACES[surface],
                    doubleSided=True,
                    alphaMode="BLEND" if SURFACES[surface][3] < 255 else "OPAQUE",
                )
            )
            scene.add_geometry(
                mesh, geom_name=f"{name}/{surface}", node_name=f"{name}/{surface}", parent_node_name=name
            )
    return scene


def write_building_model(path: Path, rooms: Mapping[str, Footprint]) -> Path:
    """``path`` (a ``.glb``) with the rooms' floors, walls and ceilings (:func:`building_scene`), written atomically."""
    write_bytes_atomic(Path(path), building_scene(rooms).export(file_type="glb"))
    return Path(path)
