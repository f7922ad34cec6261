"""The integral-approach gradient (``Physics.gradient == "iad"``): exact for linear fields,
the force of its formula (numpy, with the mirror ghosts written out), conservative, and the
sound wave it makes converge, on a lattice that it keeps stable at h = 1.4 dx."""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import total_energy, total_momentum

import jaxsph
from jaxsph.kernels import get_kernel
from jaxsph.metrics import observed_order
from jaxsph.neighbors import allocate
from jaxsph.pairs import make_pairs
from jaxsph.physics.density import compute_density
from jaxsph.physics.forces import calcforce, iad_matrix
from jaxsph.scenes.base import make_scene
from jaxsph.state import Params, Physics


def _cloud(dim, n_side, boundary, seed, box=None):
    """A jittered lattice (30 % of the spacing) with h that solves its density relation."""
    rng = np.random.default_rng(seed)
    box = np.array(box or [1.0, 0.8, 0.9][:dim])
    counts = [max(4, int(round(n_side * b))) for b in box]
    axes = [(np.arange(c) + 0.5) * b / c for c, b in zip(counts, box, strict=True)]
    pos = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, dim)
    dx = box[0] / counts[0]
    pos = pos + rng.uniform(-0.3, 0.3, pos.shape) * dx
    pos = np.clip(pos, 1e-3 * dx, box - 1e-3 * dx)
    physics = Physics(dim=dim, box=tuple(box), boundary=boundary, gradient="iad",
                      viscosity=None)
    n = pos.shape[0]
    mass = jnp.asarray(rng.uniform(0.8, 1.2, n) * np.prod(box) / n)
    h = jnp.full(n, 1.2 * dx)
    x = jnp.asarray(pos)
    for _ in range(2):  # solve h, then size the list for it
        search, nbrs = allocate(physics, x, h)
        h = compute_density(make_pairs(x, nbrs, search)[0], mass, h, physics).smoothing_length
    search, nbrs = allocate(physics, x, h)
    return physics, x, mass, h, search, nbrs, rng


@pytest.mark.parametrize("dim,boundary", [
    (2, "open"), pytest.param(2, (("wall", "open"), "periodic"), marks=pytest.mark.slow),
    pytest.param(3, "open", marks=pytest.mark.slow)])
def test_iad_gradient_of_a_linear_field_is_exact_on_a_disordered_cloud(dim, boundary):
    """sum_b V_b (f_b - f_a) G_a is grad f to round-off for a linear f at every particle,
    at the open edges and beside a wall too; the kernel gradient is off by percents."""
    physics, x, mass, h, search, nbrs, rng = _cloud(dim, 10, boundary, 1 + dim)
    blocks, bits = make_pairs(x, nbrs, search)
    assert int(bits) == 0
    dens = compute_density(blocks, mass, h, physics)
    rho, h = dens.density, dens.smoothing_length
    c_mat, ok = iad_matrix(blocks, mass, h, rho, physics)
    assert bool(jnp.all(ok))
    kernel = get_kernel("m4")
    g = jnp.asarray(rng.normal(size=dim))
    est_iad = jnp.zeros_like(x)
    est_kernel = jnp.zeros_like(x)
    for blk in blocks:
        vb = jnp.where(blk.mask, (mass / rho)[blk.idx], 0.0)
        ha = blk.gather_rows(h)[:, None]
        # f_b - f_a for f = g . x (for a ghost, at its image)
        df = -jnp.sum(blk.dr * g[None, None, :], axis=-1)
        w = kernel.w(blk.r, ha, dim)
        g_iad = -jnp.einsum("rij,rkj->rki", blk.gather_rows(c_mat), blk.dr) * w[..., None]
        g_ker = blk.dr * kernel.dw_dr_over_r(blk.r, ha, dim)[..., None]
        est_iad = blk.scatter(est_iad, jnp.sum((vb * df)[..., None] * g_iad, axis=1))
        est_kernel = blk.scatter(est_kernel, jnp.sum((vb * df)[..., None] * g_ker, axis=1))
    np.testing.assert_allclose(np.asarray(est_iad), np.broadcast_to(np.asarray(g), x.shape),
                               atol=1e-11 * float(jnp.max(jnp.abs(g))))
    assert float(jnp.max(jnp.abs(est_kernel - g[None, :]))) > 1e-2 * float(jnp.max(jnp.abs(g)))


