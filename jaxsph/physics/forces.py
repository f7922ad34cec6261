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

With ``Physics.gradient == "iad"`` (the integral approach to derivatives, in the conservative
form of Rosswog 2015) the pressure terms take ``G_a = -C_a r_ab W(r_ab, h_a)`` in place of
``grad_a W(r_ab, h_a)`` (and ``G_b = -C_b r_ab W(r_ab, h_b)`` for the neighbour's side), with
``C_a = [sum_b (m_b/rho_b) r_ab r_ab^T W(r_ab, h_a)]^-1`` (see :func:`iad_matrix`)::

    dv_a/dt = - sum_b m_b [P_a/rho_a^2 G_a + P_b/rho_b^2 G_b] - visc
    de_a/dt = P_a/rho_a^2 sum_b m_b v_ab . G_a + visc heating

``G_a`` and ``G_b`` both change sign when a and b swap, so momentum and energy are still
conserved to round-off (angular momentum is not: the pair force is no longer central). The
gradient of a linear field is exact on any arrangement, which removes the lattice error
that a radial kernel's sums carry in 2-D and 3-D at a fixed h/dx (the sound wave's phase
error; README, Accuracy). No Omega term enters (C already normalises the sum).
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array

from ..neighbors import NeighborList, NeighborSearch
from ..pairs import PairBlock, make_pairs, per_row, slot_reduce, sum_rows
from ..state import Params, Physics
from .density import compute_density
from .eos import pressure_and_sound_speed
from .timestep import beta_over_alpha, courant_dt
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
        dalpha_dt: ``[n]`` d alpha_a/dt of the mm97 switch, or None without it.
        alpha_loc: ``[n]`` the cd10 switch's local alpha (the value a particle's alpha
            jumps up to, and decays towards), or None without it.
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
    dalpha_dt: Array | None = None
    alpha_loc: Array | None = None


def velocity_gradient(blocks, velocity: Array, mass: Array, h: Array, rho: Array,
                      physics: Physics, omega: Array | None = None) -> tuple[Array, Array]:
    """``(div v [n], |curl v| [n])`` (SPEC.md section 5): ``Omega_a rho_a div v_a = sum_b m_b
    (v_b - v_a) . grad_a W(r_ab, h_a)``, and the curl from the same sum with a cross product.

    ``omega`` is the grad-h factor (None: 1). With it, div v is the one the density
    estimate's own rate implies, ``-(d rho_a/dt) / rho_a`` (as in Phantom), the same sum the
    compression work of de/dt takes: on a lattice with M4 at h = 1.2 dx it matches an
    analytic field to 5e-4 where the sum without Omega is 2 % off (the lattice's
    normalisation, which Omega carries)."""
    kernel, dim = physics.kernel_obj, physics.dim

    def rows(blk):
        mb = jnp.where(blk.mask, mass[blk.idx], 0.0)
        grad = blk.dr * kernel.dw_dr_over_r(blk.r, blk.gather_rows(h)[:, None], dim)[..., None]
        v_ba = blk.neighbor_velocity(velocity) - blk.gather_rows(velocity)[:, None, :]
        div_b = mb * jnp.sum(v_ba * grad, axis=-1)
        if dim == 2:
            cross = (v_ba[..., 0] * grad[..., 1] - v_ba[..., 1] * grad[..., 0])[..., None]
        elif dim == 3:
            cross = jnp.cross(v_ba, grad)
        else:
            cross = jnp.zeros(v_ba.shape[:-1] + (1,), h.dtype)
        out = slot_reduce((div_b,) + tuple(mb * cross[..., i] for i in range(cross.shape[-1])))
        return out[0], jnp.stack(out[1:], axis=-1)

    div, curl = sum_rows(blocks, rows, (jnp.zeros_like(h),
                                        jnp.zeros((h.shape[0], 3 if dim == 3 else 1), h.dtype)))
    curl_norm = jnp.sqrt(jnp.sum(curl * curl, axis=-1))
    scale = rho if omega is None else rho * omega
    return div / scale, curl_norm / scale


