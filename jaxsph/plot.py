"""Plots of a frame against the reference (matplotlib, headless)."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np

from .metrics import physical_positions, profile_of

LABELS = {"x": ("x", "velocity"), "r": ("r", "radial velocity"),
          "phi": ("r", "azimuthal velocity")}


_PRELOAD: threading.Thread | None = None


def _load() -> None:
    from matplotlib.backends import backend_agg  # noqa: F401
    from matplotlib.figure import Figure  # noqa: F401


def preload() -> None:
    """Import matplotlib's figure and Agg in a background thread (about 0.4 s), so that it
    overlaps a run that will plot at its end: the run's compiled steps release the GIL.
    :func:`new_figure` waits for it, so nothing imports it twice at once."""
    global _PRELOAD
    if _PRELOAD is None:
        _PRELOAD = threading.Thread(target=_load, name="jaxsph-matplotlib", daemon=True)
        _PRELOAD.start()


def new_figure(**kw):
    """A matplotlib figure drawn by Agg, without pyplot (whose import, about 0.6 s, and
    global figure registry a headless run does not need)."""
    if _PRELOAD is not None:
        _PRELOAD.join()
    from matplotlib.figure import Figure

    return Figure(**kw)


def plot_profiles(path: str | Path, frame: dict, scene, reference=None, title: str = "",
                  extra=None) -> Path:
    """Density, velocity, pressure and internal energy against the scene's profile
    coordinate (x, or r from its centre), with the reference where given; for 2-D and 3-D
    scenes with ``plot_map`` a density map of the particles as a fifth panel.

    ``frame`` is in the box frame (the scene's ``origin`` is added). ``extra(ax)`` may draw
    one more panel (a scene's own diagnostic, e.g. a growth curve).
    """
    x = physical_positions(frame, scene.origin)
    coord, vel = profile_of(x, frame["velocity"], scene.profile, scene.center)
    lo, hi = scene.plot_range or (coord.min(), coord.max())
    keep = (coord >= lo) & (coord <= hi)
    order = np.argsort(coord)
    order = order[keep[order]]
    data = {"density": frame["density"], LABELS[scene.profile][1]: vel,
            "pressure": frame["pressure"], "internal energy": frame["internal_energy"]}
    keys = dict(zip(data, ("rho", "v", "p", "e"), strict=True))
    panels = 4 + int(scene.plot_map and x.shape[1] >= 2) + int(extra is not None)
    cols = 2 if panels <= 4 else 3
    fig = new_figure(figsize=(5 * cols, 7))
    axes = fig.subplots(2, cols)
    axes = axes.ravel()
    cs = np.linspace(lo, hi, 4000)
    ref = None
    if reference is not None:
        pts = np.zeros((cs.size, x.shape[1]))
        if scene.profile != "x":
            pts += np.asarray(scene.center)[None, :]
        pts[:, 0] += cs
        ref = reference(pts, frame["time"])
    ms = 2.5 if order.size < 5000 else 1.0
    for ax, (label, values) in zip(axes, data.items(), strict=False):
        ax.plot(coord[order], np.asarray(values)[order], ".", ms=ms, label="jaxsph")
        if ref is not None:
            ax.plot(cs, ref[keys[label]], "k-", lw=1, label="exact")
            # A singular reference (Sedov's energy at r -> 0) would flatten the axis: keep
            # the view on the particles' range.
            v = np.asarray(values)
            v = v[np.isfinite(v)]
            r = np.asarray(ref[keys[label]])
            r = r[np.isfinite(r)]
            if v.size and r.size and r.max() - r.min() > 10 * (v.max() - v.min() + 1e-300):
                pad = 0.1 * (v.max() - v.min() + 1e-12)
                ax.set_ylim(v.min() - pad, v.max() + pad)
        if scene.region is not None:
            for b in scene.region:
                ax.axvline(b, color="0.7", lw=0.8, ls="--")
        ax.set_ylabel(label)
        ax.set_xlabel(LABELS[scene.profile][0])
    axes[0].legend()
    k = 4
    if scene.plot_map and x.shape[1] >= 2:
        ax = axes[k]
        k += 1
        thin = np.abs(x[:, 2] - np.median(x[:, 2])) < 2 * np.median(frame["smoothing_length"]) \
            if x.shape[1] == 3 else np.ones(x.shape[0], bool)
        sc = ax.scatter(x[thin, 0], x[thin, 1], c=np.asarray(frame["density"])[thin], s=ms,
                        cmap="viridis", linewidths=0)
        ax.set_aspect("equal")
        ax.set_title("density" + (" (slice z ~ median)" if x.shape[1] == 3 else ""))
        fig.colorbar(sc, ax=ax)
    if extra is not None:
        extra(axes[k])
        k += 1
    for ax in axes[k:]:
        ax.axis("off")
    fig.suptitle(title or f"t = {frame['time']:.4g}")
    # Fixed margins (in inches, for any column count) instead of ``tight_layout``, whose
    # measuring pass drew every label once more: Sod's layout and saving took 0.15 s
    # instead of 0.32-0.36 s (a warm ``jaxsph run sod`` takes about 2.8 s).
    width = 5.0 * cols
    fig.subplots_adjust(left=0.8 / width, right=1.0 - 0.2 / width, bottom=0.55 / 7.0,
                        top=1.0 - 0.5 / 7.0, wspace=0.28, hspace=0.32)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    return path
