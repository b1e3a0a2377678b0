"""Pictures of a room as PNG files, after the figures of the 360-MLC paper (NeurIPS 2022).

* :func:`density_map_png`: top-view density maps of a room's floor boundaries before and after
  adaptation, side by side, each titled with its H_MLC (paper Fig. 2 and 7).
* :func:`pseudo_label_overlay_png`: one frame's panorama with the other frames' boundaries
  re-projected into it, the pseudo-label and its uncertainty band (paper Fig. 4).
* :func:`mlc.curves.h_mlc_curve_png`: H_MLC per epoch, the selected epoch marked, and the GT 2D IoU on a
  second axis when known (paper Fig. 6).
* :func:`frame_outlines_png`: each frame's predicted (and ground-truth) floor outline in the top view.
* :func:`room_pictures`: the whole set for one :class:`mlc.scenes.Room`.

Conventions are those of architecture section 3: the top view plots world ``x`` to the right and
world ``z`` up (the view from above, y being down); rows of a panorama of ``H`` rows are
``v = (phi / pi + 0.5) * H - 0.5``. Every figure has a fixed size in pixels (the ``*_SIZE``
constants, width x height) and is drawn and written as :mod:`mlc.figures` says; the per-epoch
curve is :mod:`mlc.curves`.
"""

from __future__ import annotations

import re
import textwrap
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Literal

import matplotlib
import numpy as np
from matplotlib.colors import ListedColormap, LogNorm

from mlc.curves import epochs_png
from mlc.entropy import DEFAULT_GRID_SIZE, density_map, floor_points_world, map_grid_size, points_h_mlc, top_view_extent
from mlc.figures import DENSITY_SIZE, OUTLINES_SIZE, OVERLAY_SIZE
from mlc.figures import figure as _figure
from mlc.figures import save as _save
from mlc.geometry import CEILING, FLOOR, boundaries_to_world, latitude_rows, reproject, resample_columns
from mlc.pseudo_labels import PseudoLabels, multiview_pseudo_labels

_PRED_COLOUR, _GT_COLOUR = "tab:orange", "tab:blue"

# --- density maps ---------------------------------------------------------------------------


def density_map_png(
    before: np.ndarray,
    after: np.ndarray,
    path: Path,
    grid_size: float = DEFAULT_GRID_SIZE,
    labels: tuple[str, str] = ("before adaptation", "after adaptation"),
    title: str | None = None,
) -> Path:
    """Top-view density maps of a room's floor boundaries, ``before`` and ``after`` side by side.

    ``before``, ``after``: world floor points ``(P, 3)``, as :func:`mlc.entropy.floor_points_world`
    gives them. Both panels share one extent (:func:`mlc.entropy.top_view_extent`) and one logarithmic
    colour scale; each is titled with its H_MLC at ``grid_size``. Empty cells are white. Points
    spread too far for that grid are drawn on coarser cells (:func:`mlc.entropy.map_grid_size`).
    Writes a PNG of :data:`DENSITY_SIZE` pixels to ``path`` and returns ``path``.
    """
    extent = top_view_extent(before, after, grid_size=grid_size)
    cells = map_grid_size(extent, grid_size)
    if cells > grid_size:  # drawn on coarser cells; the titles' H_MLC stays at grid_size
        extent = top_view_extent(before, after, grid_size=cells)
    maps = [density_map(points, cells, extent) for points in (before, after)]
    positive = np.concatenate([m[m > 0] for m in maps])
    norm = LogNorm(vmin=float(positive.min()), vmax=float(positive.max())) if len(positive) else None
    # The light end of magma_r is cut off so that a cell of one point still shows on white.
    colours = ListedColormap(matplotlib.colormaps["magma_r"](np.linspace(0.25, 1.0, 256))).with_extremes(bad="white")

    figure = _figure(DENSITY_SIZE, layout="constrained")
    axes = figure.subplots(1, 2, sharex=True, sharey=True)
    image = None
    for ax, label, points, histogram in zip(axes, labels, (before, after), maps):
        image = ax.imshow(
            np.ma.masked_equal(histogram, 0.0),
            origin="lower",
            extent=extent,
            cmap=colours,
            norm=norm,
            interpolation="antialiased",
        )
        ax.set_title(f"{label}\nH_MLC = {points_h_mlc(points, grid_size):.3f} bits", fontsize=10)
        ax.set_xlabel("world x")
        ax.set_aspect("equal")
    axes[0].set_ylabel("world z")
    if image is not None and norm is not None:
        figure.colorbar(image, ax=list(axes), shrink=0.8, label="fraction of floor points per cell")
    if title:
        figure.suptitle(title, fontsize=10)
    return _save(figure, path)


