"""Batched ensembles: one program for many members, one rebuild decision for the batch."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsph
from jaxsph.batch import batch_lists, stack
from jaxsph.scenes.base import make_scene


def test_simulate_ensemble_equals_the_members_run_one_by_one():
    """Members that differ in alpha, beta and their initial states (two Riemann problems)
    give, batched, the states of their single runs to 1e-12; the lists are shared and
    rebuilt far less often than every step."""
    steps = 60
    scenes = [make_scene("sod", n=100), make_scene("sod", n=100, p_left=0.8, v_right=-0.2)]
    members = [(scenes[k % 2].particles,
                jaxsph.Params.create(alpha=a, beta=2 * a, gamma=1.4))
               for k, a in enumerate([0.3, 1.0, 1.7, 2.2])]
    physics = scenes[0].physics
    batch, search, nbrs = batch_lists([m[0] for m in members], [m[1] for m in members],
                                      physics)
    params = stack([m[1] for m in members])
    ens = jax.jit(lambda p, q, nb: jaxsph.simulate_ensemble(p, q, physics, search, nb, steps,
                                                            fixed_dt=5e-4))
    state, nb_out = ens(batch, params, nbrs)
    assert np.all(np.asarray(nb_out.overflow) == 0)
    builds = np.asarray(nb_out.builds) - np.asarray(nbrs.builds)
    assert np.all(builds == builds[0]) and 0 < builds[0] < steps // 2, builds
    single = jax.jit(lambda p, q, nb: jaxsph.simulate(p, q, physics, search, nb, steps,
                                                      fixed_dt=5e-4))
    for i in range(len(members)):
        one = jax.tree.map(lambda x, i=i: x[i], (batch, params, nbrs))
        s, nb1 = single(*one)
        assert int(nb1.overflow) == 0
        for field in ("position", "velocity", "internal_energy", "smoothing_length"):
            a = np.asarray(getattr(state.particles, field)[i])
            b = np.asarray(getattr(s.particles, field))
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-12 * max(1.0, np.abs(b).max()),
                                       err_msg=f"member {i} {field}")
    # The members did differ.
    v = np.asarray(state.particles.velocity)
    assert np.max(np.abs(v[0] - v[2])) > 1e-3 and np.max(np.abs(v[0] - v[1])) > 1e-2


def test_batch_lists_rejects_members_of_different_sizes():
    a, b = make_scene("sod", n=100), make_scene("sod", n=120)
    with pytest.raises(ValueError, match=r"one particle count, got \[200, 240\]"):
        batch_lists([a.particles, b.particles], [a.params, b.params], a.physics)
    with pytest.raises(ValueError, match="2 members' particles but 1 members' params"):
        batch_lists([a.particles, a.particles], [a.params], a.physics)


@pytest.mark.slow
def test_ensemble_gradient_is_per_member():
    """d(loss_i)/d(alpha_i) of the batched run equals the single run's gradient."""
    scene = make_scene("sod", n=100)
    physics = scene.physics
    alphas = [0.5, 1.5]
    params = [jaxsph.Params.create(alpha=a, beta=1.0, gamma=1.4) for a in alphas]
    batch, search, nbrs = batch_lists([scene.particles] * 2, params, physics)
    q = stack(params)

    def loss_b(q):
        s, _ = jaxsph.simulate_ensemble(batch, q, physics, search, nbrs, 30, fixed_dt=5e-4)
        return jnp.sum(s.particles.internal_energy ** 2)

    g = jax.jit(jax.grad(loss_b))(q)
    for i in range(2):
        one_p, one_nb = jax.tree.map(lambda x, i=i: x[i], (batch, nbrs))

        def loss_1(qq, one_p=one_p, one_nb=one_nb):
            s, _ = jaxsph.simulate(one_p, qq, physics, search, one_nb, 30, fixed_dt=5e-4)
            return jnp.sum(s.particles.internal_energy ** 2)

        g1 = jax.jit(jax.grad(loss_1))(params[i])
        assert float(g.alpha[i]) == pytest.approx(float(g1.alpha), rel=1e-9)
        assert float(g1.alpha) != 0.0
