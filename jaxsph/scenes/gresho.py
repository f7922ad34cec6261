"""The Gresho-Chan vortex (2-D): a stationary, rotating flow in pressure balance.

The periodic box ``[-0.5, 0.5)^2`` holds gas of density 1 on an ``n x n`` lattice (or a
glass), with the azimuthal velocity

    v_phi = 5 r (r < 0.2),   2 - 5 r (0.2 <= r < 0.4),   0 (r >= 0.4)

and the pressure that balances it,

    p = p0 + 12.5 r^2 (r < 0.2),   p0 + 4 + 12.5 r^2 - 20 r + 4 ln(5 r) (0.2 <= r < 0.4),
    p0 - 2 + 4 ln 2 (r >= 0.4),

``p0 = 5``, ``gamma = 5/3`` (Gresho & Chan 1990; the SPH form of Springel 2010). The
exact solution is the initial state at all times. Figures: L1(v_phi) over r < 0.5 (mean
over the particles there) and the kinetic energy kept at ``t_end``. The viscosity of a
shear flow is pure error, so the scene turns the Balsara switch on by default; it uses the
M6 quintic, whose smoother sampling halves the error of the M4 spline, at twice the usual
width (``eta_h = 2.4``, about 160 neighbours). The error here is not the viscosity (with it
off the peak of v_phi sags as much): it is momentum carried across the vortex by the
particles' noise, which a wider kernel averages down (L1(v_phi) at 64^2: 0.054 at
h = 1.2 dx, 0.039 at 2.0 dx, 0.033 at 2.4 dx; at 100^2 0.037 / 0.031 / 0.024).
"""

from __future__ import annotations

import math

import numpy as np

from ..metrics import profile_of
from ..state import Params, Physics
from .base import Scene, SceneSpec, lattice_density_factor, register
from .common import check_scene_numbers, particles
from .glass import unit_positions


def gresho_profiles(r: np.ndarray, p0: float = 5.0) -> tuple[np.ndarray, np.ndarray]:
    """``(v_phi, p)`` of the vortex at radii ``r``."""
    r = np.asarray(r, np.float64)
    safe = np.where(r > 0, r, 1.0)
    v = np.where(r < 0.2, 5.0 * r, np.where(r < 0.4, 2.0 - 5.0 * r, 0.0))
    p_mid = p0 + 4.0 + 12.5 * r * r - 20.0 * r + 4.0 * np.log(5.0 * safe)
    p = np.where(r < 0.2, p0 + 12.5 * r * r,
                 np.where(r < 0.4, p_mid, p0 - 2.0 + 4.0 * math.log(2.0)))
    return v, p


def build_gresho(n: int = 64, p0: float = 5.0, gamma: float = 5.0 / 3.0, t_end: float = 1.0,
                 ic: str = "lattice", seed: int = 0,
                 physics_options: dict | None = None) -> Scene:
    """The vortex; see the module docstring."""
    if n < 16:
        raise ValueError(f"n must be >= 16 particles per side, got {n}")
    check_scene_numbers(gamma, p0=p0, t_end=t_end)
    physics = Physics(dim=2, box=(1.0, 1.0), **(physics_options or {}))
    dx = 1.0 / n
    pos = unit_positions(ic, 2, n, physics, seed)
    x = pos - 0.5
    r = np.sqrt(np.sum(x * x, axis=1))
    v_phi, p = gresho_profiles(r, p0)
    safe = np.where(r > 0, r, 1.0)
    v = np.stack([-v_phi * x[:, 1] / safe, v_phi * x[:, 0] / safe], axis=1)
    rho = 1.0
    state = particles(pos, v, p / ((gamma - 1.0) * rho),
                      rho * dx * dx / lattice_density_factor(physics), physics.eta_h * dx)
    kinetic0 = float(0.5 * np.sum(np.asarray(state.mass) * np.sum(v * v, axis=1)))
    center = (0.0, 0.0)

    def reference(xp: np.ndarray, t: float) -> dict:
        rr = np.sqrt(np.sum(np.asarray(xp) ** 2, axis=1))
        vv, pp = gresho_profiles(rr, p0)
        return {"rho": np.ones_like(rr), "v": vv, "p": pp, "e": pp / (gamma - 1.0)}

    def metrics(frames: list) -> dict:
        f = frames[-1]
        rr, vphi = profile_of(f["position"], f["velocity"], "phi", center)
        sel = rr < 0.5
        exact, _ = gresho_profiles(rr[sel], p0)
        kinetic = 0.5 * np.sum(f["mass"] * np.sum(f["velocity"] ** 2, axis=1))
        return {"l1_v_phi": float(np.mean(np.abs(vphi[sel] - exact))),
                "kinetic_energy_kept": float(kinetic / kinetic0)}

    values = dict(n=n, p0=p0, gamma=gamma, t_end=t_end, ic=ic, seed=seed)
    return Scene(name="gresho", particles=state, physics=physics,
                 params=Params.create(gamma=gamma), t_end=t_end, origin=(-0.5, -0.5),
                 reference=reference, region=(0.0, 0.5), plot_range=(0.0, 0.5), values=values,
                 profile="phi", center=center, metrics=metrics, plot_map=True)


GRESHO = register(SceneSpec(
    name="gresho",
    description="Gresho-Chan vortex (2-D, periodic [-0.5, 0.5)^2): stationary; L1 of v_phi",
    builder=build_gresho,
    defaults=dict(n=48, p0=5.0, gamma=5.0 / 3.0, t_end=1.0, ic="lattice", seed=0),
    docs=dict(n="particles per side", p0="background pressure", gamma="adiabatic index",
              t_end="end time", ic="lattice or glass", seed="seed of the glass"),
    # M6 halves the error of M4 here (L1(v_phi) 0.054 against 0.110 at 64^2, t = 1), and
    # twice its usual width takes a further 40 % off (0.033; 54 s at 64^2, so the command
    # line's default is 48^2).
    physics_defaults=dict(viscosity_switch="balsara", kernel="m6", eta_h=2.4),
))
