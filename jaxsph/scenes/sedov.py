"""The Sedov-Taylor point blast in 2-D and 3-D.

A uniform gas (``rho0``, ``gamma``, ambient pressure ``p_ambient``, negligible against the
blast) fills the periodic box ``[-0.5, 0.5)^dim`` with ``n`` particles per side; the energy
``energy`` is released at the origin, spread over the particles within one kernel support
of it with kernel weights (``e_a`` proportional to ``W(r_a, h_a)``, normalised so that the
deposited energy is exactly ``energy``). The shock stays inside the box until ``t_end``
(default 0.1 in 2-D, where R = 0.365 for the defaults, and 0.05 in 3-D, R = 0.347).

The reference is the similarity solution (:mod:`jaxsph.reference.sedov`); for gamma = 5/3
``xi0`` is 1.15167 in 3-D and 1.15379 in 2-D. The scene's figures: the shock radius
(where the binned density falls through half its peak, outside the peak) against the
exact one, L1(rho) relative to the exact density over r < 1.2 R
(``sum |rho - rho_exact| / sum rho_exact``) and the peak of the binned density against
the exact post-shock ``rho0 (gamma + 1) / (gamma - 1)``.

Viscosity: alpha 0.75 and beta 2 by default (measured: the lower alpha keeps the peak
sharper, and the gain grows with resolution; see the scene's registration).

Initial conditions: a lattice (``ic="lattice"``) or a relaxed glass (``ic="glass"``, see
:mod:`jaxsph.scenes.glass`), which removes the lattice's preferred directions.
"""

from __future__ import annotations

import equinox as eqx
import numpy as np

from .._host import device_array
from ..reference.sedov import sedov_profiles, shock_radius
from ..state import Params, Physics
from .base import Scene, SceneSpec, lattice_density_factor, register
from .common import check_scene_numbers, l1_relative, particles, radial_bins
from .common import shock_radius as measured_shock_radius
from .glass import unit_positions


def build_sedov(dim: int = 2, n: int = 64, energy: float = 1.0, rho0: float = 1.0,
                gamma: float = 5.0 / 3.0, p_ambient: float = 1e-5, t_end: float = 0.0,
                ic: str = "lattice", seed: int = 0,
                physics_options: dict | None = None) -> Scene:
    """The blast; ``t_end = 0`` picks the default end time for ``dim``."""
    if dim not in (2, 3):
        raise ValueError(f"dim must be 2 or 3, got {dim}")
    if n < 8:
        raise ValueError(f"n must be >= 8 particles per side, got {n}")
    check_scene_numbers(gamma, energy=energy, rho0=rho0, p_ambient=p_ambient)
    if not np.isfinite(t_end) or t_end < 0:
        raise ValueError(f"t_end must be >= 0, got {t_end}")
    t_stop = t_end if t_end > 0 else (0.1 if dim == 2 else 0.05)
    R = shock_radius(t_stop, energy, rho0, gamma, dim)
    if R > 0.45:
        raise ValueError(f"the shock (R = {R:.3f} at t = {t_stop}) would leave the box "
                         f"[-0.5, 0.5)^{dim}: choose a smaller t_end or energy")
    physics = Physics(dim=dim, box=(1.0,) * dim, **(physics_options or {}))
    dx = 1.0 / n
    pos = unit_positions(ic, dim, n, physics, seed)  # in [0, 1)^dim
    count = pos.shape[0]
    mass = rho0 * dx**dim / lattice_density_factor(physics)
    h = physics.eta_h * dx
    d = pos - 0.5
    r = np.sqrt(np.sum(d * d, axis=1))
    weight = np.asarray(physics.kernel_obj.w(r, h, dim))
    if weight.sum() <= 0:
        raise ValueError("no particle lies within a kernel support of the origin")
    e_blast = energy * weight / (weight.sum() * mass)
    e0 = p_ambient / ((gamma - 1.0) * rho0)
    state = particles(pos, np.zeros((count, dim)), e0 + e_blast, mass, h)
    origin = (-0.5,) * dim
    center = (0.0,) * dim
    rho_shock = rho0 * (gamma + 1.0) / (gamma - 1.0)

    def reference(xp: np.ndarray, t: float) -> dict:
        rr = np.sqrt(np.sum(np.asarray(xp) ** 2, axis=1))
        out = sedov_profiles(rr, max(t, 1e-12), energy, rho0, gamma, dim)
        out["p"] = out["p"] + np.where(rr > shock_radius(max(t, 1e-12), energy, rho0, gamma,
                                                         dim), p_ambient, 0.0)
        out["e"] = np.where(np.isfinite(out["e"]), out["e"], 0.0)
        return out

    def metrics(frames: list) -> dict:
        f = frames[-1]
        t = f["time"]
        R_exact = shock_radius(t, energy, rho0, gamma, dim)
        rr = np.sqrt(np.sum(f["position"] ** 2, axis=1))
        R_sph = measured_shock_radius(rr, f["density"], rho0, 1.5 * R_exact)
        edges = np.linspace(0.0, 1.2 * R_exact, 121)
        peak = float(np.nanmax(radial_bins(rr, f["density"], edges)))
        return {"shock_radius": R_sph, "shock_radius_exact": R_exact,
                "shock_radius_error": R_sph / R_exact - 1.0,
                "l1_rel_rho": l1_relative(f, reference, center, 1.2 * R_exact),
                "peak_density": peak, "peak_density_exact": rho_shock,
                "max_particle_density": float(np.max(f["density"]))}

    values = dict(dim=dim, n=n, energy=energy, rho0=rho0, gamma=gamma, p_ambient=p_ambient,
                  t_end=t_stop, ic=ic, seed=seed, shock_radius_at_t_end=R)
    return Scene(name="sedov", particles=state, physics=physics,
                 params=Params.create(gamma=gamma), t_end=t_stop, origin=origin,
                 reference=reference, region=(0.0, 1.2 * R), plot_range=(0.0, 0.5),
                 values=values, profile="r", center=center, metrics=metrics, plot_map=True,
                 initial={"energy": _energy(e0, e_blast / energy)})


