"""Summation density and the smoothing-length solve (SPEC.md sections 2 and 3).

- Own-h density: ``rho_a = sum_b m_b W(r_ab, h_a)`` (b = a included), the density that
  defines h in the adaptive solve ``h_a = eta_h (m_a / rho_a)^(1/d)`` and the density of
  the grad-h formulation, with ``Omega_a = 1 - (dh_a/drho_a) sum_b m_b dW(r_ab, h_a)/dh_a``
  and ``dh/drho = -h / (d rho)``.
- Averaged density (the seed formulation, SPEC.md section 2):
  ``rho_a = sum_b m_b W_ab`` with ``W_ab = (W(r_ab, h_a) + W(r_ab, h_b)) / 2``. With
  adaptive h, h still comes from the own-h relation above (which has a per-particle
  Newton solve); the averaged sum is then evaluated with those h.

Sums run over the pair blocks of :mod:`jaxsph.pairs`: the real neighbours and, beside walls,
the mirror ghosts (which carry their source's m and h).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array

from ..kernels import Kernel
from ..pairs import PairBlock, RowChunks, slot_reduce, sum_rows
from ..state import Physics

Blocks = tuple[PairBlock | RowChunks, ...]
IMPLICIT = True  # implicit-function adjoint of the h solve (False: unrolled Newton; for benchmarks)


class DensityResult(eqx.Module):
    """Output of the density pass.

    Attributes:
        density: ``[n]`` rho used by the equation of state and the forces.
        smoothing_length: ``[n]`` h (solved, for adaptive h).
        omega: ``[n]`` the grad-h factor Omega (ones unless formulation == "gradh").
        h_residual: scalar, max relative residual of ``h = eta (m/rho)^(1/d)`` (0 for fixed h).
    """

    density: Array
    smoothing_length: Array
    omega: Array
    h_residual: Array


def _own_sums(blocks: Blocks, mass: Array, h: Array, kernel: Kernel, dim: int):
    """(sum_b m_b W(r_ab,h_a), sum_b m_b dW/dh(r_ab,h_a)) with the self term, ``[n]`` each."""
    zero = jnp.zeros_like(h)

    def rows(blk):
        mb = jnp.where(blk.mask, mass[blk.idx], 0.0)
        ha = blk.gather_rows(h)[:, None]
        return slot_reduce((mb * kernel.w(blk.r, ha, dim), mb * kernel.dw_dh(blk.r, ha, dim)))

    return sum_rows(blocks, rows, (mass * kernel.w(zero, h, dim),
                                   mass * kernel.dw_dh(zero, h, dim)))


def target_density(h, mass, physics: Physics):
    """``m (eta_h / h)^d``: the density that h stands for (the h solve's right-hand side)."""
    return mass * (physics.eta_h / h) ** physics.dim


def newton_step(h, rho, drho_dh, mass, physics: Physics, xp=jnp):
    """One Newton step of ``g(h) = rho(h) - m (eta_h / h)^d = 0`` per particle, from the
    own-h sums ``rho`` and ``d rho / dh`` at ``h``, limited to a factor of 2 (``xp``: the
    array module, ``numpy`` for the host's solve of :mod:`jaxsph.physics.host_h`)."""
    dim = physics.dim
    target = target_density(h, mass, physics)
    g = rho - target
    dg = drho_dh + dim * target / h
    step = xp.where(dg > 0, g / xp.where(dg > 0, dg, 1.0), 0.0)
    return xp.clip(h - step, 0.5 * h, 2.0 * h)


def _newton_solve(sums, consts, mass: Array, h0: Array, physics: Physics,
                  iterations: int) -> tuple[Array, Array, Array, Array]:
    """The solve of :func:`solve_smoothing_length` for the rows that ``sums(h, consts) ->
    (rho, drho_dh)`` sums over; ``consts`` is the pytree of arrays the sums read (the pair
    geometry and masses: what the solved h depends on), ``mass`` and ``h0`` are the rows'.
    Returns ``(h, rho, drho_dh, relative residual)``, each per row.

    With :data:`IMPLICIT` the solve is a ``jax.custom_jvp`` whose rule is the implicit
    function's: ``dh = -(dg/dh)^-1 (dg/dconsts . dconsts + dg/dm . dm)`` at the solved h,
    ``dg/dh`` diagonal (own-h sums), no dependence on ``h0``. It is what
    ``jax.lax.custom_root`` computes, but ``custom_root`` traces the residual's
    linearisation whenever it is called, differentiated or not: tracing the initial h solve
    of Sod took 0.16-0.23 s with it and 0.07-0.09 s without. A ``custom_jvp`` rule is
    traced only where something differentiates it."""
    def target(h, m):
        return target_density(h, m, physics)

    def residual(h, c, m):
        return sums(h, c)[0] - target(h, m)

    def iterate(start, c, m):
        def newton(h, _):
            return newton_step(h, *sums(h, c), m, physics, jnp), None

        return jax.lax.scan(newton, start, None, length=iterations)[0]

    if IMPLICIT:
        solve = jax.custom_jvp(iterate)

        @solve.defjvp
        def _implicit(primals, tangents):
            start, c, m = primals
            _, dc, dm = tangents
            h = solve(start, c, m)  # itself: higher derivatives take this rule again
            # d(residual_a)/d(h_b) is diagonal (own-h sums): its diagonal is one JVP of ones.
            diag = jax.jvp(lambda x: residual(x, c, m), (h,), (jnp.ones_like(h),))[1]
            dg = jax.jvp(lambda c_, m_: residual(h, c_, m_), (c, m), (dc, dm))[1]
            ok = diag > 0
            return h, jnp.where(ok, -dg / jnp.where(ok, diag, 1.0), 0.0)

        h = solve(h0, consts, mass)
    else:
        h = iterate(h0, consts, mass)
    rho, drho_dh = sums(h, consts)
    return h, rho, drho_dh, jnp.abs(rho - target(h, mass)) / rho


def solve_smoothing_length(pairs: Blocks, mass: Array, h0: Array, physics: Physics,
                           iterations: int | None = None) -> tuple[Array, Array, Array, Array]:
    """Newton solve of ``rho_sum(h_a) = m_a (eta_h / h_a)^d`` per particle.

    Starts from ``h0 [n]`` (the last h) and takes a fixed number of Newton steps, each
    limited to a factor of 2. Its derivative is the implicit function's (a
    ``jax.custom_jvp``, see :func:`_newton_solve`): ``dh = -(dg/dh)^-1 dg`` at the solved h,
    with ``g = rho_sum(h) - m (eta/h)^d``, whose Jacobian in h is diagonal (own-h sums), so
    the adjoint is one division instead of the reverse pass through every Newton step. The
    two agree to the solve's residual; with :data:`IMPLICIT` False the Newton steps are
    differentiated as unrolled (kept for the gradient benchmark).

    The sums are own-h, so each particle's solve needs only its own row of pairs. Where the
    real pairs are the only block and come in row chunks (:class:`~jaxsph.pairs.RowChunks`:
    no walls, no long rows), each chunk runs its whole solve on its own geometry, taken once
    (otherwise every Newton step would take it anew from memory).

    Returns:
        ``(h, rho, drho_dh, residual)``: ``[n]`` each and the scalar max relative residual.
    """
    kernel, dim = physics.kernel_obj, physics.dim
    iterations = physics.h_iterations if iterations is None else iterations
    if len(pairs) == 1 and isinstance(pairs[0], RowChunks):
        def sums(h, c):
            r, mb, m_row = c
            z = jnp.zeros_like(h)
            w, dw_dh = slot_reduce((mb * kernel.w(r, h[:, None], dim),
                                    mb * kernel.dw_dh(r, h[:, None], dim)))
            return m_row * kernel.w(z, h, dim) + w, m_row * kernel.dw_dh(z, h, dim) + dw_dh

        def chunk(blk):
            m_row = blk.gather_rows(mass)
            consts = (blk.r, jnp.where(blk.mask, mass[blk.idx], 0.0), m_row)
            return _newton_solve(sums, consts, m_row, blk.gather_rows(h0), physics, iterations)

        h, rho, drho_dh, rel = pairs[0].map(chunk)
    else:
        h, rho, drho_dh, rel = _newton_solve(
            lambda h, c: _own_sums(c[0], c[1], h, kernel, dim), (pairs, mass), mass, h0,
            physics, iterations)
    return h, rho, drho_dh, jnp.max(rel)


def compute_density(pairs: Blocks, mass: Array, h: Array, physics: Physics) -> DensityResult:
    """The density pass for ``physics`` (fixed or adaptive h, averaged or grad-h)."""
    kernel, dim = physics.kernel_obj, physics.dim
    if physics.adaptive_h:
        h, rho_own, drho_dh, residual = solve_smoothing_length(pairs, mass, h, physics)
    else:
        residual = jnp.zeros((), h.dtype)
    if physics.formulation == "gradh":
        # Omega = 1 - (dh/drho) sum m dW/dh, dh/drho = -h/(d rho).
        omega = 1.0 + h / (dim * rho_own) * drho_dh
        return DensityResult(rho_own, h, omega, residual)
    zero = jnp.zeros_like(h)

    def rows(blk):
        mb = jnp.where(blk.mask, mass[blk.idx], 0.0)
        w_ab = 0.5 * (kernel.w(blk.r, blk.gather_rows(h)[:, None], dim)
                      + kernel.w(blk.r, h[blk.idx], dim))
        return (jnp.sum(mb * w_ab, axis=1),)

    (rho,) = sum_rows(pairs, rows, (mass * kernel.w(zero, h, dim),))
    return DensityResult(rho, h, jnp.ones_like(h), residual)