def velocity_gradient_tensor(blocks, velocity: Array, accel: Array, mass: Array, h: Array,
                             rho: Array, physics: Physics,
                             omega: Array | None = None) -> tuple[Array, Array]:
    """``(grad v [n, dim, dim], div a [n])``, with ``grad v[a, i, j] = d v_i / d x_j`` at a
    from ``Omega_a rho_a grad v_a = sum_b m_b (v_b - v_a) (x) grad_a W(r_ab, h_a)`` and
    ``div a`` from the same sum over the accelerations ``accel`` [n, dim] (the estimator of
    :func:`velocity_gradient`; a mirror ghost reflects both vectors)."""
    kernel, dim = physics.kernel_obj, physics.dim

    def rows(blk):
        mb = jnp.where(blk.mask, mass[blk.idx], 0.0)
        grad = blk.dr * kernel.dw_dr_over_r(blk.r, blk.gather_rows(h)[:, None], dim)[..., None]
        v_ba = blk.neighbor_velocity(velocity) - blk.gather_rows(velocity)[:, None, :]
        a_ba = blk.neighbor_velocity(accel) - blk.gather_rows(accel)[:, None, :]
        out = slot_reduce(tuple(mb * v_ba[..., i] * grad[..., k] for i in range(dim)
                                for k in range(dim))
                          + (mb * jnp.sum(a_ba * grad, axis=-1),))
        return jnp.stack(out[:-1], axis=-1).reshape(-1, dim, dim), out[-1]

    grad_v, div_a = sum_rows(blocks, rows, (jnp.zeros((h.shape[0], dim, dim), h.dtype),
                                            jnp.zeros_like(h)))
    scale = rho if omega is None else rho * omega
    return grad_v / scale[:, None, None], div_a / scale


def cullen_dehnen(grad_v: Array, div_a: Array, c: Array, h: Array, params: Params) -> Array:
    """Cullen & Dehnen (2010) in Phantom's form (Price et al. 2018): the local alpha
    ``clip(10 h^2 xi max(-d(div v)/dt, 0) / c^2, alpha_min, alpha)`` with
    ``d(div v)/dt = div a - tr(grad v . grad v)`` and the limiter ``xi = max(-div v, 0)^2 /
    (max(-div v, 0)^2 + |curl v|^2)`` (1 where both vanish)."""
    div = jnp.trace(grad_v, axis1=1, axis2=2)
    ddiv_dt = div_a - jnp.einsum("nij,nji->n", grad_v, grad_v)
    anti = grad_v - jnp.swapaxes(grad_v, 1, 2)
    curl2 = 0.5 * jnp.sum(anti * anti, axis=(1, 2))  # |curl v|^2 in any dimension
    fac = jnp.maximum(-div, 0.0) ** 2
    den = fac + curl2
    ok = den > 0
    xi = jnp.where(ok, fac / jnp.where(ok, den, 1.0), 1.0)
    c2 = c * c
    hot = c2 > 0
    source = 10.0 * h * h * xi * jnp.maximum(-ddiv_dt, 0.0)
    loc = jnp.where(hot, source / jnp.where(hot, c2, 1.0), params.alpha)
    return jnp.clip(loc, params.alpha_min, params.alpha)


def _inverse_spd(m: Array, dim: int) -> tuple[Array, Array]:
    """Closed-form inverse of ``[n, dim, dim]`` symmetric matrices and a ``[n]`` flag that is
    False where one is too close to singular (determinant below 1e-8 of its trace's scale)."""
    if dim == 1:
        det = m[:, 0, 0]
        adj = jnp.ones_like(m)
    elif dim == 2:
        a, b, d = m[:, 0, 0], m[:, 0, 1], m[:, 1, 1]
        det = a * d - b * b
        adj = jnp.stack([jnp.stack([d, -b], -1), jnp.stack([-b, a], -1)], -2)
    else:
        r0, r1, r2 = m[:, 0], m[:, 1], m[:, 2]
        c0, c1, c2 = jnp.cross(r1, r2), jnp.cross(r2, r0), jnp.cross(r0, r1)
        det = jnp.sum(r0 * c0, axis=-1)
        adj = jnp.stack([c0, c1, c2], -1)  # symmetric m: columns are the cross products
    scale = (jnp.trace(m, axis1=1, axis2=2) / dim) ** dim
    ok = det > 1e-8 * scale
    inv = adj / jnp.where(ok, det, 1.0)[:, None, None]
    return jnp.where(ok[:, None, None], inv, 0.0), ok


