"""The driver's bootstrap is the chunk's own step of length zero from a blank state
(``integrate.blank_state``, ``make_chunk(boot=...)``): no program of its own, the same
state as :func:`jaxsph.integrate.bootstrap`, bit for bit."""

from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import converging_flow

import jaxsph
from jaxsph import programs
from jaxsph.integrate import NEIGHBOR_OVERFLOW, blank_state, bootstrap, compile_chunk


def _flow(switch=None, precision="f64"):
    """:func:`converging_flow` (12^2) with the switch, prepared: cd10's alpha jumps above
    its floor in the first evaluation."""
    p, physics = converging_flow(12, viscosity_switch=switch, precision=precision)
    params = jaxsph.Params.create()
    p, search, nbrs = jaxsph.prepare(p, params, physics)
    return p, params.astype(physics.dtype), physics, search, nbrs


@pytest.mark.parametrize("switch", [None, "balsara", "mm97", "mm97_balsara", "cd10"])
@pytest.mark.parametrize("precision", ["f64", "f32"])
def test_the_blank_state_has_the_bootstraps_leaves(switch, precision):
    """Shapes, dtypes and weak types: the chunk compiled for the blank state must take the
    states it returns (a mismatch would compile it again, or fail to run)."""
    p, params, physics, search, nbrs = _flow(switch, precision)
    want = jax.eval_shape(lambda p, nb, q: bootstrap(p, nb, q, physics, search), p, nbrs,
                          params)
    got = jax.eval_shape(lambda p, q: blank_state(p, q, physics), p, params)
    assert jax.tree.structure(got) == jax.tree.structure(want)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        assert (a.shape, a.dtype, a.weak_type) == (b.shape, b.dtype, b.weak_type)


