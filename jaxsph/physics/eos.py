"""Equations of state (SPEC.md section 3)."""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array

from ..state import Params, Physics


def pressure_and_sound_speed(rho: Array, e: Array, params: Params,
                             physics: Physics) -> tuple[Array, Array]:
    """``(P [n], c [n])`` from density and specific internal energy.

    ideal:      ``P = (gamma - 1) rho e``, ``c = sqrt(gamma (gamma - 1) e)``.
    isothermal: ``c^2 = (gamma - 1) e`` held per particle, ``P = c^2 rho``.
    """
    g = params.gamma
    if physics.eos == "ideal":
        return (g - 1.0) * rho * e, jnp.sqrt(g * (g - 1.0) * e)
    c2 = (g - 1.0) * e
    return c2 * rho, jnp.sqrt(c2)
