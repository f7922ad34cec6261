"""Noh's implosion in 2-D and 3-D: a cube of cold gas streaming into its centre.

``n`` particles per side fill the cube ``[-1, 1]^dim`` with density ``rho0 = 1``, the
velocity ``-v0 r_hat`` (``v0 = 1``) and a specific internal energy ``e0 = 1e-6`` (cold; the
post-shock value is 0.5), ``gamma = 5/3``; vacuum lies beyond (open boundaries). The
reference is Noh's exact solution (:mod:`jaxsph.reference.noh`): a shock at ``r = t / 3``,
16 (2-D) or 64 (3-D) times denser behind it. The cube's corners are not a cylinder or
sphere, so the exact solution holds only where the converging gas came from inside the
cube: ``r < 1 - v0 t`` (0.4 at the default ``t_end = 0.6``), the region of the L1 error.

Figures: L1(rho) relative to the exact density over r < 0.4
(``sum |rho - rho_exact| / sum rho_exact``), the shock radius (where the binned density
falls through half-way between its plateau and the exact pre-shock density) against
``t / 3``, and the plateau (median density over 0.25 r_s < r < 0.75 r_s).

Viscosity: alpha 1 and beta 1 by default (beta 2 elsewhere): measured, the smaller
quadratic term gives the lower error at every size of the convergence study.
"""

from __future__ import annotations

import numpy as np

from ..reference.noh import noh_profiles, noh_shock_radius
from ..state import Params, Physics
from .base import Scene, SceneSpec, lattice_density_factor, register
from .common import check_scene_numbers, l1_relative, particles, radial_bins
from .glass import unit_positions


def build_noh(dim: int = 2, n: int = 50, gamma: float = 5.0 / 3.0, e0: float = 1e-6,
              t_end: float = 0.6, ic: str = "lattice", seed: int = 0,
              physics_options: dict | None = None) -> Scene:
    """The implosion; see the module docstring."""
    if dim not in (2, 3):
        raise ValueError(f"dim must be 2 or 3, got {dim}")
    if n < 8:
        raise ValueError(f"n must be >= 8 particles per side, got {n}")
    check_scene_numbers(gamma)
    if not (np.isfinite(e0) and e0 >= 0):
        raise ValueError(f"e0 must be >= 0, got {e0}")
    if not (np.isfinite(t_end) and 0 < t_end < 1):
        raise ValueError(f"t_end must be in (0, 1) (the exact solution needs r < 1 - t), "
                         f"got {t_end}")
    rho0, v0 = 1.0, 1.0
    physics = Physics(dim=dim, box=(2.0,) * dim, boundary="open", **(physics_options or {}))
    dx = 2.0 / n
    # The glass (if asked for) is cut from the periodic unit-box glass, scaled to the cube.
    pos = 2.0 * unit_positions(ic, dim, n, physics.replace(box=(1.0,) * dim,
                                                            boundary=None), seed)
    x = pos - 1.0
    r = np.sqrt(np.sum(x * x, axis=1))
    v = -v0 * x / np.where(r > 0, r, 1.0)[:, None]
    # An infinite lattice's density factor: the interior is exact; the faces are free.
    mass = rho0 * dx**dim / lattice_density_factor(physics)
    state = particles(pos, v, e0, mass, physics.eta_h * dx)
    center = (0.0,) * dim
    region_r = 1.0 - v0 * t_end

    def reference(xp: np.ndarray, t: float) -> dict:
        rr = np.sqrt(np.sum(np.asarray(xp) ** 2, axis=1))
        return noh_profiles(rr, t, dim, gamma, rho0, v0)

    def metrics(frames: list) -> dict:
        f = frames[-1]
        t = f["time"]
        rs = noh_shock_radius(t, gamma, v0)
        rr = np.sqrt(np.sum(f["position"] ** 2, axis=1))
        rho = f["density"]
        plateau = float(np.median(rho[(rr > 0.25 * rs) & (rr < 0.75 * rs)]))
        pre = rho0 * (1.0 + v0 * t / rs) ** (dim - 1)
        edges = np.linspace(0.0, min(2.0 * rs, region_r), 101)
        prof = radial_bins(rr, rho, edges)
        mid = 0.5 * (edges[1:] + edges[:-1])
        half = 0.5 * (plateau + pre)
        r_sph = float("nan")
        for i in range(prof.size - 1, 0, -1):  # the outermost crossing
            if np.isfinite(prof[i - 1]) and np.isfinite(prof[i]) and prof[i - 1] >= half > \
                    prof[i]:
                r_sph = float(mid[i - 1] + (half - prof[i - 1]) * (mid[i] - mid[i - 1])
                              / (prof[i] - prof[i - 1]))
                break
        exact = rho0 * ((gamma + 1.0) / (gamma - 1.0)) ** dim
        return {"l1_rel_rho": l1_relative(f, reference, center, region_r),
                "shock_radius": r_sph, "shock_radius_exact": rs,
                "shock_radius_error": r_sph / rs - 1.0, "plateau_density": plateau,
                "plateau_density_exact": exact}

    values = dict(dim=dim, n=n, gamma=gamma, e0=e0, t_end=t_end, ic=ic, seed=seed)
    return Scene(name="noh", particles=state, physics=physics,
                 params=Params.create(gamma=gamma), t_end=t_end, origin=(-1.0,) * dim,
                 reference=reference, region=(0.0, region_r), plot_range=(0.0, 1.0),
                 values=values, profile="r", center=center, metrics=metrics, plot_map=True)


NOH = register(SceneSpec(
    name="noh",
    description="Noh implosion in 2-D or 3-D: cold cube [-1, 1]^dim streaming inwards, vacuum "
                "beyond (open); exact solution",
    builder=build_noh,
    defaults=dict(dim=2, n=50, gamma=5.0 / 3.0, e0=1e-6, t_end=0.6, ic="lattice", seed=0),
    docs=dict(dim="dimension (2, 3)", n="particles per side of the cube",
              gamma="adiabatic index", e0="initial specific internal energy (cold)",
              t_end="end time (< 1)", ic="lattice or glass", seed="seed of the glass"),
    # The shocked gas moves about a smoothing length in a few steps: a wider skin rebuilds the
    # list less often (measured on the 64^2 Sedov: 62 s against 122 s at the default 0.1).
    # blast: the list is sized for the blast's growth when its hot region first appears.
    run_defaults=dict(skin=0.3, blast=True),
    # beta = 1: the quadratic viscosity at half its usual 2 (alpha stays 1) sharpens the
    # infinite-Mach shock (the plateau rises, the shock stays where it was: no streams pass
    # through); measured L1rel(rho) 0.420 / 0.312 / 0.257 / 0.124 at 30 / 40 / 50 / 100 per
    # side, against 0.488 / 0.353 / 0.278 / 0.134 at beta 2 (alpha = beta = 0.5: 0.229 at
    # 50^2, but 0.186 at 100^2, noisy). Measured in 2-D; 3-D runs the same values.
    param_defaults=dict(beta=1.0),
))
