"""Gradients through a whole trajectory against central finite differences."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsph


@pytest.fixture(scope="module")
def sod_small():
    scene = jaxsph.make_scene("sod", n=90)
    p, search, nbrs = jaxsph.prepare(scene.particles, scene.params, scene.physics,
                                     jaxsph.NeighborSettings(capacity_multiplier=2.0))
    return scene, p, search, nbrs


def _loss_fn(scene, p, search, nbrs, fixed_dt, k=79, checkpoint_every=None):
    rho0 = jnp.where(jnp.arange(p.n) < 80, 1.0, 0.125)

    def loss(alpha, beta, e_k, gamma):
        params = jaxsph.Params(alpha, beta, gamma)
        q = jaxsph.Particles(p.position, p.velocity, p.internal_energy.at[k].set(e_k), p.mass,
                             p.smoothing_length)
        final, nb = jaxsph.simulate(q, params, scene.physics, search, nbrs, 40,
                                    fixed_dt=fixed_dt, checkpoint_every=checkpoint_every)
        kinetic = jnp.sum(final.particles.mass * final.particles.velocity[:, 0] ** 2)
        return kinetic + 1e-3 * jnp.sum((final.derivs.density - rho0) ** 2)

    return loss, (jnp.asarray(1.0), jnp.asarray(2.0), p.internal_energy[k], scene.params.gamma)


@pytest.mark.slow
@pytest.mark.parametrize("fixed_dt", [2e-4, None], ids=["fixed-dt", "courant-dt"])
def test_trajectory_gradient_matches_finite_differences(sod_small, fixed_dt):
    """d loss / d (alpha, beta, e_79, gamma) through 40 steps, relative 1e-5.

    With the Courant step the state component is left out: dt is a min over particles,
    and on the uniform left state many particles tie for it, so perturbing one particle's
    e breaks the tie and the loss has a genuine kink there (one-sided derivatives differ).
    alpha and beta move all tied particles together, so the min stays smooth in them.
    """
    loss, args = _loss_fn(*sod_small, fixed_dt=fixed_dt)
    grads = jax.jit(jax.grad(loss, argnums=(0, 1, 2, 3)))(*args)
    f = jax.jit(loss)
    scene, p, search, nbrs = sod_small
    final, nb = jaxsph.simulate(p, scene.params, scene.physics, search, nbrs, 40,
                                fixed_dt=fixed_dt)
    assert jaxsph.simulation_status(final, nb, search, scene.physics) == 0
    names = ("alpha", "beta", "e[79]", "gamma")
    for i, name in enumerate(names):
        if fixed_dt is None and name == "e[79]":
            continue
        eps = 1e-4 * abs(float(args[i]))
        up = list(args)
        down = list(args)
        up[i] = args[i] + eps
        down[i] = args[i] - eps
        fd = (float(f(*up)) - float(f(*down))) / (2 * eps)
        g = float(grads[i])
        assert np.isfinite(g) and abs(g) > 0, name
        assert abs(g - fd) <= 1e-5 * abs(fd), f"{name}: autodiff {g:.10e} vs FD {fd:.10e}"


@pytest.mark.slow
def test_checkpointed_gradient_equals_plain_gradient(sod_small):
    loss, args = _loss_fn(*sod_small, fixed_dt=2e-4)
    loss_ck, _ = _loss_fn(*sod_small, fixed_dt=2e-4, checkpoint_every=8)
    g = jax.jit(jax.grad(loss, argnums=(0, 1, 2, 3)))(*args)
    g_ck = jax.jit(jax.grad(loss_ck, argnums=(0, 1, 2, 3)))(*args)
    np.testing.assert_allclose(np.asarray(g_ck), np.asarray(g), rtol=1e-12)


@pytest.mark.slow
def test_nested_checkpoints_give_the_plain_gradient(sod_small):
    loss, args = _loss_fn(*sod_small, fixed_dt=2e-4)
    g = jax.jit(jax.grad(loss, argnums=(0, 1, 2, 3)))(*args)
    # nested: chunks of 12 steps made of checkpointed chunks of 4, each step checkpointed
    loss_nest, _ = _loss_fn(*sod_small, fixed_dt=2e-4, checkpoint_every=(12, 4, 1))
    g_nest = jax.jit(jax.grad(loss_nest, argnums=(0, 1, 2, 3)))(*args)
    np.testing.assert_allclose(np.asarray(g_nest), np.asarray(g), rtol=1e-12)
    with pytest.raises(ValueError, match="outermost first"):
        jax.grad(_loss_fn(*sod_small, fixed_dt=2e-4, checkpoint_every=(4, 12))[0])(*args)


@pytest.mark.slow
def test_implicit_h_adjoint_equals_the_unrolled_one(sod_small, monkeypatch):
    """The implicit-function derivative of the h solve against the Newton steps
    differentiated one by one: equal to the solve's convergence (float64)."""
    import jaxsph.physics.density as density

    loss, args = _loss_fn(*sod_small, fixed_dt=2e-4)
    g_implicit = jax.jit(jax.grad(loss, argnums=(0, 1, 2, 3)))(*args)
    monkeypatch.setattr(density, "IMPLICIT", False)
    loss_u, _ = _loss_fn(*sod_small, fixed_dt=2e-4)
    g_unrolled = jax.jit(jax.grad(loss_u, argnums=(0, 1, 2, 3)))(*args)
    np.testing.assert_allclose(np.asarray(g_implicit), np.asarray(g_unrolled), rtol=1e-8)


def test_simulate_is_vmappable_over_params(sod_small):
    """An ensemble over alpha in one vmapped call equals the runs one by one."""
    scene, p, search, nbrs = sod_small

    def final_kinetic(alpha):
        params = jaxsph.Params(alpha, scene.params.beta, scene.params.gamma)
        final, _ = jaxsph.simulate(p, params, scene.physics, search, nbrs, 10, fixed_dt=2e-4)
        return jnp.sum(final.particles.mass * final.particles.velocity[:, 0] ** 2)

    alphas = jnp.asarray([0.5, 1.0, 1.5])
    batched = jax.jit(jax.vmap(final_kinetic))(alphas)
    single = jnp.stack([jax.jit(final_kinetic)(a) for a in alphas])
    np.testing.assert_allclose(np.asarray(batched), np.asarray(single), rtol=1e-12)
    assert len(set(np.asarray(batched).tolist())) == 3
