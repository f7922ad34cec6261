"""Helpers shared by the scenes: lattices, particle sets, radial diagnostics."""

from __future__ import annotations

import numpy as np

from .._host import device_array
from ..metrics import profile_of
from ..state import Particles


def lattice(counts, lo, hi) -> np.ndarray:
    """Cell centres of a regular lattice: ``counts[k]`` points along axis k in [lo_k, hi_k)."""
    axes = [lo[k] + (np.arange(c) + 0.5) * (hi[k] - lo[k]) / c for k, c in enumerate(counts)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, len(counts))


def particles(position_box: np.ndarray, velocity: np.ndarray, energy: np.ndarray,
              mass: np.ndarray, h: np.ndarray) -> Particles:
    """A :class:`Particles` from numpy arrays (box-frame positions)."""
    n = position_box.shape[0]
    return Particles(position=device_array(position_box, np.float64),
                     velocity=device_array(np.broadcast_to(velocity, position_box.shape)),
                     internal_energy=device_array(np.broadcast_to(energy, (n,))),
                     mass=device_array(np.broadcast_to(mass, (n,))),
                     smoothing_length=device_array(np.broadcast_to(h, (n,))))


def radial_bins(r: np.ndarray, values: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Mean of ``values`` in each radial bin (NaN where a bin is empty)."""
    idx = np.digitize(r, edges) - 1
    out = np.full(edges.size - 1, np.nan)
    for k in range(edges.size - 1):
        sel = idx == k
        if sel.any():
            out[k] = values[sel].mean()
    return out


def shock_radius(r: np.ndarray, rho: np.ndarray, ambient: float, r_max: float,
                 bins: int = 200) -> float:
    """Outermost radius where the binned density crosses half-way between the ambient
    density and the binned peak (outside the peak), linearly interpolated."""
    edges = np.linspace(0.0, r_max, bins + 1)
    prof = radial_bins(r, rho, edges)
    mid = 0.5 * (edges[1:] + edges[:-1])
    ok = np.isfinite(prof)
    mid, prof = mid[ok], prof[ok]
    k = int(np.argmax(prof))
    half = 0.5 * (ambient + prof[k])
    for i in range(k, prof.size - 1):
        if prof[i] >= half > prof[i + 1]:
            return float(mid[i] + (half - prof[i]) * (mid[i + 1] - mid[i])
                         / (prof[i + 1] - prof[i]))
    return float("nan")


def l1_relative(frame: dict, reference, center, r_max: float) -> float:
    """``sum |rho - rho_exact| / sum rho_exact`` over the particles with r < r_max."""
    x = frame["position"]
    r, _ = profile_of(x, frame["velocity"], "r", center)
    sel = r < r_max
    exact = reference(x[sel], frame["time"])["rho"]
    return float(np.sum(np.abs(frame["density"][sel] - exact)) / np.sum(exact))


def check_scene_numbers(gamma: float | None = None, **positive: float) -> None:
    """Refuse a non-finite or non-positive number among ``positive`` and a gamma <= 1."""
    for name, value in positive.items():
        if not (np.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be finite and > 0, got {value}")
    if gamma is not None and not (np.isfinite(gamma) and gamma > 1):
        raise ValueError(f"gamma must be > 1, got {gamma}")
