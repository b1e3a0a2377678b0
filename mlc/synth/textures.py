"""Procedural materials evaluated per pixel from surface coordinates in metres.

Every material is a pure function of its parameters and of the 2D surface coordinates
``(u, v)`` of the visible point (floor and ceiling: world x and z; walls and furniture sides:
distance along the wall and height), so that a wall looks the same from every view, as a real
one does. Noise is value noise on an integer-hashed lattice: deterministic, no state.
The hash and the noise are numba ufuncs: every pixel of every texture asks for them, and one
compiled pass per pixel takes a tenth of the time of numpy's chain of temporaries.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

MATERIAL_KINDS = ("wood", "tiles", "carpet", "plaster", "wallpaper")


@dataclass(frozen=True)
class Material:
    """A surface: its pattern, two colours (RGB in [0, 1]), the pattern's size in metres and a seed."""

    kind: str
    base: tuple[float, float, float]
    accent: tuple[float, float, float]
    scale: float
    seed: int

    def __post_init__(self) -> None:
        if self.kind not in MATERIAL_KINDS:
            raise ValueError(f"material kind must be one of {MATERIAL_KINDS}, got {self.kind!r}")


@numba.njit(cache=True)
def _hash(i: float, j: float, seed: int) -> float:  # pragma: no cover - compiled
    """The value in [0, 1) of integer lattice point (i, j): an integer hash, 24 of its bits kept."""
    h = (np.int64(i) * 73856093) ^ (np.int64(j) * 19349663) ^ (seed * 83492791)
    h = (h ^ (h >> 13)) * 1274126177
    h = h ^ (h >> 16)
    return (h & 0xFFFFFF) / 16777216.0


@numba.vectorize(cache=True)  # compiled at the first call, not on import
def _lattice_hash(i: float, j: float, seed: int) -> float:  # pragma: no cover - compiled
    return _hash(i, j, seed)


@numba.vectorize(cache=True)
def _value_noise(u: float, v: float, cell: float, seed: int) -> float:  # pragma: no cover - compiled
    x, y = u / cell, v / cell
    i, j = np.floor(x), np.floor(y)
    fx, fy = x - i, y - j
    fx, fy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
    top = _hash(i, j, seed) * (1 - fx) + _hash(i + 1, j, seed) * fx
    bottom = _hash(i, j + 1, seed) * (1 - fx) + _hash(i + 1, j + 1, seed) * fx
    return top * (1 - fy) + bottom * fy


def lattice_hash(i: np.ndarray, j: np.ndarray, seed: int) -> np.ndarray:
    """Pseudo-random values in [0, 1) for integer lattice points (an integer hash)."""
    return _lattice_hash(i, j, seed)


def value_noise(u: np.ndarray, v: np.ndarray, cell: float, seed: int) -> np.ndarray:
    """Smooth noise in [0, 1) with features of about ``cell`` metres."""
    return _value_noise(u, v, cell, seed)


def fractal_noise(u: np.ndarray, v: np.ndarray, cell: float, seed: int, octaves: int = 3) -> np.ndarray:
    """Sum of ``octaves`` value noises at halving sizes, normalised to [0, 1)."""
    total, weight, norm = np.zeros_like(u), 1.0, 0.0
    for octave in range(octaves):
        total += weight * value_noise(u, v, cell / 2**octave, seed + 101 * octave)
        norm += weight
        weight *= 0.5
    return total / norm


def _mix(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Colours ``(..., 3)`` from ``a`` to ``b`` (each ``(3,)``) by ``t``."""
    return a + (b - a) * t[..., None]


def albedo(material: Material, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """RGB albedo ``(..., 3)`` in [0, 1] of ``material`` at surface coordinates ``u``, ``v`` (metres)."""
    base, accent = np.asarray(material.base), np.asarray(material.accent)
    s, seed = material.scale, material.seed
    if material.kind == "wood":
        # Planks of width s along u; grain stripes wobble with noise; each plank its own tint.
        plank = np.floor(v / s)
        grain = 0.5 + 0.5 * np.sin(u * 40.0 / s + 6.0 * value_noise(u, v, 0.3 * s, seed))
        color = _mix(base, accent, 0.6 * grain)
        tint = 0.8 + 0.4 * lattice_hash(plank, np.floor(u / (4 * s) + 7.3 * plank), seed)
        seam = (v / s - plank) < 0.04
        return np.clip(color * tint[..., None] * np.where(seam, 0.6, 1.0)[..., None], 0, 1)
    if material.kind == "tiles":
        fu, fv = u / s - np.floor(u / s), v / s - np.floor(v / s)
        grout = (fu < 0.05) | (fv < 0.05)
        variation = 0.9 + 0.2 * lattice_hash(np.floor(u / s), np.floor(v / s), seed)
        tile = np.broadcast_to(base, u.shape + (3,)) * variation[..., None]
        return np.clip(np.where(grout[..., None], accent, tile), 0, 1)
    if material.kind == "carpet":
        fibres = value_noise(u, v, 0.01 + 0.02 * s, seed)
        blotches = value_noise(u, v, 0.5 * s, seed + 1)
        return np.clip(_mix(base, accent, 0.25 * blotches) * (0.8 + 0.4 * fibres)[..., None], 0, 1)
    if material.kind == "plaster":
        shade = fractal_noise(u, v, s, seed)
        return np.clip(np.broadcast_to(base, u.shape + (3,)) * (0.88 + 0.24 * shade)[..., None], 0, 1)
    # wallpaper: vertical stripes of width s with a soft motif inside the stripes.
    stripe = (np.floor(u / s) % 2).astype(np.float64)
    motif = 0.5 + 0.5 * np.sin(2 * np.pi * u / s * 2) * np.sin(2 * np.pi * v / s * 2)
    t = np.clip(0.7 * stripe + 0.3 * motif * stripe, 0, 1)
    return np.clip(_mix(base, accent, t), 0, 1)
