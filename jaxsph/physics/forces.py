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

where the viscous terms use the averaged kernel gradient in both formulations.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array

from ..neighbors import pair_geometry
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


def calcforce(position: Array, velocity: Array, internal_energy: Array, mass: Array,
              h: Array, idx: Array, params: Params, physics: Physics,
              displacement) -> Derivatives:
    """Accelerations and de/dt for one state.

    Args:
        position: ``[n, dim]`` (box frame). velocity: ``[n, dim]`` (v_pred in the step).
        internal_energy: ``[n]`` (e_pred). mass: ``[n]``. h: ``[n]`` (warm start if adaptive).
        idx: ``[n, K]`` dense neighbour list (``n`` on padded slots).
        params: differentiable alpha, beta, gamma. physics: static choices.
        displacement: minimum-image displacement ``(r_a, r_b) -> r_a - r_b``.
    """
    kernel, dim = physics.kernel_obj, physics.dim
    pairs = jax.named_call(pair_geometry, name="pairs")(position, idx, displacement)
    dens = jax.named_call(compute_density, name="density")(pairs, mass, h, physics)
    rho, h = dens.density, dens.smoothing_length
    P, c = pressure_and_sound_speed(rho, internal_energy, params, physics)

    j = pairs.idx
    mb = jnp.where(pairs.mask, mass[j], 0.0)
    f_a = kernel.dw_dr_over_r(pairs.r, h[:, None], dim)  # grad_a W(r_ab, h_a) = dr * f_a
    f_b = kernel.dw_dr_over_r(pairs.r, h[j], dim)
    f_bar = 0.5 * (f_a + f_b)
    v_ab = velocity[:, None, :] - velocity[j]
    vr = jnp.sum(v_ab * pairs.dr, axis=-1)

    def force_pass():
        if physics.formulation == "gradh":
            pa = P / (dens.omega * rho * rho)
            coef = mb * (pa[:, None] * f_a + pa[j] * f_b)
            dedt = pa * jnp.sum(mb * f_a * vr, axis=1)
        else:
            pa = P / (rho * rho)
            coef = mb * (pa[:, None] + pa[j]) * f_bar
            dedt = pa * jnp.sum(mb * f_bar * vr, axis=1)
        if physics.viscosity is not None:
            h_bar = 0.5 * (h[:, None] + h[j])
            c_bar = 0.5 * (c[:, None] + c[j])
            rho_bar = 0.5 * (rho[:, None] + rho[j])
            pi, mu = monaghan_pi(vr, pairs.r, c_bar, rho_bar, h_bar, params)
            pi = jnp.where(pairs.mask, pi, 0.0)
            coef = coef + mb * pi * f_bar
            dedt = dedt + 0.5 * jnp.sum(mb * pi * f_bar * vr, axis=1)
            in_support = pairs.mask & (
                pairs.r < kernel.support * jnp.maximum(h[:, None], h[j]))
            mu_max = jnp.max(jnp.where(in_support, jnp.abs(mu), 0.0), axis=1)
        else:
            mu_max = jnp.zeros_like(h)
        accel = -jnp.sum(coef[..., None] * pairs.dr, axis=1)
        return accel, dedt, mu_max

    accel, dedt, mu_max = jax.named_call(force_pass, name="forces")()
    dt, limiter = courant_dt(h, c, mu_max, accel, params, physics)
    return Derivatives(accel=accel, dedt=dedt, density=rho, pressure=P, sound_speed=c,
                       smoothing_length=h, omega=dens.omega, dt=dt, dt_limiter=limiter,
                       h_residual=dens.h_residual)