def _numpy_iad_derivatives(pos, vel, e, mass, h, box, gamma):
    """dv/dt and de/dt of the IAD formulas, written out: walls at x = 0 and x = box[0] with
    every particle's two mirror images (x reflected, v_x reversed), periodic along y."""
    n, dim = pos.shape
    kern = get_kernel("m4")
    w = lambda r, hh: np.asarray(kern.w(jnp.asarray(r), jnp.asarray(hh), dim))  # noqa: E731
    flip = np.array([-1.0, 1.0])
    src = np.concatenate([np.arange(n)] * 3)
    xs = np.concatenate([pos, pos * flip, (pos * flip) + [2 * box[0], 0.0]])
    vs = np.concatenate([vel, vel * flip, vel * flip])
    sign = np.concatenate([np.ones((n, dim)), np.tile(flip, (2 * n, 1))])
    d = pos[:, None, :] - xs[None, :, :]  # r_a - r_b over all images
    d[..., 1] -= box[1] * np.round(d[..., 1] / box[1])
    r = np.sqrt((d**2).sum(-1))
    self_pair = (np.arange(3 * n)[None, :] == np.arange(n)[:, None])
    wa = np.where(self_pair, 0.0, w(r, h[:, None]))
    rho = mass * w(np.zeros(n), h) + (mass[src][None, :] * wa).sum(1)
    p = (gamma - 1.0) * rho * e
    tau = np.einsum("ab,abi,abj->aij", (mass / rho)[src][None, :] * wa, d, d)
    c_mat = np.linalg.inv(tau)
    c_img = c_mat[src] * sign[:, :, None] * sign[:, None, :]  # an image's matrix, reflected
    wb = np.where(self_pair, 0.0, w(r, h[src][None, :]))
    g_a = -np.einsum("aij,abj->abi", c_mat, d) * wa[..., None]
    g_b = -np.einsum("bij,abj->abi", c_img, d) * wb[..., None]
    pa = p / rho**2
    mb = mass[src][None, :, None]
    accel = -(mb * (pa[:, None, None] * g_a + pa[src][None, :, None] * g_b)).sum(1)
    v_ab = vel[:, None, :] - vs[None, :, :]
    dedt = pa * (mass[src][None, :] * (v_ab * g_a).sum(-1)).sum(1)
    return accel, dedt, rho


@pytest.mark.slow
def test_iad_forces_are_those_of_the_formula_with_the_ghosts_written_out():
    box = (1.0, 0.8)
    physics, x, mass, h, search, nbrs, rng = _cloud(2, 12, (("wall", "wall"), "periodic"), 7,
                                                    box=list(box))
    n = x.shape[0]
    v = jnp.asarray(rng.normal(0, 0.3, (n, 2)))
    e = jnp.asarray(rng.uniform(1.0, 2.0, n))
    params = Params.create(gamma=1.4)
    d = jax.jit(calcforce, static_argnums=(7, 8))(x, v, e, mass, h, nbrs, params, physics,
                                                  search)
    assert int(d.overflow) == 0
    h_solved = np.asarray(d.smoothing_length)
    accel, dedt, rho = _numpy_iad_derivatives(np.asarray(x), np.asarray(v), np.asarray(e),
                                              np.asarray(mass), h_solved, box, 1.4)
    np.testing.assert_allclose(np.asarray(d.density), rho, rtol=1e-12)
    scale = np.max(np.abs(accel))
    np.testing.assert_allclose(np.asarray(d.accel), accel, atol=1e-10 * scale)
    np.testing.assert_allclose(np.asarray(d.dedt), dedt, atol=1e-10 * np.max(np.abs(dedt)))
    # The kernel gradient gives other forces here (the comparison can tell them apart).
    plain = jax.jit(calcforce, static_argnums=(7, 8))(
        x, v, e, mass, h, nbrs, params, physics.replace(gradient="kernel"), search)
    assert np.max(np.abs(np.asarray(plain.accel) - accel)) > 1e-3 * scale

    # Differentiable through the matrix inverse: d/d(gamma) against a central difference.
    def loss(gamma, x):
        out = calcforce(x, v, e, mass, h, nbrs, Params.create(gamma=gamma), physics, search)
        return jnp.sum(out.accel ** 2) + jnp.sum(out.dedt)

    g_gamma, g_x = jax.jit(jax.grad(loss, argnums=(0, 1)))(1.4, x)
    eps = 1e-6
    fd = (loss(1.4 + eps, x) - loss(1.4 - eps, x)) / (2 * eps)
    assert float(g_gamma) == pytest.approx(float(fd), rel=1e-6)
    assert bool(jnp.all(jnp.isfinite(g_x)))