def iad_matrix(blocks, mass: Array, h: Array, rho: Array,
               physics: Physics) -> tuple[Array, Array]:
    """The integral-approach matrices ``C_a [n, dim, dim]`` and the ``[n]`` flag of those
    that could be inverted (a particle whose neighbours span fewer than ``dim`` directions
    falls back to the kernel gradient, which keeps the pair terms antisymmetric).

    ``C_a^-1 = sum_b (m_b / rho_b) r_ab r_ab^T W(r_ab, h_a)`` over all pair blocks (the self
    term adds nothing). Ghosts carry their source's m, rho and h."""
    kernel, dim = physics.kernel_obj, physics.dim
    vol = mass / rho

    def rows(blk):
        vb = jnp.where(blk.mask, vol[blk.idx], 0.0)
        wa = kernel.w(blk.r, blk.gather_rows(h)[:, None], dim)
        vw = vb * wa
        upper = [(i, k) for i in range(dim) for k in range(i, dim)]  # the matrix is symmetric
        out = dict(zip(upper, slot_reduce(tuple(vw * blk.dr[..., i] * blk.dr[..., k]
                                                for i, k in upper)), strict=True))
        return (jnp.stack([jnp.stack([out[min(i, k), max(i, k)] for k in range(dim)], -1)
                           for i in range(dim)], -2),)

    (tau,) = sum_rows(blocks, rows, (jnp.zeros((h.shape[0], dim, dim), h.dtype),))
    return _inverse_spd(tau, dim)


def _iad_side(cr: Array, ok: Array, dr: Array, w: Array, f: Array) -> Array:
    """``G = -C r_ab W`` for one side of each pair, from ``cr = C r_ab [R, K, dim]``, or the
    kernel gradient ``r_ab f`` where ``ok [R, K]`` says that side's ``C`` is unusable."""
    return jnp.where(ok[..., None], -cr * w[..., None], dr * f[..., None])


def balsara(div: Array, curl: Array, c: Array, h: Array) -> Array:
    """Balsara (1995) shear limiter ``f = |div v| / (|div v| + |curl v| + 1e-4 c / h)``."""
    den = jnp.abs(div) + curl + 1e-4 * c / h
    return jnp.where(den > 0, jnp.abs(div) / jnp.where(den > 0, den, 1.0), 1.0)


def conductivity_signal(vr: Array, r: Array, dP: Array, rho_bar: Array,
                        physics: Physics) -> Array:
    """The conductivity's signal speed on pair slots: ``sqrt(|P_a - P_b| / rhobar)``
    ("price2008") or ``|v_ab . rhat|`` on approaching pairs ("velocity"); both with
    guards that keep the value and its derivative finite where they vanish."""
    if physics.conductivity == "price2008":
        x = jnp.abs(dP) / rho_bar
        ok = x > 0
        return jnp.where(ok, jnp.sqrt(jnp.where(ok, x, 1.0)), 0.0)
    ok = (vr < 0) & (r > 0)
    return jnp.where(ok, -vr / jnp.where(ok, r, 1.0), 0.0)


def morris_monaghan(alpha: Array, div: Array, c: Array, h: Array, params: Params) -> Array:
    """Morris & Monaghan (1997): ``d alpha_a/dt = -(alpha_a - alpha_min) sigma c_a / h_a +
    max(-div v_a, 0) (alpha_max - alpha_a)``, with ``alpha_max = params.alpha``."""
    decay = (alpha - params.alpha_min) * params.sigma * c / h
    return -decay + jnp.maximum(-div, 0.0) * (params.alpha - alpha)


