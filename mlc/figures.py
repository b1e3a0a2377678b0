"""Figures of a fixed size in pixels, drawn without pyplot and written whole (:mod:`mlc.pictures`, :mod:`mlc.curves`).

Every figure is drawn on its own :class:`matplotlib.figure.Figure` with the Agg canvas, never
through ``pyplot``, so pictures can be drawn from several threads; each PNG is rendered in memory
and written atomically: a reader never sees half a picture.
"""

from __future__ import annotations

from io import BytesIO
from pathlib import Path

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from mlc.atomic import write_bytes_atomic

DPI = 100
# Pixel sizes (width, height) of the pictures.
DENSITY_SIZE = (1000, 500)
OVERLAY_SIZE = (1000, 560)
OUTLINES_SIZE = (600, 600)


def figure(size: tuple[int, int], layout: str | None = None) -> Figure:
    """A figure of ``size`` pixels (width, height) on the Agg canvas (no pyplot state)."""
    drawn = Figure(figsize=(size[0] / DPI, size[1] / DPI), dpi=DPI, layout=layout)
    FigureCanvasAgg(drawn)
    return drawn


def save(drawn: Figure, path: Path) -> Path:
    """Render a figure to PNG bytes and write them atomically to ``path``; returns ``path``."""
    buffer = BytesIO()
    drawn.savefig(buffer, format="png", dpi=DPI)  # no bbox_inches="tight": the size stays fixed
    path = Path(path)
    write_bytes_atomic(path, buffer.getvalue())
    return path