# --- pseudo-label overlay -------------------------------------------------------------------


def columns_to_x(width_boundary: int, width_image: int) -> np.ndarray:
    """Image x (pixel centres, fractional) of the ``width_boundary`` columns of a boundary."""
    return (np.arange(width_boundary) + 0.5) * (width_image / width_boundary) - 0.5


def pseudo_label_overlay_png(
    image_rgb: np.ndarray,
    frame_index: int,
    phi_coords_all: np.ndarray,
    poses: np.ndarray,
    cam_h: np.ndarray,
    pseudo: PseudoLabels,
    path: Path,
    title: str | None = None,
    aggregate: str = "median",
) -> Path:
    """One frame's panorama with every other frame's boundaries re-projected into it (paper Fig. 4).

    ``image_rgb``: (H, W, 3) uint8 panorama of frame ``frame_index``; ``phi_coords_all``:
    (N, 2, Wb) boundaries of the room's frames (``Wb`` may differ from ``W``); ``poses``:
    (N, 4, 4) camera-to-world; ``cam_h``: (N,); ``pseudo``: the room's pseudo-labels,
    (N, 2, Wb) each. Draws the other frames' boundaries as small points (one colour per
    source frame), the frame's own estimate (dashed), its pseudo-label (``aggregate`` of the votes) and
    the band ``phi +- std`` where it has votes. Writes a PNG of :data:`OVERLAY_SIZE` pixels.

    Long because it draws one figure, layer by layer."""
    image = np.asarray(image_rgb)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"image_rgb must have shape (H, W, 3), got {image.shape}")
    phi_all = np.asarray(phi_coords_all, dtype=np.float64)
    n_frames = phi_all.shape[0]
    if not 0 <= frame_index < n_frames:
        raise ValueError(f"frame_index {frame_index} is out of range for {n_frames} frames")
    if pseudo.phi.shape != phi_all.shape:
        raise ValueError(f"pseudo-labels have shape {pseudo.phi.shape}, boundaries {phi_all.shape}")
    height, width = image.shape[:2]
    poses = np.asarray(poses, dtype=np.float64)
    world = boundaries_to_world(phi_all, poses, cam_h)  # (N, 2, Wb, 3)
    x_own = columns_to_x(phi_all.shape[2], width)

    figure = _figure(OVERLAY_SIZE)
    ax = figure.add_axes((0.01, 0.08, 0.98, 0.84))
    ax.imshow(image, interpolation="bilinear")
    colours = matplotlib.colormaps["tab10"]
    others = [j for j in range(n_frames) if j != frame_index]
    for k, j in enumerate(others):
        cols, phi = reproject(world[j].reshape(-1, 3), poses[frame_index], width)
        keep = cols >= 0
        ax.scatter(
            cols[keep],
            latitude_rows(phi[keep], height),
            s=4,
            color=colours(k % 10),
            linewidths=0,
            alpha=0.9,
            zorder=3,
            label="re-projected from other frames" if k == 0 else None,
        )
    for boundary in (CEILING, FLOOR):
        first = boundary == CEILING  # one legend entry per kind
        ax.plot(
            x_own,
            latitude_rows(phi_all[frame_index, boundary], height),
            color="magenta",
            lw=0.8,
            ls="--",
            label="own estimate" if first else None,
        )
        centre = pseudo.phi[frame_index, boundary].astype(np.float64)
        spread = pseudo.std[frame_index, boundary].astype(np.float64)
        voted = np.isfinite(spread)
        ax.fill_between(
            x_own,
            latitude_rows(centre - np.where(voted, spread, 0.0), height),
            latitude_rows(centre + np.where(voted, spread, 0.0), height),
            where=voted,
            color="lime",
            alpha=0.35,
            linewidth=0,
            label="pseudo-label +- std" if first else None,
        )
        ax.plot(
            x_own,
            latitude_rows(centre, height),
            color="lime",
            lw=1.0,
            label=f"pseudo-label ({aggregate})" if first else None,
        )
    ax.set_xlim(-0.5, width - 0.5)
    ax.set_ylim(height - 0.5, -0.5)
    ax.set_axis_off()
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, 0.0), ncol=4, fontsize=8, frameon=False, markerscale=4)
    figure.suptitle(
        title or f"frame {frame_index}: {len(others)} other frames re-projected, pseudo-label and uncertainty",
        fontsize=10,
    )
    return _save(figure, path)


