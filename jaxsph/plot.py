"""Profiles of a frame against the reference (matplotlib, headless)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def plot_profiles(path: str | Path, frame: dict, origin, reference=None, region=None,
                  title: str = "", plot_range=None) -> Path:
    """Density, velocity, pressure and internal energy against x, with the exact solution.

    ``frame`` is in the box frame (``origin`` is added); ``plot_range`` limits the x shown.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = np.asarray(frame["position"])[:, 0] + origin[0]
    keep = np.ones(x.shape, bool) if plot_range is None else (
        (x >= plot_range[0]) & (x <= plot_range[1]))
    order = np.argsort(x)
    order = order[keep[order]]
    data = {"density": frame["density"], "velocity": np.asarray(frame["velocity"])[:, 0],
            "pressure": frame["pressure"], "internal energy": frame["internal_energy"]}
    keys = {"density": "rho", "velocity": "v", "pressure": "p", "internal energy": "e"}
    fig, axes = plt.subplots(2, 2, figsize=(10, 7), sharex=True)
    xs = np.linspace(x[order].min(), x[order].max(), 4000)
    ref = None
    if reference is not None:
        pts = np.zeros((xs.size, np.asarray(frame["position"]).shape[1]))
        pts[:, 0] = xs
        ref = reference(pts, frame["time"])
    for ax, (label, values) in zip(axes.ravel(), data.items(), strict=True):
        ax.plot(x[order], np.asarray(values)[order], ".", ms=2.5, label="jaxsph")
        if ref is not None:
            ax.plot(xs, ref[keys[label]], "k-", lw=1, label="exact")
        if region is not None:
            for b in region:
                ax.axvline(b, color="0.7", lw=0.8, ls="--")
        ax.set_ylabel(label)
    for ax in axes[1]:
        ax.set_xlabel("x")
    axes[0, 0].legend()
    fig.suptitle(title or f"t = {frame['time']:.4g}")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