def test_iad_conserves_momentum_to_round_off_and_energy_at_second_order_in_dt():
    def run(dt):
        return jaxsph.run("uniform", dim=2, n=16, t_end=0.05, velocity_noise=0.3, seed=3,
                          chunk_steps=25, gradient="iad", fixed_dt=dt)

    errors = []
    for dt in (2e-3, 1e-3):
        res = run(dt)
        frames = res.frames
        scale = max(np.sum(f["mass"] * np.linalg.norm(f["velocity"], axis=1)) for f in frames)
        p0 = total_momentum(frames[0])
        assert max(np.linalg.norm(total_momentum(f) - p0) for f in frames) / scale < 1e-12
        e0 = total_energy(frames[0])
        errors.append(max(abs(total_energy(f) - e0) / e0 for f in frames))
    assert errors[0] > 0 and errors[1] < errors[0] / 3.0, errors


@pytest.mark.slow
def test_sound_wave_2d_and_3d_converge_at_second_order_with_iad():
    """The scene's multi-D defaults (M6, IAD, h = 1.4 dx): orders 1.88 (2-D) and 1.88 (3-D)
    from 16 to 32 measured, where the kernel gradient's fixed lattice error holds them to
    about 1.2 over 16-128; the errors stay small fractions of the amplitude."""
    for dim in (2, 3):
        ns, errs = [16, 32], []
        for n in ns:
            res = jaxsph.run("sound_wave", dim=dim, n=n)
            assert res.summary["physics"]["gradient"] == "iad"
            errs.append(res.summary["metrics"]["l1_v"])
        order = observed_order(ns, errs)
        assert order > 1.75, (dim, errs, order)
        assert res.summary["metrics"]["l1_v_relative"] < 0.04
        assert np.max(np.abs(res.frames[-1]["velocity"][:, 1:])) < 1e-3 * 1e-4


@pytest.mark.slow
@pytest.mark.parametrize("eta,grows", [(1.4, False), (1.2, True)])
def test_iad_lattice_is_stable_at_1_4_dx_and_not_at_1_2(eta, grows):
    """A 2-D wave with a transverse jitter of 1e-9 dx, for 10 periods at 64 per wavelength:
    at h = 1.4 dx the jitter only oscillates; at 1.2 dx the lattice's shortest transverse mode
    grows (linear rate about 0.06 c / dx, so by about e^39 here) and the wave is lost."""
    scene = make_scene("sound_wave", dim=2, n=64, eta_h=eta, periods=10.0)
    p = scene.particles
    rng = np.random.default_rng(0)
    jitter = np.zeros(p.position.shape)
    jitter[:, 1] = rng.uniform(-1e-9, 1e-9, p.position.shape[0]) / 64
    pos = jnp.asarray(np.mod(np.asarray(p.position) + jitter, np.asarray(scene.physics.box)))
    scene = dataclasses.replace(scene, particles=eqx.tree_at(lambda q: q.position, p, pos))
    try:
        res = jaxsph.run(scene, save_frames=True)
    except jaxsph.SimulationError:
        assert grows
        return
    vy = [float(np.max(np.abs(f["velocity"][:, 1]))) for f in res.frames]
    rel = res.summary["metrics"]["l1_v_relative"]
    # The jitter oscillates at about c pi / dx (v_y ~ 1e-9 dx x 200 ~ 3e-9); growth is
    # measured from the first saved frame after the start to the last.
    growth = vy[-1] / vy[1]
    if grows:
        assert growth > 1e4 and rel > 1.0, (vy, rel)
    else:
        assert growth < 10 and vy[-1] < 1e-8 and rel < 0.1, (vy, rel)