@pytest.mark.parametrize("switch", [None, "mm97", "cd10"])
@pytest.mark.parametrize("dispatch", [False, pytest.param(True, marks=pytest.mark.slow)])
def test_a_booting_chunk_gives_the_bootstrap_bit_for_bit(switch, dispatch):
    p, params, physics, search, nbrs = _flow(switch)
    want = bootstrap(p, nbrs, params, physics, search)
    if switch == "cd10":  # the first evaluation raised alpha above its floor somewhere
        assert float(jnp.max(want.particles.alpha)) > float(params.alpha_min)
    blank = blank_state(p, params, physics)
    zero = jnp.asarray(0.0)
    chunk = compile_chunk(physics, search, 5, blank, nbrs, params, zero, zero,
                          dispatch=dispatch, boot=True)
    state, nb, status, *_ = chunk(blank, nbrs, params, zero, zero, boot=True)
    assert int(status) == 0
    assert int(state.step) == 0 and float(state.time) == 0.0
    for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(want), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # The same program then steps as the chunk compiled without the flag does.
    t_end, dt_min = jnp.asarray(1.0), jnp.asarray(1e-12)
    plain = compile_chunk(physics, search, 5, want, nbrs, params, t_end, dt_min,
                          dispatch=dispatch)
    a = chunk(state, nb, params, t_end, dt_min)
    b = plain(want, nbrs, params, t_end, dt_min)
    assert int(a[0].step) == int(b[0].step) > 0 and int(a[2]) == int(b[2])
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_the_driver_grows_a_list_that_the_first_evaluation_overflows(monkeypatch):
    """The list prepare returns, its compacted pair block cut short, overflows in the
    first force evaluation: the driver grows it and bootstraps again, so the first frame
    is the full list's (its density would miss pairs otherwise) and the run ends as one
    with the block sized right."""
    import jaxsph.driver as driver

    p, params, physics, search, nbrs = _flow()
    settings = jaxsph.NeighborSettings(compact="on")
    real = driver.prepare

    def short(*args, **kwargs):
        parts, s, nb = real(*args, **kwargs)
        return parts, replace(s, compact=s.compact // 2), nb

    good = jaxsph.run_particles(p, params, physics, 0.05, chunk_steps=10, neighbor=settings)
    monkeypatch.setattr(driver, "prepare", short)
    grown = jaxsph.run_particles(p, params, physics, 0.05, chunk_steps=10, neighbor=settings)
    assert good.search.compact > 0
    # one more re-allocation than the run that started right: the bootstrap's own
    assert grown.stats.reallocations == good.stats.reallocations + 1
    assert grown.stats.recovered_at == good.stats.recovered_at  # the chunks' as there
    assert grown.search.compact > good.search.compact // 2
    np.testing.assert_allclose(grown.frames[0]["density"], good.frames[0]["density"],
                               rtol=1e-12)
    assert int(grown.final.step) == int(good.final.step)
    np.testing.assert_allclose(np.asarray(grown.final.particles.position),
                               np.asarray(good.final.particles.position), rtol=1e-12)


def test_a_first_evaluation_that_always_overflows_stops_with_the_cause(monkeypatch):
    import jaxsph.driver as driver
    import jaxsph.integrate as integrate

    p, params, physics, search, nbrs = _flow()
    real = integrate.status_of

    def always(state, nbrs, search, physics, dt_min):
        code, particle, detail = real(state, nbrs, search, physics, dt_min)
        return code | NEIGHBOR_OVERFLOW, particle, detail

    monkeypatch.setattr(integrate, "status_of", always)
    monkeypatch.setattr(driver, "allocate", lambda *a, **k: (search, nbrs))
    programs.clear_memory()  # the programs compiled here must not serve later tests
    try:
        with pytest.raises(jaxsph.SimulationError,
                           match="first force evaluation overflowed") as err:
            jaxsph.run_particles(p, params, physics, 0.05, max_retries=2)
    finally:
        programs.clear_memory()
    assert err.value.cause == "neighbors" and err.value.step == 0
    assert int(err.value.last_good.step) == 0


@pytest.mark.parametrize("switch", [None, "mm97", "cd10"])
def test_a_booting_ensemble_chunk_gives_each_members_bootstrap_bit_for_bit(switch):
    """The ensemble's first force evaluation is its chunk's own pass too (no
    ``ensemble_bootstrap`` program): from the batch of blank states (each member's own
    alpha to start from) it gives the vmapped bootstrap's states, and then steps as the
    chunk compiled without the flag does."""
    from jaxsph.batch import batch_lists, ensemble_neighbors, stack
    from jaxsph.integrate import make_ensemble_chunk

    p, physics = converging_flow(12, viscosity_switch=switch)
    slower = jaxsph.Particles(p.position, 0.5 * p.velocity, p.internal_energy, p.mass,
                              p.smoothing_length, p.alpha)
    params = [jaxsph.Params.create(alpha=a, alpha_min=m) for a, m in ((0.5, 0.05), (1.5, 0.2))]
    batch, search, nbrs = batch_lists([p, slower], params, physics,
                                      ensemble_neighbors(physics.dim))
    params_b = stack([q.astype(physics.dtype) for q in params])
    want = jax.vmap(lambda a, b, c: bootstrap(a, b, c, physics, search))(batch, nbrs,
                                                                         params_b)
    blank = blank_state(batch, params_b, physics)
    assert jax.tree.structure(blank) == jax.tree.structure(want)
    for a, b in zip(jax.tree.leaves(blank), jax.tree.leaves(want), strict=True):
        assert (a.shape, a.dtype, a.weak_type) == (b.shape, b.dtype, b.weak_type)
    if switch is not None:  # each member starts from its own params
        start = [float(np.asarray(blank.particles.alpha)[i, 0]) for i in (0, 1)]
        assert start == ([0.05, 0.2] if switch == "cd10" else [0.5, 1.5])
    chunk = jax.jit(make_ensemble_chunk(physics, search, 3))
    zero, zeros, alive = jnp.asarray(0.0), jnp.zeros(2), jnp.ones(2, bool)
    states, nb, status, *_ = chunk(blank, nbrs, params_b, zero, zeros, alive,
                                   jnp.asarray(True))
    assert np.all(np.asarray(status) == 0) and np.all(np.asarray(states.step) == 0)
    for a, b in zip(jax.tree.leaves(states), jax.tree.leaves(want), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    t_end, dt_min = jnp.asarray(1.0), jnp.full(2, 1e-12)
    a = chunk(states, nb, params_b, t_end, dt_min, alive, jnp.asarray(False))
    b = jax.jit(make_ensemble_chunk(physics, search, 3))(want, nbrs, params_b, t_end,
                                                          dt_min, alive)
    assert np.all(np.asarray(a[0].step) > 0)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
