"""The Woodward & Colella (1984) interacting blast waves, 1-D between reflecting walls.

Gas of density 1 at rest on ``[0, 1]`` (``gamma = 1.4``) with the pressure 1000 for
x < 0.1, 0.01 in the middle and 100 for x > 0.9; walls at both ends. Two blasts, their
reflections and their collision make the hardest standard 1-D test; the default end time
is 0.038, after the collision.

There is no exact solution. The reference is a high-resolution run of our own
finite-volume solver (:mod:`jaxsph.reference.godunov`: second-order MUSCL-Hancock with the
HLLC flux, checked against the exact Riemann solver in its own tests) at 16000 cells,
shipped as ``jaxsph/reference/data/blast_wave.npz`` (made by
``benchmarks/make_blast_reference.py``); it is only available at t = 0.038.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np

from ..state import Params, Physics
from .base import Scene, SceneSpec, lattice_density_factor, register
from .common import particles

DATA = Path(__file__).resolve().parents[1] / "reference" / "data" / "blast_wave.npz"
REFERENCE_TIME = 0.038


@lru_cache(maxsize=1)
def _reference_data() -> dict:
    with np.load(DATA) as f:
        return {k: np.asarray(f[k], np.float64) for k in f.files}


def build_blast_wave(n: int = 400, t_end: float = REFERENCE_TIME,
                     physics_options: dict | None = None) -> Scene:
    """The two blasts; ``n`` equal-mass particles on [0, 1]."""
    if n < 100:
        raise ValueError(f"n must be >= 100 particles, got {n}")
    if not (np.isfinite(t_end) and t_end > 0):
        raise ValueError(f"t_end must be finite and > 0, got {t_end}")
    gamma = 1.4
    physics = Physics(dim=1, box=(1.0,), boundary="walls", **(physics_options or {}))
    dx = 1.0 / n
    x = (np.arange(n) + 0.5) * dx
    p = np.where(x < 0.1, 1000.0, np.where(x < 0.9, 0.01, 100.0))
    state = particles(x[:, None], np.zeros((n, 1)), p / (gamma - 1.0),
                      dx / lattice_density_factor(physics), physics.eta_h * dx)
    reference = None
    if abs(t_end - REFERENCE_TIME) < 1e-12 and DATA.exists():
        data = _reference_data()

        def reference(xp: np.ndarray, t: float) -> dict:
            xs = np.clip(np.asarray(xp)[:, 0], data["x"][0], data["x"][-1])
            out = {k: np.interp(xs, data["x"], data[k]) for k in ("rho", "v", "p")}
            out["e"] = out["p"] / ((gamma - 1.0) * out["rho"])
            return out

    values = dict(n=n, t_end=t_end, reference_cells=int(_reference_data()["cells"])
                  if reference is not None else None)
    return Scene(name="blast_wave", particles=state, physics=physics,
                 params=Params.create(gamma=gamma), t_end=t_end, origin=(0.0,),
                 reference=reference, region=(0.0, 1.0), plot_range=(0.0, 1.0), values=values)


BLAST_WAVE = register(SceneSpec(
    name="blast_wave",
    description="Woodward-Colella interacting blasts (1-D, walls); reference: our own "
                "16000-cell finite-volume run",
    builder=build_blast_wave,
    defaults=dict(n=400, t_end=REFERENCE_TIME),
    run_defaults=dict(blast=True),
    docs=dict(n="particles on [0, 1]", t_end="end time (the reference exists at 0.038)"),
))
