"""Shock tubes (1-D): Sod's problem by default, any two states on request.

The tube is ``x in [-0.5, 0.5]`` with the discontinuity at ``x = 0``; ``n`` particles lie in
the tube, split between the sides in proportion to their densities. Either side may be
cold gas (``p = 0``) or vacuum (``rho = p = 0``: no particles there).

Boundaries (``boundary``):

- ``mirror`` (default): a periodic box ``[-0.5, 1.5)`` whose second half repeats the states
  in reverse, so that the second interface at ``x = 1`` (and its image at ``x = -1``) is the
  mirror problem. Momentum is conserved to round-off.
- ``walls``: reflecting walls at ``x = -0.5`` and ``x = 0.5`` (mirror ghosts). Moving states
  also meet their mirror images at the walls.
- ``open``: free space beyond the tube's ends (the gas expands into vacuum there).

The reference is the exact superposition of the Riemann problems of every interface
(:class:`jaxsph.reference.tube.TubeReference`), valid until waves of two interfaces meet;
L1 errors are taken over ``[-0.45, 0.45]``.

Masses: each side gets the spacing ``0.5 / n_side`` and the mass that makes its SPH density
exactly the requested one (divided by :func:`lattice_density_factor`). With
``spacing="equal_mass"`` (default) ``n`` splits in the density ratio, so the two masses are
equal where it splits exactly, the usual set-up; otherwise the nearest split is kept and the
masses differ by the ratio of the rounding, which is reported in the scene values
(``mass_ratio``). With ``spacing="equal_spacing"`` each side gets ``n / 2`` particles and
the masses differ by the density ratio: the set-up for large density ratios (1e3 and more),
where equal masses would leave the light side a handful of particles.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .._host import device_array
from ..reference.riemann import RiemannState
from ..reference.tube import VACUUM, Interface, TubeReference, mirror
from ..state import Params, Particles, Physics
from .base import Scene, SceneSpec, lattice_density_factor, register

REGION = (-0.45, 0.45)
BOUNDARIES = ("mirror", "walls", "open")
SPACINGS = ("equal_mass", "equal_spacing")


def _check_state(side: str, rho: float, v: float, p: float) -> RiemannState:
    for name, value in ((f"rho_{side}", rho), (f"v_{side}", v), (f"p_{side}", p)):
        if not np.isfinite(value):
            raise ValueError(f"{name} must be finite, got {value}")
    if rho < 0:
        raise ValueError(f"rho_{side} must be >= 0 (0 for vacuum), got {rho}")
    if p < 0:
        raise ValueError(f"p_{side} must be >= 0, got {p}")
    if rho == 0 and p != 0:
        raise ValueError(f"p_{side} must be 0 where rho_{side} = 0 (vacuum), got {p}")
    return VACUUM if rho == 0 else RiemannState(rho, v, p)


def split(n: int, rho_left: float, rho_right: float,
          spacing: str = "equal_mass") -> tuple[int, int]:
    """``(n_left, n_right)``: ``n`` split in proportion to the densities (``equal_mass``)
    or in halves (``equal_spacing``), each >= 1 if gas."""
    if rho_left == 0:
        return 0, n
    if rho_right == 0:
        return n, 0
    if spacing == "equal_spacing":
        return n - n // 2, n // 2
    nr = min(max(round(n * rho_right / (rho_left + rho_right)), 1), n - 1)
    return n - nr, nr


def _interfaces(boundary: str, left: RiemannState, right: RiemannState):
    """``(interfaces, period)`` of the tube with its boundaries (physical x)."""
    if boundary == "mirror":
        return [Interface(0.0, left, right), Interface(1.0, right, left)], 2.0
    if boundary == "walls":
        return [Interface(-0.5, mirror(left), left), Interface(0.0, left, right),
                Interface(0.5, right, mirror(right))], None
    return [Interface(-0.5, VACUUM, left), Interface(0.0, left, right),
            Interface(0.5, right, VACUUM)], None


def build_sod(n: int = 720, rho_left: float = 1.0, v_left: float = 0.0, p_left: float = 1.0,
              rho_right: float = 0.125, v_right: float = 0.0, p_right: float = 0.1,
              gamma: float = 1.4, t_end: float = 0.2, boundary: str = "mirror",
              spacing: str = "equal_mass", physics_options: dict | None = None) -> Scene:
    """A shock tube; see the module docstring for the set-up."""
    left = _check_state("left", rho_left, v_left, p_left)
    right = _check_state("right", rho_right, v_right, p_right)
    if left is VACUUM and right is VACUUM:
        raise ValueError("rho_left and rho_right are both 0: the tube would be empty")
    for name, value in (("gamma", gamma), ("t_end", t_end)):
        if not np.isfinite(value):
            raise ValueError(f"{name} must be finite, got {value}")
    if gamma <= 1:
        raise ValueError(f"gamma must be > 1, got {gamma}")
    if t_end <= 0:
        raise ValueError(f"t_end must be > 0, got {t_end}")
    if int(n) != n or n < 20:
        raise ValueError(f"n must be an integer >= 20 particles in the tube, got {n}")
    if boundary not in BOUNDARIES:
        raise ValueError(f"boundary must be one of {BOUNDARIES}, got {boundary!r}")
    if spacing not in SPACINGS:
        raise ValueError(f"spacing must be one of {SPACINGS}, got {spacing!r}")
    n = int(n)
    nl, nr = split(n, rho_left, rho_right, spacing)
    interfaces, period = _interfaces(boundary, left, right)
    ref = TubeReference(interfaces, gamma, period)  # validates every interface problem

    opts = dict(physics_options or {})
    if boundary == "mirror":
        physics = Physics(dim=1, box=(2.0,), **opts)
    else:
        physics = Physics(dim=1, box=(1.0,), boundary="walls" if boundary == "walls" else "open",
                          **opts)
    factor = lattice_density_factor(physics)
    # Segments [a, b) with their state and particle count; the mirror box repeats them.
    segments = [(-0.5, 0.0, left, nl), (0.0, 0.5, right, nr)]
    if boundary == "mirror":
        segments = [(-0.5, 0.0, left, nl), (0.0, 1.0, right, 2 * nr), (1.0, 1.5, left, nl)]
    xs, vs, es, ms, hs, left_side = [], [], [], [], [], []
    for a, b, st, count in segments:
        if count == 0:
            continue
        left_side.append(np.full(count, st is left))
        dx = (b - a) / count
        xs.append(a + (np.arange(count) + 0.5) * dx)
        vs.append(np.full(count, st.v))
        es.append(np.full(count, st.p / ((gamma - 1.0) * st.rho)))
        ms.append(np.full(count, st.rho * dx / factor))
        hs.append(np.full(count, physics.eta_h * dx))
    x = np.concatenate(xs)
    origin = (-0.5,)
    particles = Particles(
        position=device_array((x - origin[0])[:, None]),
        velocity=device_array(np.concatenate(vs)[:, None]),
        internal_energy=device_array(np.concatenate(es)),
        mass=device_array(np.concatenate(ms)),
        smoothing_length=device_array(np.concatenate(hs)),
    )
    mass = np.concatenate(ms)
    initial = _pressures(np.concatenate(left_side), left, right, gamma)
    mass_ratio = float(mass.max() / mass.min())

    def reference(xp: np.ndarray, t: float) -> dict:
        return ref(np.asarray(xp)[:, 0], t)

    values = dict(n=n, rho_left=rho_left, v_left=v_left, p_left=p_left, rho_right=rho_right,
                  v_right=v_right, p_right=p_right, gamma=gamma, t_end=t_end,
                  boundary=boundary, spacing=spacing, n_left=nl, n_right=nr, mass_ratio=mass_ratio)
    return Scene(name="sod", particles=particles, physics=physics,
                 params=Params.create(gamma=gamma), t_end=t_end, origin=origin,
                 reference=reference, region=REGION, valid_until=ref.valid_until,
                 plot_range=(-0.5, 0.5), values=values, initial=initial)


def _pressures(is_left: np.ndarray, left: RiemannState, right: RiemannState,
               gamma: float) -> dict:
    """The initial pressures as fittable quantities: ``e = p / ((gamma - 1) rho)`` on
    that side's particles (a side of vacuum or cold gas has none)."""
    out = {}
    for name, st, side in (("p_left", left, is_left), ("p_right", right, ~is_left)):
        if st is VACUUM or st.p == 0:
            continue
        mask = device_array(side)

        def set_pressure(particles, p, mask=mask, rho=st.rho):
            e = jnp.where(mask, p / ((gamma - 1.0) * rho), particles.internal_energy)
            return eqx.tree_at(lambda q: q.internal_energy, particles, e)

        out[name] = set_pressure
    return out


SOD = register(SceneSpec(
    name="sod",
    description="1-D shock tube (Sod by default; any states, vacuum and cold gas included); "
                "mirrored periodic box, walls or open ends; exact Riemann reference",
    builder=build_sod,
    defaults=dict(n=720, rho_left=1.0, v_left=0.0, p_left=1.0, rho_right=0.125, v_right=0.0,
                  p_right=0.1, gamma=1.4, t_end=0.2, boundary="mirror", spacing="equal_mass"),
    docs=dict(n="particles in the tube [-0.5, 0.5] (>= 20)", rho_left="left density (0: vacuum)",
              v_left="left velocity", p_left="left pressure (0: cold)",
              rho_right="right density (0: vacuum)", v_right="right velocity",
              p_right="right pressure (0: cold)", gamma="adiabatic index", t_end="end time",
              boundary="mirror (periodic mirrored box), walls or open",
              spacing="equal_mass (n split in the density ratio) or equal_spacing (n/2 a side, "
                      "masses in the density ratio)"),
))
