"""CALCFORCE: density, equation of state, momentum and energy (SPEC.md sections 3-7).

Every particle gathers over its own neighbour slots, so each pair is evaluated from both
sides; the pair terms are symmetric in (a, b) by construction, so the pair forces are
antisymmetric and linear momentum is conserved to round-off.

Formulations (``Physics.formulation``):

averaged (SPEC.md sections 4, 5)::

    dv_a/dt = - sum_b m_b (P_a/rho_a^2 + P_b/rho_b^2 + Pi_ab) grad_a W_ab
    de_a/dt = (P_a/rho_a^2) sum_b m_b v_ab . grad_a W_ab + 1/2 sum_b m_b Pi_ab v_ab . grad_a W_ab

gradh (SPEC.md section 3)::

    dv_a/dt = - sum_b m_b [P_a/(Omega_a rho_a^2) grad_a W(r_ab, h_a)
                          + P_b/(Omega_b rho_b^2) grad_a W(r_ab, h_b)] - visc
    de_a/dt = P_a/(Omega_a rho_a^2) sum_b m_b v_ab . grad_a W(r_ab, h_a) + visc heating

where the viscous terms use the averaged kernel gradient in both formulations. The sums
run over the pair blocks of :mod:`jaxsph.pairs` (real neighbours, then wall ghosts).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array

from ..neighbors import NeighborList, NeighborSearch
from ..pairs import PairBlock, make_pairs
from ..state import Params, Physics
from .density import compute_density
from .eos import pressure_and_sound_speed
from .timestep import courant_dt
from .viscosity import monaghan_pi


class Derivatives(eqx.Module):
    """What CALCFORCE returns.

    Attributes:
        accel: ``[n, dim]`` dv/dt.
        dedt: ``[n]`` de/dt.
        density, pressure, sound_speed, smoothing_length, omega: ``[n]``.
        dt: scalar, the time step the criteria allow at this state.
        dt_limiter: scalar int, the particle that sets ``dt``.
        h_residual: scalar, max relative residual of the h solve.
        overflow: int32 overflow bits of the pair blocks (``GHOSTS_FULL``), 0 when clean.
    """

    accel: Array
    dedt: Array
    density: Array
    pressure: Array
    sound_speed: Array
    smoothing_length: Array
    omega: Array
    dt: Array
    dt_limiter: Array
    h_residual: Array
    overflow: Array


def velocity_gradient(blocks, velocity: Array, mass: Array, h: Array, rho: Array,
                      physics: Physics) -> tuple[Array, Array]:
    """``(div v [n], |curl v| [n])`` (SPEC.md section 5): ``rho_a div v_a = sum_b m_b
    (v_b - v_a) . grad_a W(r_ab, h_a)``, and the curl from the same sum with a cross product."""
    kernel, dim = physics.kernel_obj, physics.dim
    div = jnp.zeros_like(h)
    curl = jnp.zeros((h.shape[0], 3 if dim == 3 else 1), h.dtype)
    for blk in blocks:
        j = blk.idx
        mb = jnp.where(blk.mask, mass[j], 0.0)
        grad = blk.dr * kernel.dw_dr_over_r(blk.r, blk.gather_rows(h)[:, None], dim)[..., None]
        v_ba = blk.neighbor_velocity(velocity) - blk.gather_rows(velocity)[:, None, :]
        div_b = jnp.sum(mb * jnp.sum(v_ba * grad, axis=-1), axis=1)
        if dim == 2:
            cross = (v_ba[..., 0] * grad[..., 1] - v_ba[..., 1] * grad[..., 0])[..., None]
        elif dim == 3:
            cross = jnp.cross(v_ba, grad)
        else:
            cross = jnp.zeros(v_ba.shape[:-1] + (1,), h.dtype)
        div, curl = blk.scatter_many((div, curl),
                                     (div_b, jnp.sum(mb[..., None] * cross, axis=1)))
    curl_norm = jnp.sqrt(jnp.sum(curl * curl, axis=-1))
    return div / rho, curl_norm / rho


def balsara(div: Array, curl: Array, c: Array, h: Array) -> Array:
    """Balsara (1995) shear limiter ``f = |div v| / (|div v| + |curl v| + 1e-4 c / h)``."""
    den = jnp.abs(div) + curl + 1e-4 * c / h
    return jnp.where(den > 0, jnp.abs(div) / jnp.where(den > 0, den, 1.0), 1.0)


def _block_terms(blk: PairBlock, velocity: Array, mass: Array, h: Array, rho: Array,
                 P: Array, c: Array, omega: Array, params: Params, physics: Physics,
                 switch: Array | None = None):
    """Per-row (accel, de/dt, max |mu|) of one pair block (SPEC.md sections 3-6)."""
    kernel, dim = physics.kernel_obj, physics.dim
    j = blk.idx
    row = blk.gather_rows
    mb = jnp.where(blk.mask, mass[j], 0.0)
    h_row = row(h)
    f_a = kernel.dw_dr_over_r(blk.r, h_row[:, None], dim)  # grad_a W(r_ab, h_a) = dr * f_a
    f_b = kernel.dw_dr_over_r(blk.r, h[j], dim)
    f_bar = 0.5 * (f_a + f_b)
    v_ab = row(velocity)[:, None, :] - blk.neighbor_velocity(velocity)
    vr = jnp.sum(v_ab * blk.dr, axis=-1)
    if physics.formulation == "gradh":
        pa = P / (omega * rho * rho)
        coef = mb * (row(pa)[:, None] * f_a + pa[j] * f_b)
        dedt = row(pa) * jnp.sum(mb * f_a * vr, axis=1)
    else:
        pa = P / (rho * rho)
        coef = mb * (row(pa)[:, None] + pa[j]) * f_bar
        dedt = row(pa) * jnp.sum(mb * f_bar * vr, axis=1)
    if physics.viscosity is not None:
        h_bar = 0.5 * (h_row[:, None] + h[j])
        c_bar = 0.5 * (row(c)[:, None] + c[j])
        rho_bar = 0.5 * (row(rho)[:, None] + rho[j])
        pi, mu = monaghan_pi(vr, blk.r, c_bar, rho_bar, h_bar, params)
        if switch is not None:
            pi = pi * 0.5 * (row(switch)[:, None] + switch[j])
        pi = jnp.where(blk.mask, pi, 0.0)
        coef = coef + mb * pi * f_bar
        dedt = dedt + 0.5 * jnp.sum(mb * pi * f_bar * vr, axis=1)
        in_support = blk.mask & (blk.r < kernel.support * jnp.maximum(h_row[:, None], h[j]))
        mu_max = jnp.max(jnp.where(in_support, jnp.abs(mu), 0.0), axis=1)
    else:
        mu_max = jnp.zeros_like(h_row)
    accel = -jnp.sum(coef[..., None] * blk.dr, axis=1)
    return accel, dedt, mu_max


def calcforce(position: Array, velocity: Array, internal_energy: Array, mass: Array,
              h: Array, nbrs: NeighborList, params: Params, physics: Physics,
              search: NeighborSearch) -> Derivatives:
    """Accelerations and de/dt for one state.

    Args:
        position: ``[n, dim]`` (box frame). velocity: ``[n, dim]`` (v_pred in the step).
        internal_energy: ``[n]`` (e_pred). mass: ``[n]``. h: ``[n]`` (warm start if adaptive).
        nbrs: the neighbour list (valid at ``position``; see ``NeighborSearch.update``).
        params: differentiable alpha, beta, gamma. physics: static choices.
        search: the list's static description (boundaries, ghost buffer sizes).
    """
    blocks, overflow = jax.named_call(make_pairs, name="pairs")(position, nbrs, search)
    dens = jax.named_call(compute_density, name="density")(blocks, mass, h, physics)
    rho, h = dens.density, dens.smoothing_length
    P, c = pressure_and_sound_speed(rho, internal_energy, params, physics)
    switch = None
    if physics.viscosity_switch == "balsara":
        div, curl = jax.named_call(velocity_gradient, name="velocity_gradient")(
            blocks, velocity, mass, h, rho, physics)
        switch = balsara(div, curl, c, h)

    def force_pass():
        accel = jnp.zeros_like(position)
        dedt = jnp.zeros_like(h)
        mu_max = jnp.zeros_like(h)
        for blk in blocks:
            a, de, mu = _block_terms(blk, velocity, mass, h, rho, P, c, dens.omega, params,
                                     physics, switch)
            accel, dedt = blk.scatter_many((accel, dedt), (a, de))
            mu_max = (jnp.maximum(mu_max, mu) if blk.all_rows
                      else mu_max.at[blk.rows].max(mu, mode="drop"))
        return accel, dedt, mu_max

    accel, dedt, mu_max = jax.named_call(force_pass, name="forces")()
    dt, limiter = courant_dt(h, c, mu_max, accel, params, physics)
    return Derivatives(accel=accel, dedt=dedt, density=rho, pressure=P, sound_speed=c,
                       smoothing_length=h, omega=dens.omega, dt=dt, dt_limiter=limiter,
                       h_residual=dens.h_residual, overflow=overflow)