def _block_terms(blk: PairBlock, velocity: Array, mass: Array, h: Array, rho: Array,
                 P: Array, c: Array, omega: Array, params: Params, physics: Physics,
                 switch: Array | None = None, iad: tuple | None = None,
                 energy: Array | None = None, alpha: Array | None = None):
    """Per-row (accel, de/dt, max |mu|) of one pair block (SPEC.md sections 3-6, and the
    conductivity of section 10 from ``energy`` [n] where ``physics.conductivity`` is set);
    ``iad`` is ``(C, ok)`` of :func:`iad_matrix` when the pressure terms take the integral
    gradients; ``alpha`` [n] is the mm97 switch's per-particle alpha."""
    kernel, dim = physics.kernel_obj, physics.dim
    j = blk.idx
    row = blk.gather_rows
    mb = jnp.where(blk.mask, mass[j], 0.0)
    h_row = row(h)
    if physics.formulation == "gradh" and iad is None:
        pa = P / (omega * rho * rho)
    else:
        pa = P / (rho * rho)
    # The neighbours' fields in one gather: its transpose in reverse mode is one scatter of
    # [R, K, F] instead of one per field (a scatter costs about the same for any F on CPU).
    conduct = physics.conductivity is not None
    cols = [h, pa]
    if physics.viscosity is not None:
        cols += [c]
    if physics.viscosity is not None or conduct:
        cols += [rho]
    if conduct:
        cols += [P, energy]
    if alpha is not None:
        cols += [alpha]
    gathered = jnp.concatenate([jnp.stack(cols, axis=-1), velocity], axis=-1)[j]
    h_j, pa_j = gathered[..., 0], gathered[..., 1]
    at = 2
    if physics.viscosity is not None:
        c_j = gathered[..., at]
        at += 1
    if physics.viscosity is not None or conduct:
        rho_j = gathered[..., at]
        rho_bar = 0.5 * (row(rho)[:, None] + rho_j)
        at += 1
    if conduct:
        P_j, e_j = gathered[..., at], gathered[..., at + 1]
        at += 2
    if alpha is not None:
        alpha_j = gathered[..., at]
    v_j = gathered[..., len(cols):]
    if blk.flip is not None:
        v_j = v_j * blk.flip[:, None, :]
    f_a = kernel.dw_dr_over_r(blk.r, h_row[:, None], dim)  # grad_a W(r_ab, h_a) = dr * f_a
    f_b = kernel.dw_dr_over_r(blk.r, h_j, dim)
    f_bar = 0.5 * (f_a + f_b)
    v_ab = row(velocity)[:, None, :] - v_j
    vr = jnp.sum(v_ab * blk.dr, axis=-1)
    pa_row = row(pa)[:, None]
    # Every per-slot term, then one fused reduction over the slots (pairs.slot_reduce).
    push = None  # the IAD pressure terms, [R, K, dim]
    if iad is not None:
        c_mat, ok = iad
        c_b = c_mat[j]
        if blk.flip is not None:  # a mirror ghost's matrix is its source's, reflected
            c_b = c_b * blk.flip[:, None, :, None] * blk.flip[:, None, None, :]
        ok_a = jnp.broadcast_to(row(ok)[:, None], blk.r.shape)
        g_a = _iad_side(jnp.einsum("rij,rkj->rki", row(c_mat), blk.dr), ok_a, blk.dr,
                        kernel.w(blk.r, h_row[:, None], dim), f_a)
        g_b = _iad_side(jnp.einsum("rkij,rkj->rki", c_b, blk.dr), ok[j], blk.dr,
                        kernel.w(blk.r, h_j, dim), f_b)
        push = -mb[..., None] * (pa_row[..., None] * g_a + pa_j[..., None] * g_b)
        coef = jnp.zeros_like(blk.r)
        de = pa_row * mb * jnp.sum(v_ab * g_a, axis=-1)
    elif physics.formulation == "gradh":
        coef = mb * (pa_row * f_a + pa_j * f_b)
        de = pa_row * mb * f_a * vr
    else:
        coef = mb * (pa_row + pa_j) * f_bar
        de = pa_row * mb * f_bar * vr
    mu_slot = None
    # Each optional term under its own name scope: a test reads the step's jaxpr for them.
    if physics.viscosity is not None:
        with jax.named_scope("viscosity"):
            h_bar = 0.5 * (h_row[:, None] + h_j)
            c_bar = 0.5 * (row(c)[:, None] + c_j)
            if alpha is None:
                pi, mu = monaghan_pi(vr, blk.r, c_bar, rho_bar, h_bar, params)
            else:
                alpha_ab = 0.5 * (row(alpha)[:, None] + alpha_j)
                pi, mu = monaghan_pi(vr, blk.r, c_bar, rho_bar, h_bar, params, alpha_ab,
                                     beta_over_alpha(params) * alpha_ab)
            if switch is not None:
                pi = pi * 0.5 * (row(switch)[:, None] + switch[j])
            pi = jnp.where(blk.mask, pi, 0.0)
            coef = coef + mb * pi * f_bar
            de = de + 0.5 * mb * pi * f_bar * vr
            in_support = blk.mask & (blk.r < kernel.support
                                     * jnp.maximum(h_row[:, None], h_j))
            mu_slot = jnp.where(in_support, jnp.abs(mu), 0.0)
    if conduct:
        # Price (2008): de_a/dt += sum_b m_b alpha_u v_sig (e_a - e_b) / rhobar F_ab, with
        # grad_a W_ab = rhat F_ab, F_ab = r f_bar <= 0: heat flows from the hotter particle.
        with jax.named_scope("conductivity"):
            vsig = conductivity_signal(vr, blk.r, row(P)[:, None] - P_j, rho_bar, physics)
            flux = mb * vsig * (row(energy)[:, None] - e_j) / rho_bar * f_bar * blk.r
    acc = tuple(-coef * blk.dr[..., i] if push is None
                else -coef * blk.dr[..., i] + push[..., i] for i in range(dim))
    # The heat flux is reduced on its own, so that the rest of de/dt does not change (to
    # the bit) when conduction is switched on.
    out = slot_reduce(acc + (de,) + ((flux,) if conduct else ()),
                      () if mu_slot is None else (mu_slot,))
    accel, dedt = jnp.stack(out[:dim], axis=-1), out[dim]
    if conduct:
        dedt = dedt + params.alpha_u * out[dim + 1]
    mu_max = out[-1] if mu_slot is not None else jnp.zeros_like(h_row)
    return accel, dedt, mu_max


