"""The fused pair reductions (``pairs.slot_reduce``) and CALCFORCE's single trace.

``slot_reduce`` sums (and maximises) every per-slot term of a pass in one variadic
reduction so that XLA fuses the pair computation into it. It must give what one
``jnp.sum`` / ``jnp.max`` per term gives, with the same derivatives, under vmap too.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsph
from jaxsph.pairs import slot_reduce


@pytest.fixture
def terms():
    rng = np.random.default_rng(7)
    a, b, c = (jnp.asarray(rng.normal(size=(37, 23))) for _ in range(3))
    return a, b, c


def test_slot_reduce_equals_one_sum_and_max_per_term(terms):
    a, b, c = terms
    s_a, s_b, m_c = slot_reduce((a, b), (c,))
    np.testing.assert_allclose(np.asarray(s_a), np.sum(np.asarray(a), axis=1), rtol=1e-13,
                               atol=1e-14)
    np.testing.assert_allclose(np.asarray(s_b), np.sum(np.asarray(b), axis=1), rtol=1e-13,
                               atol=1e-14)
    np.testing.assert_array_equal(np.asarray(m_c), np.max(np.asarray(c), axis=1))
    (only,) = slot_reduce((a,))
    np.testing.assert_allclose(np.asarray(only), np.sum(np.asarray(a), axis=1), rtol=1e-13,
                               atol=1e-14)
    # An empty row: the sums' zero, the maxima's -inf.
    s0, m0 = slot_reduce((a[:, :0],), (c[:, :0],))
    assert np.all(np.asarray(s0) == 0.0) and np.all(np.isneginf(np.asarray(m0)))


def test_slot_reduce_differentiates_as_the_plain_reductions(terms):
    a, b, c = terms
    w = jnp.linspace(0.5, 1.5, a.shape[0])

    def fused(a, b, c):
        s_a, s_b, m_c = slot_reduce((a * b, jnp.sin(b)), (c * c,))
        return jnp.sum(w * (s_a + 2.0 * s_b + 3.0 * m_c))

    def plain(a, b, c):
        return jnp.sum(w * (jnp.sum(a * b, axis=1) + 2.0 * jnp.sum(jnp.sin(b), axis=1)
                            + 3.0 * jnp.max(c * c, axis=1)))

    g_f = jax.grad(fused, argnums=(0, 1, 2))(a, b, c)
    g_p = jax.grad(plain, argnums=(0, 1, 2))(a, b, c)
    for x, y in zip(g_f, g_p, strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-13, atol=1e-14)
    t = tuple(jnp.ones_like(x) for x in (a, b, c))
    _, jf = jax.jvp(fused, (a, b, c), t)
    _, jp = jax.jvp(plain, (a, b, c), t)
    np.testing.assert_allclose(float(jf), float(jp), rtol=1e-13)
    assert float(jnp.max(jnp.abs(g_f[2]))) > 0  # the max's tangent reaches its argument


def test_slot_reduce_under_vmap(terms):
    a, b, c = terms
    batch = jnp.stack([a, 2.0 * a, -a])
    got = jax.vmap(lambda x: slot_reduce((x,), (x,)))(batch)
    np.testing.assert_allclose(np.asarray(got[0]), np.sum(np.asarray(batch), axis=2),
                               rtol=1e-13, atol=1e-14)
    np.testing.assert_array_equal(np.asarray(got[1]), np.max(np.asarray(batch), axis=2))


def test_a_run_traces_calcforce_once(monkeypatch):
    """The chunk's step (which also takes the bootstrap, as a step of length zero) calls
    one jitted CALCFORCE, so a run traces it once (each trace runs the density pass once)."""
    from jaxsph.physics import forces

    traced = []
    real = forces.compute_density

    def counting(*args, **kwargs):
        traced.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(forces, "compute_density", counting)
    jax.clear_caches()
    res = jaxsph.run("sod", n=60, t_end=0.01)
    assert res.summary["steps"] > 5
    assert len(traced) == 1


def test_slot_reduce_derivative_on_empty_rows(terms):
    a, _, c = terms
    def loss(a, c):
        s, m = slot_reduce((a[:, :0],), (c[:, :0],))
        return jnp.sum(s) + jnp.sum(jnp.where(jnp.isfinite(m), m, 0.0))

    g = jax.grad(loss, argnums=(0, 1))(a, c)
    for x in g:
        assert x.shape == a.shape and np.all(np.asarray(x) == 0.0)
