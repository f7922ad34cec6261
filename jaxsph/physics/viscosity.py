"""Monaghan artificial viscosity (SPEC.md section 6)."""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array

from ..state import Params


def monaghan_pi(vr: Array, r: Array, c_bar: Array, rho_bar: Array, h_bar: Array,
                params: Params, alpha: Array | None = None,
                beta: Array | None = None) -> tuple[Array, Array]:
    """``(Pi_ab, mu_ab)`` on neighbour slots ``[n, K]``.

    ``mu_ab = hbar (v_ab . r_ab) / (r^2 + 0.01 hbar^2)`` and
    ``Pi_ab = (-alpha cbar mu + beta mu^2) / rhobar`` for approaching pairs
    (``v_ab . r_ab < 0``), else 0. ``vr`` is ``v_ab . r_ab``. ``alpha`` and ``beta`` are
    ``params``' unless given per pair (a switch's alpha_ab, beta_ab).
    """
    alpha = params.alpha if alpha is None else alpha
    beta = params.beta if beta is None else beta
    mu = h_bar * vr / (r * r + 0.01 * h_bar * h_bar)
    pi = (-alpha * c_bar * mu + beta * mu * mu) / rho_bar
    return jnp.where(vr < 0, pi, 0.0), mu