def calcforce(position: Array, velocity: Array, internal_energy: Array, mass: Array,
              h: Array, nbrs: NeighborList, params: Params, physics: Physics,
              search: NeighborSearch, alpha: Array | None = None,
              accel_prev: Array | None = None) -> Derivatives:
    """Accelerations and de/dt for one state.

    Args:
        position: ``[n, dim]`` (box frame). velocity: ``[n, dim]`` (v_pred in the step).
        internal_energy: ``[n]`` (e_pred). mass: ``[n]``. h: ``[n]`` (warm start if adaptive).
        nbrs: the neighbour list (valid at ``position``; see ``NeighborSearch.update``).
        params: differentiable alpha, beta, gamma. physics: static choices.
        search: the list's static description (boundaries, ghost buffer sizes).
        alpha: ``[n]`` the per-particle alpha of the mm97 or cd10 switch (required with
            either).
        accel_prev: ``[n, dim]`` the last force evaluation's accelerations, from which the
            cd10 switch takes d(div v)/dt (None: zero, as at the first evaluation).
    """
    if physics.pair_kernels == "native":
        return _native_calcforce(position, velocity, internal_energy, mass, h, nbrs, params,
                                 physics, search)
    blocks, overflow = jax.named_call(make_pairs, name="pairs")(position, nbrs, search)
    dens = jax.named_call(compute_density, name="density")(blocks, mass, h, physics)
    rho, h = dens.density, dens.smoothing_length
    P, c = pressure_and_sound_speed(rho, internal_energy, params, physics)
    switch = dalpha = alpha_loc = None
    if physics.alpha_switch and alpha is None:
        raise ValueError(f"viscosity_switch {physics.viscosity_switch!r} needs the particles' "
                         "alpha (Particles.alpha; bootstrap sets it)")
    if physics.viscosity_switch in ("balsara", "mm97", "mm97_balsara"):
        with jax.named_scope("viscosity_switch"):
            div, curl = velocity_gradient(blocks, velocity, mass, h, rho, physics,
                                          dens.omega)
            if physics.viscosity_switch != "mm97":
                switch = balsara(div, curl, c, h)
            if physics.viscosity_switch != "balsara":
                dalpha = morris_monaghan(alpha, div, c, h, params)
            else:
                alpha = None
    elif physics.viscosity_switch == "cd10":
        with jax.named_scope("viscosity_switch"):
            a_prev = jnp.zeros_like(velocity) if accel_prev is None else accel_prev
            grad_v, div_a = velocity_gradient_tensor(blocks, velocity, a_prev, mass, h, rho,
                                                     physics, dens.omega)
            alpha_loc = cullen_dehnen(grad_v, div_a, c, h, params)
            alpha = jnp.maximum(alpha, alpha_loc)  # the jump up, before this evaluation
    else:
        alpha = None
    iad = None
    if physics.gradient == "iad":
        with jax.named_scope("iad"):
            iad = iad_matrix(blocks, mass, h, rho, physics)

    def force_pass():
        accel = jnp.zeros_like(position)
        dedt = jnp.zeros_like(h)
        mu_max = jnp.zeros_like(h)
        for blk in blocks:
            a, de, mu = per_row(blk, lambda b: _block_terms(
                b, velocity, mass, h, rho, P, c, dens.omega, params, physics, switch, iad,
                internal_energy, alpha))
            accel, dedt = blk.scatter_many((accel, dedt), (a, de))
            mu_max = (jnp.maximum(mu_max, mu) if blk.all_rows
                      else mu_max.at[blk.rows].max(mu, mode="drop"))
        return accel, dedt, mu_max

    accel, dedt, mu_max = jax.named_call(force_pass, name="forces")()
    dt, limiter = courant_dt(h, c, mu_max, accel, params, physics, alpha)
    return Derivatives(accel=accel, dedt=dedt, density=rho, pressure=P, sound_speed=c,
                       smoothing_length=h, omega=dens.omega, dt=dt, dt_limiter=limiter,
                       h_residual=dens.h_residual, overflow=overflow, dalpha_dt=dalpha,
                       alpha_loc=alpha_loc)