# --- H_MLC per epoch ------------------------------------------------------------------------


# --- each frame's floor outline -------------------------------------------------------------


def frame_outlines_png(
    pred_phi: np.ndarray,
    gt_phi: np.ndarray | None,
    poses: np.ndarray,
    cam_h: np.ndarray,
    path: Path,
    title: str | None = None,
) -> Path:
    """Each frame's predicted (and ground-truth) floor outline in the top view: world ``x`` right, ``z`` up (not
    the room's fused footprint, which is the floor plan's: :mod:`mlc.floor_plan`).

    ``pred_phi``, ``gt_phi``: (N, 2, W) boundaries; only the floor row is used. Each frame's
    floor boundary is drawn as a closed polygon, predictions in orange and ground truth in
    blue, and the cameras as black dots. The view is cropped to the inliers of
    :func:`mlc.entropy.floor_points_world`, so a boundary near the horizon (lifted very far)
    does not shrink the room to a dot. Writes a PNG of :data:`OUTLINES_SIZE` pixels.
    """
    poses = np.asarray(poses, dtype=np.float64)
    sets = [("prediction", np.asarray(pred_phi), _PRED_COLOUR)]
    if gt_phi is not None:
        sets.insert(0, ("ground truth", np.asarray(gt_phi), _GT_COLOUR))
    cameras = poses[:, :3, 3]
    inliers = [cameras]
    figure = _figure(OUTLINES_SIZE)
    ax = figure.add_subplot()
    for label, phi, colour in sets:
        floor = boundaries_to_world(phi, poses, cam_h)[:, FLOOR]  # (N, W, 3)
        for k, polygon in enumerate(floor):
            closed = np.vstack([polygon, polygon[:1]])
            ax.plot(closed[:, 0], closed[:, 2], color=colour, lw=1.0, alpha=0.8, label=label if k == 0 else None)
        try:
            inliers.append(floor_points_world(phi, poses, cam_h))
        except ValueError:  # nothing could be lifted: the polygons are all NaN
            pass
    ax.scatter(cameras[:, 0], cameras[:, 2], s=18, color="black", zorder=3, label="cameras")
    points = np.concatenate(inliers)
    low, high = points[:, [0, 2]].min(axis=0), points[:, [0, 2]].max(axis=0)
    centre, half = (low + high) / 2, max(float((high - low).max()) / 2 * 1.1, 0.5)
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_aspect("equal")
    ax.set_xlabel("world x")
    ax.set_ylabel("world z")
    ax.grid(True, lw=0.3, alpha=0.5)
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(textwrap.fill(title or "frame outlines, top view", 70), fontsize=10)
    figure.tight_layout()
    return _save(figure, path)


# --- a room's set ---------------------------------------------------------------------------


def safe_name(name: str) -> str:
    """``name`` with every character other than letters, digits, ``_``, ``-`` and ``.`` replaced by ``_``."""
    cleaned = re.sub(r"[^A-Za-z0-9_.-]", "_", name).lstrip(".")
    return cleaned or "room"


def picture_paths(room_name: str, out_dir: Path) -> dict[str, Path]:
    """The file of each kind of picture of a room: ``<room>_<kind>.png`` under ``out_dir``."""
    stem = safe_name(room_name)
    return {kind: Path(out_dir) / f"{stem}_{kind}.png" for kind in ("density", "overlay", "outlines", "h_mlc")}