def _energy(e0: float, per_unit: np.ndarray):
    """The blast energy as a fittable quantity: ``e = e0 + energy * (deposit per unit)``."""
    per_unit = device_array(per_unit)

    def set_energy(particles, energy):
        e = e0 + energy * per_unit.astype(particles.internal_energy.dtype)
        return eqx.tree_at(lambda q: q.internal_energy, particles, e)

    return set_energy


SEDOV = register(SceneSpec(
    name="sedov",
    description="Sedov-Taylor point blast in 2-D or 3-D (periodic box [-0.5, 0.5)^dim); "
                "similarity solution",
    builder=build_sedov,
    defaults=dict(dim=2, n=64, energy=1.0, rho0=1.0, gamma=5.0 / 3.0, p_ambient=1e-5,
                  t_end=0.0, ic="lattice", seed=0),
    docs=dict(dim="dimension (2, 3)", n="particles per side", energy="blast energy",
              rho0="ambient density", gamma="adiabatic index",
              p_ambient="ambient pressure", t_end="end time (0: 0.1 in 2-D, 0.05 in 3-D)",
              ic="lattice or glass", seed="seed of the glass"),
    # The shocked gas moves about a smoothing length in a few steps: a wider skin rebuilds the
    # list less often (measured on the 64^2 Sedov: 62 s against 122 s at the default 0.1).
    # blast: the list is sized for the blast's growth when its hot region first appears.
    run_defaults=dict(skin=0.3, blast=True),
    # alpha = 0.75 (beta stays 2): measured L1rel(rho) 0.298 / 0.265 / 0.215 / 0.147 at
    # 32 / 48 / 64 / 104 per side, against 0.294 / 0.262 / 0.217 / 0.160 with alpha = 1;
    # alpha = 0.5 does no better at 104 (0.146) and worse below (0.283 at 48, 0.229 at 64).
    # Measured in 2-D; 3-D runs the same value.
    param_defaults=dict(alpha=0.75),
))
