"""Time-step criteria (SPEC.md section 7)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array

from ..state import Params, Physics


def beta_over_alpha(params: Params) -> Array:
    """``beta / alpha``, the ratio a per-particle alpha keeps (0 where alpha is 0)."""
    ok = params.alpha > 0
    return jnp.where(ok, params.beta / jnp.where(ok, params.alpha, 1.0), 0.0)


def courant_dt(h: Array, c: Array, mu_max: Array, accel: Array, params: Params,
               physics: Physics, alpha: Array | None = None) -> tuple[Array, Array]:
    """``(dt, limiter)``: scalar dt = min(Courant, force criterion) and the particle that sets it.

    Courant: ``C_cfl min_a h_a / (c_a + 1.2 (alpha c_a + beta max_b |mu_ab|))``;
    force:   ``C_f min_a sqrt(h_a / |a_a|)``. Without viscosity the alpha/beta terms vanish.
    With a per-particle ``alpha`` [n] (the mm97 or cd10 switch) each particle's signal takes its own
    alpha_a and ``beta_a = (beta / alpha) alpha_a``.
    """
    if physics.viscosity is None:
        signal = c
    else:
        with jax.named_scope("viscosity"):
            if alpha is None:
                signal = c + 1.2 * (params.alpha * c + params.beta * mu_max)
            else:
                signal = c + 1.2 * alpha * (c + beta_over_alpha(params) * mu_max)
    inf = jnp.asarray(jnp.inf, h.dtype)
    # signal == 0 (cold gas at rest) imposes no limit; a NaN signal stays NaN so that the
    # host check sees it instead of the particle silently dropping out of the minimum.
    still = signal == 0
    dt_c = jnp.where(still, inf, h / jnp.where(still, 1.0, signal))
    amag2 = jnp.sum(accel * accel, axis=-1)
    ok = amag2 > 0
    # sqrt(h/|a|), written with the guard so that its gradient is finite at a = 0.
    dt_f = jnp.where(ok, jnp.sqrt(h / jnp.sqrt(jnp.where(ok, amag2, 1.0))), inf)
    dt_a = jnp.minimum(physics.cfl * dt_c, physics.force_cfl * dt_f)
    return jnp.min(dt_a), jnp.argmin(dt_a)
