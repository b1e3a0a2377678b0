"""Multi-view consistency on an analytic room: what pseudo-labels and H_MLC do to a noisy model.

An L-shaped room is seen from several cameras. A simulated layout model in a new domain gets
every frame's boundaries wrong (a per-frame bias plus per-column noise); the multi-view
pseudo-labels pull them back towards the truth, and H_MLC tells the three apart without
looking at the truth.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mlc.entropy import h_mlc
from mlc.pseudo_labels import multiview_pseudo_labels
from mlc.synth.layout import render_room_views

L_SHAPED_FOOTPRINT = np.array([[0.0, 0.0], [6.0, 0.0], [6.0, 3.0], [3.0, 3.0], [3.0, 6.0], [0.0, 6.0]])


@dataclass(frozen=True)
class DemoConfig:
    views: int = 12
    width: int = 1024
    noise_rad: float = 0.03
    seed: int = 0


def consistency_demo(config: DemoConfig) -> dict:
    """Errors (degrees, against the truth) and H_MLC (bits) of truth, noisy model and pseudo-labels."""
    rng = np.random.default_rng(config.seed)
    room = render_room_views(L_SHAPED_FOOTPRINT, config.views, config.width, rng)
    bias = rng.normal(0.0, config.noise_rad, size=(config.views, 2, 1))
    noisy = room.phi_coords + bias + rng.normal(0.0, config.noise_rad, size=room.phi_coords.shape)
    labels = multiview_pseudo_labels(noisy, room.poses, room.cam_h)

    def error_deg(phi: np.ndarray) -> float:
        return float(np.degrees(np.median(np.abs(phi - room.phi_coords))))

    return {
        "frames": config.views,
        "width": config.width,
        "median_error_deg": {"noisy_model": error_deg(noisy), "pseudo_labels": error_deg(labels.phi)},
        "h_mlc_bits": {
            "ground_truth": h_mlc(room.phi_coords, room.poses, room.cam_h),
            "noisy_model": h_mlc(noisy, room.poses, room.cam_h),
            "pseudo_labels": h_mlc(labels.phi, room.poses, room.cam_h),
        },
        "median_std_deg": float(np.degrees(np.nanmedian(labels.std))),
    }
