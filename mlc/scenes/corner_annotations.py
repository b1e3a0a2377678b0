"""Layouts annotated by their corners in the JSON of PanoAnnotator and LGT-Net (``layoutPoints``): each wall corner
on the camera's horizontal plane with its normalised longitude, the camera's and the room's height. Read into our
conventions (longitude 0 at the image centre, x right and z forward), so that a photograph annotated this way can be
scored like a rendered room (``tests/fixtures/real/README.md`` describes the fixture)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mlc.geometry import pose_matrix
from mlc.synth.layout import footprint_boundaries


@dataclass(frozen=True)
class CornerLayout:
    """A room seen from one camera: its corners' longitudes (rad) and horizontal distances (m), the heights (m)."""

    longitudes: np.ndarray
    distances: np.ndarray
    cam_h: float
    room_h: float

    @property
    def footprint(self) -> np.ndarray:
        """The corners ``(K, 2)`` as x, z on the floor, the camera at the origin."""
        return np.stack([self.distances * np.sin(self.longitudes), self.distances * np.cos(self.longitudes)], axis=1)


def read_corner_layout(path: Path) -> CornerLayout:
    """The layout annotated in ``path``; a file without the keys of the format is a ``ValueError`` naming it."""
    annotation = json.loads(Path(path).read_text())
    try:
        points = annotation["layoutPoints"]["points"]
        longitudes = np.array([2 * np.pi * (point["coords"][0] - 0.5) for point in points])
        distances = np.array([np.hypot(point["xyz"][0], point["xyz"][2]) for point in points])
        cam_h, room_h = float(annotation["cameraHeight"]), float(annotation["layoutHeight"])
    except (KeyError, IndexError, TypeError) as error:
        raise ValueError(
            f"{path}: not a corner annotation (layoutPoints, cameraHeight, layoutHeight): {error}"
        ) from None
    return CornerLayout(longitudes, distances, cam_h, room_h)


def corner_layout_boundaries(layout: CornerLayout, columns: int) -> np.ndarray:
    """The layout's ceiling and floor boundaries ``(2, columns)`` (float64), as the camera sees its walls."""
    pose = pose_matrix(np.eye(3), (0, -layout.cam_h, 0))
    return footprint_boundaries(layout.footprint, pose, layout.cam_h, layout.room_h, columns).astype(np.float64)