def _stack(boundaries: np.ndarray | Sequence[np.ndarray], width: int) -> np.ndarray:
    """Boundaries (N, 2, W_i) as one float64 array at ``width`` columns."""
    return np.stack([resample_columns(phi, width) for phi in boundaries]).astype(np.float64)


def room_pictures(
    room,
    before_phi: np.ndarray | Sequence[np.ndarray],
    after_phi: np.ndarray | Sequence[np.ndarray],
    out_dir: Path,
    pseudo_from: Literal["before", "after"] = "after",
    aggregate: str = "median",
    epochs: Sequence[Mapping[str, float]] | None = None,
    selected_epoch: int | None = None,
    note: str | None = None,
    selection: str = "official",
) -> dict[str, Path]:
    """Write the pictures of one :class:`mlc.scenes.Room` into ``out_dir``; returns ``{kind: path}``.

    ``before_phi``, ``after_phi``: the room's boundaries (N, 2, W) before and after adaptation
    (a list of (2, W_i) per frame is resampled to the first frame's width). The overlay shows
    the pseudo-labels (``aggregate`` of the votes) of ``pseudo_from``'s boundaries: ``before``
    for the ones a fine-tune learned from, ``after`` for the ones the adapted model would
    give. ``epochs``: optional
    per-epoch scores, each a mapping with ``"epoch"``, ``"h_mlc"`` and optionally ``"iou_2d"``
    and ``"selection_score"`` (rows of the ``scores`` table, scored by ``selection``);
    ``selected_epoch`` defaults to the lowest selection score. ``note``
    is added to the titles (e.g. that before and after are one model).

    Kinds and files (see :func:`picture_paths`): ``density`` (``<room>_density.png``),
    ``overlay`` (``<room>_overlay.png``, frame 0), ``outlines`` (``<room>_outlines.png``;
    ground truth drawn when every frame has a label) and ``h_mlc`` (``<room>_h_mlc.png``, only
    with ``epochs``).

    Long because it computes and writes the set of pictures in the order they are listed."""
    from mlc.scenes.files import read_label
    from mlc.scenes.images import decode_rgb

    frames = room.frames
    width = frames[0].width
    before = _stack(before_phi, width)
    after = _stack(after_phi, width)
    if before.shape != after.shape or before.shape[0] != len(frames):
        raise ValueError(f"{room.name}: before {before.shape} and after {after.shape} must be ({len(frames)}, 2, W)")
    poses, cam_h = room.poses, room.cam_h
    suffix = f" ({note})" if note else ""
    paths = picture_paths(room.name, out_dir)
    written: dict[str, Path] = {}

    written["density"] = density_map_png(
        floor_points_world(before, poses, cam_h),
        floor_points_world(after, poses, cam_h),
        paths["density"],
        title=f"{room.name}: floor boundaries, top view{suffix}",
    )

    voters = before if pseudo_from == "before" else after
    pseudo = multiview_pseudo_labels(voters, poses, cam_h, aggregate)
    image = decode_rgb(frames[0].image_path.read_bytes())
    written["overlay"] = pseudo_label_overlay_png(
        image,
        0,
        voters,
        poses,
        cam_h,
        pseudo,
        paths["overlay"],
        title=f"{frames[0].name}: other frames re-projected ({pseudo_from} adaptation), pseudo-label +- std{suffix}",
        aggregate=aggregate,
    )

    gt = None
    if all(frame.label_path is not None for frame in frames):
        gt = _stack([read_label(frame.label_path, frame.width) for frame in frames], width)
    written["outlines"] = frame_outlines_png(
        after,
        gt,
        poses,
        cam_h,
        paths["outlines"],
        title=f"{room.name}: predicted"
        + (" vs ground-truth" if gt is not None else "")
        + f" floor outlines of each frame{suffix}",
    )

    if epochs:
        written["h_mlc"] = epochs_png(
            list(epochs),
            selected_epoch,
            selection,
            paths["h_mlc"],
            title=f"{room.name}: selection score and H_MLC per epoch{suffix}",
        )
    return written