def _native_passes(position, velocity, internal_energy, mass, h, nbrs, params,
                   physics: Physics) -> Derivatives:
    """CALCFORCE with the passes over the pairs in :mod:`jaxsph.native` (the default
    physics; ``Physics.native_unsupported`` lists what it leaves out)."""
    from .. import native

    n, dim = position.shape
    dtype = mass.dtype
    idx = nbrs.idx.astype(jnp.int32)
    m_extra = nbrs.extra_rows.shape[0]
    if m_extra:
        xrow = jnp.full(n, -1, jnp.int32).at[nbrs.extra_rows].set(
            jnp.arange(m_extra, dtype=jnp.int32), mode="drop")
        extra = nbrs.extra_idx.astype(jnp.int32)
    else:
        xrow = jnp.full(n, -1, jnp.int32)
        extra = jnp.full((1, 1), n, jnp.int32)
    box = jnp.asarray(physics.box, dtype)
    with jax.named_scope("density"):
        h, rho, drho_dh, rel = native.density(position, mass, h, idx, xrow, extra, box,
                                              physics)
        omega = 1.0 + h / (dim * rho) * drho_dh
    P, c = pressure_and_sound_speed(rho, internal_energy, params, physics)
    with jax.named_scope("forces"):
        accel, dedt, mu_max = native.forces(position, velocity, mass, h, rho,
                                            P / (omega * rho * rho), c, idx, xrow, extra,
                                            box, params.alpha.astype(dtype),
                                            params.beta.astype(dtype), physics)
    dt, limiter = courant_dt(h, c, mu_max, accel, params, physics)
    return Derivatives(accel=accel, dedt=dedt, density=rho, pressure=P, sound_speed=c,
                       smoothing_length=h, omega=omega, dt=dt, dt_limiter=limiter,
                       h_residual=jnp.max(rel), overflow=jnp.asarray(0, jnp.int32))


def _native_calcforce(position, velocity, internal_energy, mass, h, nbrs, params,
                      physics: Physics, search: NeighborSearch) -> Derivatives:
    """The native CALCFORCE as a ``jax.custom_vjp``: the forward pass is
    :func:`_native_passes`, the backward pass the VJP of the ``jax.numpy`` CALCFORCE at the
    same inputs (the same function to round-off)."""
    reference = physics.replace(pair_kernels="xla")
    ref_search = dataclasses.replace(search, physics=search.physics.replace(pair_kernels="xla"))

    @jax.custom_vjp
    def run(position, velocity, internal_energy, mass, h, nbrs, params):
        return _native_passes(position, velocity, internal_energy, mass, h, nbrs, params,
                              physics)

    def fwd(*args):
        return run(*args), args

    def bwd(args, cotangent):
        _, vjp = jax.vjp(lambda *a: calcforce(*a[:6], a[6], reference, ref_search), *args)
        return vjp(cotangent)

    run.defvjp(fwd, bwd)
    return run(position, velocity, internal_energy, mass, h, nbrs, params)
