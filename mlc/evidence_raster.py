"""How much a candidate room disagrees with its evidence, fast enough to score hundreds of candidates a room.

:func:`mlc.walls.fit_walls` weighs every simplification of a room's walls by the area where the room
and its evidence (an outline) disagree. Polygon overlays cost a millisecond each; here the evidence is
rasterised once, and a polygon's disagreement is a line integral around it (Green's theorem): with
``s = +1`` outside the evidence and ``-1`` inside, the disagreement of a polygon ``P`` is
``|E| + sum of s over P``, and the sum over ``P`` is, row by row, the running sum of ``s`` up to where
``P``'s right edges cross the row less the same up to where its left edges cross it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry.polygon import orient

# At most this many cells (coarser cells beyond), as the fused footprints' grid.
MAX_CELLS = 4_000_000


@dataclass(frozen=True)
class EvidenceRaster:
    """The evidence on a grid of square cells ``size`` wide from ``origin`` ``(x, z)``: ``left_sums[r, c]`` is the sum
    of ``s`` over the first ``c`` cells of row ``r``; ``evidence_area`` is the evidence's area on the grid."""

    origin: np.ndarray
    size: float
    left_sums: np.ndarray
    evidence_area: float

    @classmethod
    def of(cls, evidence: shapely.Polygon, size: float, margin: float) -> EvidenceRaster:
        """``evidence`` rasterised in cells of ``size`` (larger beyond ``MAX_CELLS``), ``margin`` around it: a cell is
        inside when its centre is."""
        low, high = np.array(evidence.bounds[:2]) - margin, np.array(evidence.bounds[2:]) + margin
        size = max(size, float(np.sqrt(np.prod(high - low) / MAX_CELLS)))
        columns, rows = np.ceil((high - low) / size).astype(int) + 1
        ring = np.asarray(orient(evidence, 1.0).exterior.coords)[:-1]
        grid = (ring - low) / size - 0.5
        _, row, cells_left, upward = crossings(grid, np.roll(grid, -1, axis=0), rows, columns)
        # Left to right along a row, a downward edge enters the room and an upward one leaves it.
        entering = np.zeros((rows, columns + 1), np.int32)
        np.add.at(entering, (row, cells_left), -upward)
        inside = np.cumsum(entering, axis=1)[:, :columns] > 0
        signs = 1 - 2 * inside.astype(np.int32)
        left_sums = np.concatenate([np.zeros((rows, 1), np.int64), np.cumsum(signs, axis=1)], axis=1)
        return cls(origin=low, size=size, left_sums=left_sums, evidence_area=float(inside.sum()) * size**2)

    def disagreement(self, corners: np.ndarray) -> float:
        """The area where the counter-clockwise polygon ``corners`` ``(K, 2)`` and the evidence disagree (for a polygon
        that crosses itself, its parts weigh by how many times it winds round them); infinite for a polygon that
        leaves the grid."""
        corners = np.asarray(corners, dtype=np.float64)
        return self.evidence_area + float(self.path_integrals([np.vstack([corners, corners[:1]])])[0])

    def path_integrals(self, paths: list[np.ndarray]) -> np.ndarray:
        """The line integral of the running sums of ``s`` along each polyline of ``paths`` (each ``(M, 2)``), in one
        pass: round a closed path, the sum of ``s`` over the area it encloses; along an open one, its share of that
        sum, so that two paths between the same points differ by the sum over the area between them. Infinite for
        a path that leaves the grid."""
        rows, columns = self.left_sums.shape[0], self.left_sums.shape[1] - 1
        grids = [(np.asarray(path, dtype=np.float64) - self.origin) / self.size - 0.5 for path in paths]
        off_grid = np.array([np.any(grid < 0) or np.any(grid > [columns - 1, rows - 1]) for grid in grids])
        owner = np.repeat(np.arange(len(grids)), [len(grid) - 1 for grid in grids])  # each edge's path
        starts = np.vstack([grid[:-1] for grid in grids])
        ends = np.vstack([grid[1:] for grid in grids])
        edge, row, cells_left, upward = crossings(starts, ends, rows, columns)
        sums = np.bincount(owner[edge], weights=upward * self.left_sums[row, cells_left], minlength=len(grids))
        return np.where(off_grid, math.inf, sums * self.size**2)


def crossings(
    start: np.ndarray, end: np.ndarray, rows: int, columns: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Where the edges from ``start`` to ``end`` ``(E, 2)`` (in cell-centre coordinates: cell ``(c, r)``'s centre at
    ``(c, r)``) cross the rows of cell centres: per crossing its edge, its row, how many cells of the row lie left
    of it, and +1 for an edge going up the rows (-1 down). Rows and cells beyond the grid are clipped to its edge."""
    low, high = np.minimum(start[:, 1], end[:, 1]), np.maximum(start[:, 1], end[:, 1])
    first = np.clip(np.ceil(low), 0, rows).astype(np.int64)
    counts = np.maximum(np.clip(np.ceil(high), 0, rows).astype(np.int64) - first, 0)  # rows [first, first + count)
    edge = np.repeat(np.arange(len(start)), counts)
    row = first[edge] + (np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts))
    along = (row - start[edge, 1]) / (end[edge, 1] - start[edge, 1])
    x = start[edge, 0] + along * (end[edge, 0] - start[edge, 0])
    cells_left = np.clip(np.ceil(x), 0, columns).astype(np.int64)
    return edge, row, cells_left, np.where(end[edge, 1] > start[edge, 1], 1, -1)
