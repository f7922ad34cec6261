"""The Sod shock tube (1-D, equal-mass particles).

The tube is ``x in [-0.5, 0.5]`` with the discontinuity at ``x = 0``; ``n`` particles lie in
the tube. Boundaries: a mirrored periodic box ``[-0.5, 1.5)`` (length 2) whose second half
repeats the states in reverse, so the second interface at ``x = 1`` launches waves that
stay out of ``[-0.45, 0.45]`` until ``valid_until`` (computed from the exact wave speeds).

Equal masses need ``n_left / n_right = rho_left / rho_right``; ``n`` must split that way
exactly, otherwise a ValueError names the nearest ``n`` that does.
"""

from __future__ import annotations

import math
from fractions import Fraction

import jax.numpy as jnp
import numpy as np

from ..reference.riemann import RiemannState, exact_riemann, wave_speeds
from ..state import Params, Particles, Physics
from .base import Scene, SceneSpec, lattice_density_factor, register

REGION = (-0.45, 0.45)


def _split(n: int, rho_left: float, rho_right: float) -> tuple[int, int]:
    """``(n_left, n_right)`` with ``n_left / n_right == rho_left / rho_right`` exactly."""
    ratio = rho_left / rho_right
    n_right = n * rho_right / (rho_left + rho_right)
    nr = round(n_right)
    nl = n - nr
    if nr >= 1 and nl >= 1 and math.isclose(nl / nr, ratio, rel_tol=1e-9):
        return nl, nr
    frac = Fraction(ratio).limit_denominator(1000)
    unit = frac.numerator + frac.denominator
    if not math.isclose(frac.numerator / frac.denominator, ratio, rel_tol=1e-9):
        raise ValueError(f"rho_left / rho_right = {ratio:g} is not a ratio of small integers, "
                         f"so no n gives equal-mass particles")
    lo = max(unit, (n // unit) * unit)
    hi = lo + unit
    raise ValueError(f"n = {n} does not split into equal-mass particles for rho_left / "
                     f"rho_right = {ratio:g}: n must be a multiple of {unit} "
                     f"(nearest: {lo} or {hi})")


def build_sod(n: int = 720, rho_left: float = 1.0, v_left: float = 0.0, p_left: float = 1.0,
              rho_right: float = 0.125, v_right: float = 0.0, p_right: float = 0.1,
              gamma: float = 1.4, t_end: float = 0.2,
              physics_options: dict | None = None) -> Scene:
    """Sod's shock tube; see the module docstring for the set-up.

    Masses are divided by :func:`lattice_density_factor`, so that the SPH density of the
    undisturbed states is exactly ``rho_left`` and ``rho_right``.
    """
    for name, value in (("rho_left", rho_left), ("p_left", p_left), ("rho_right", rho_right),
                        ("p_right", p_right)):
        if not np.isfinite(value) or value <= 0:
            raise ValueError(f"{name} must be > 0 and finite, got {value}")
    for name, value in (("v_left", v_left), ("v_right", v_right), ("gamma", gamma),
                        ("t_end", t_end)):
        if not np.isfinite(value):
            raise ValueError(f"{name} must be finite, got {value}")
    if gamma <= 1:
        raise ValueError(f"gamma must be > 1, got {gamma}")
    if t_end <= 0:
        raise ValueError(f"t_end must be > 0, got {t_end}")
    if n < 20:
        raise ValueError(f"n must be >= 20 particles in the tube, got {n}")
    nl, nr = _split(n, rho_left, rho_right)
    left = RiemannState(rho_left, v_left, p_left)
    right = RiemannState(rho_right, v_right, p_right)
    speeds = wave_speeds(left, right, gamma)  # validates the states (vacuum etc.)
    try:
        mirror = wave_speeds(right, left, gamma)  # the reversed problem at x = 1
    except ValueError as err:
        raise ValueError(f"the mirrored periodic box's second interface (x = 1, the right "
                         f"state left of the left state) is not a valid Riemann problem: "
                         f"{err}") from None

    physics = Physics(dim=1, box=(2.0,), **(physics_options or {}))
    dxl, dxr = 0.5 / nl, 0.5 / nr
    mass = rho_left * dxl / lattice_density_factor(physics)
    x_left = -0.5 + (np.arange(nl) + 0.5) * dxl
    x_right = (np.arange(2 * nr) + 0.5) * dxr
    x_mirror = 1.0 + (np.arange(nl) + 0.5) * dxl
    x = np.concatenate([x_left, x_right, x_mirror])
    is_left = np.concatenate([np.ones(nl, bool), np.zeros(2 * nr, bool), np.ones(nl, bool)])
    rho = np.where(is_left, rho_left, rho_right)
    p = np.where(is_left, p_left, p_right)
    v = np.where(is_left, v_left, v_right)
    e = p / ((gamma - 1.0) * rho)
    dx = np.where(is_left, dxl, dxr)
    h = physics.eta_h * dx
    origin = (-0.5,)
    particles = Particles(
        position=jnp.asarray((x - origin[0])[:, None]),
        velocity=jnp.asarray(v[:, None]),
        internal_energy=jnp.asarray(e),
        mass=jnp.full(x.shape, mass),
        smoothing_length=jnp.asarray(h),
    )

    # Signals from the mirror interfaces at x = 1 and x = -1 (its periodic image) reach
    # [-0.45, 0.45] no sooner than distance / fastest wave speed of either problem.
    lo, hi = REGION
    s_max = max(abs(v) for d in (speeds, mirror) for v in d.values())
    t_valid = min(1.0 - hi, lo + 1.0) / s_max if s_max > 0 else math.inf

    def reference(xp: np.ndarray, t: float) -> dict:
        return exact_riemann(np.asarray(xp)[:, 0], t, left, right, gamma, x0=0.0)

    values = dict(n=n, rho_left=rho_left, v_left=v_left, p_left=p_left, rho_right=rho_right,
                  v_right=v_right, p_right=p_right, gamma=gamma, t_end=t_end)
    return Scene(name="sod", particles=particles, physics=physics,
                 params=Params.create(gamma=gamma), t_end=t_end, origin=origin,
                 reference=reference, region=REGION, valid_until=t_valid,
                 plot_range=(-0.5, 0.5), values=values)


SOD = register(SceneSpec(
    name="sod",
    description="1-D Sod shock tube, equal-mass particles, mirrored periodic box; "
                "exact Riemann reference",
    builder=build_sod,
    defaults=dict(n=720, rho_left=1.0, v_left=0.0, p_left=1.0, rho_right=0.125, v_right=0.0,
                  p_right=0.1, gamma=1.4, t_end=0.2),
    docs=dict(n="particles in the tube [-0.5, 0.5]", rho_left="left density",
              v_left="left velocity", p_left="left pressure", rho_right="right density",
              v_right="right velocity", p_right="right pressure",
              gamma="adiabatic index", t_end="end time"),
))
