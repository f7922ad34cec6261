"""A neighbour overflow forced mid-run is recovered, with the result of a large list."""

from dataclasses import replace

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import converging_flow

import jaxsph
from jaxsph.integrate import NEIGHBOR_OVERFLOW


def _converging_flow(n=16):
    return converging_flow(n)


def _assert_same_final(a, b):
    """The two runs' final particles agree to 1e-12."""
    for field in ("position", "velocity", "internal_energy", "smoothing_length"):
        x = np.asarray(getattr(b.final.particles, field))
        np.testing.assert_allclose(np.asarray(getattr(a.final.particles, field)), x,
                                   rtol=1e-12, atol=1e-12 * np.max(np.abs(x)), err_msg=field)


def test_forced_overflow_is_recovered_and_matches_a_large_list():
    p, physics = _converging_flow()
    params = jaxsph.Params.create()
    tight = jaxsph.run_particles(p, params, physics, 0.12, chunk_steps=10,
                                 neighbor=jaxsph.NeighborSettings(capacity_multiplier=1.0))
    roomy = jaxsph.run_particles(p, params, physics, 0.12, chunk_steps=10,
                                 neighbor=jaxsph.NeighborSettings(capacity_multiplier=3.0))
    assert roomy.stats.reallocations == 0
    assert tight.stats.reallocations >= 1
    overflow_steps = [s for s, code, _ in tight.stats.recovered_at if code & NEIGHBOR_OVERFLOW]
    final_step = int(tight.final.step)
    assert all(0 < s <= final_step for s in overflow_steps)
    assert any(0 < s < final_step for s in overflow_steps)  # at least one mid-run
    _, _, first = jaxsph.prepare(p, params, physics,
                                 jaxsph.NeighborSettings(capacity_multiplier=1.0))
    assert tight.stats.list_info["slots"] > first.idx.shape[1]  # the list grew
    # Builds are counted over the run: the lists a re-allocation replaced count too.
    assert roomy.stats.list_builds == int(roomy.nbrs.builds) > 1
    assert tight.stats.list_builds >= int(tight.nbrs.builds) + tight.stats.reallocations
    assert int(tight.final.step) == int(roomy.final.step)
    _assert_same_final(tight, roomy)
    # The flow really compressed: the densest particle gained neighbours.
    assert float(jnp.max(tight.final.derivs.density)) > 1.3


def test_a_chunk_observes_its_final_state_as_observe_does():
    """The fields a chunk hands out for saving (from its zero-length pass) are those of
    :func:`observe` at the returned state, and that pass leaves the state and the list
    untouched (the list's h_last too: the rate h grows at, which the next step's update
    reads)."""
    import jax

    from jaxsph.integrate import bootstrap, make_chunk, make_step, observe

    p, physics = _converging_flow()
    params = jaxsph.Params.create()
    p, search, nbrs = jaxsph.prepare(p, params, physics,
                                     jaxsph.NeighborSettings(capacity_multiplier=3.0))
    state = bootstrap(p, nbrs, params, physics, search)
    t_end, dt_min = jnp.asarray(1.0), jnp.asarray(1e-12)
    out = jax.jit(make_chunk(physics, search, 6))(state, nbrs, params, t_end, dt_min)
    final, nb, status, _, _, _, (fields, bits) = out
    assert int(status) == 0 and int(bits) == 0 and int(final.step) == 6
    ref, ref_bits = observe(final, nb, params, physics, search)
    assert int(ref_bits) == 0
    for key, value in ref.items():
        np.testing.assert_allclose(np.asarray(fields[key]), np.asarray(value), rtol=1e-12,
                                   err_msg=key)
    # The same six steps one at a time: the extra pass changed nothing.
    step = jax.jit(make_step(physics, search))
    s, b = state, nbrs
    for _ in range(6):
        s, b = step(s, b, params, t_end)
    np.testing.assert_array_equal(np.asarray(s.particles.position),
                                  np.asarray(final.particles.position))
    np.testing.assert_array_equal(np.asarray(s.derivs.accel), np.asarray(final.derivs.accel))
    assert int(nb.builds) == int(b.builds)
    assert not np.array_equal(np.asarray(b.h_last), np.asarray(final.particles.smoothing_length))
    for name in ("idx", "counts", "position", "h", "margin", "h_last", "overflow"):
        np.testing.assert_array_equal(np.asarray(getattr(nb, name)),
                                      np.asarray(getattr(b, name)), err_msg=name)


def test_the_dispatched_step_updates_its_list_in_place():
    """The step the host dispatches (the driver's form for large lists) holds no copy of
    the neighbour list: its carry is donated and the list is left out of the freeze, so
    XLA updates it in place (a copy per step was a sixth of the 64^3 box's step). The
    caller's state and list survive the donation: a second call from them gives the same
    results."""
    import re

    import jax

    from jaxsph.integrate import bootstrap, compile_chunk

    scene = jaxsph.make_scene("uniform", dim=3, n=10, velocity_noise=0.1)
    p, search, nbrs = jaxsph.prepare(scene.particles, scene.params, scene.physics)
    state = bootstrap(p, nbrs, scene.params, scene.physics, search)
    t_end, dt_min = jnp.asarray(1.0), jnp.asarray(0.0)
    chunk = compile_chunk(scene.physics, search, 3, state, nbrs, scene.params, t_end,
                          dt_min, dispatch=True)
    shape = re.escape("s32[{},{}]".format(*nbrs.idx.shape))
    hlo = chunk.body.as_text()
    assert re.search(rf"= {shape}\S* (fusion|custom-call)\(", hlo)  # the list is in it
    copies = [line for line in hlo.splitlines() if re.search(rf"= {shape}\S* copy\(", line)]
    assert copies == []
    first = chunk(state, nbrs, scene.params, t_end, dt_min)
    assert int(first[2]) == 0 and int(first[0].step) == 3
    again = chunk(state, nbrs, scene.params, t_end, dt_min)
    for a, b in zip(jax.tree.leaves(first[:2]), jax.tree.leaves(again[:2]), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.slow
def test_a_full_compacted_block_is_recovered_and_matches_the_list_blocks(monkeypatch):
    """With the physics on compacted pairs sized short (the host's count of them cut to
    60 %), the block fills in the device's initial h solve and is re-sized there; with the
    host's solve it fills at the bootstrap and the driver grows it. Either way the run ends
    as one on the list's own blocks does; a block too small mid-run stops its chunk with
    COMPACT_FULL, which the driver treats as any list overflow."""
    import jax

    import jaxsph.neighbors as neighbors
    from jaxsph.integrate import bootstrap, make_chunk
    from jaxsph.pairs import COMPACT_FULL, compact_block
    from jaxsph.physics import host_h

    count = neighbors._host_compact_count
    monkeypatch.setattr(neighbors, "_host_compact_count",
                        lambda *args: int(0.6 * count(*args)))
    p, physics = _converging_flow()
    params = jaxsph.Params.create()
    settings = jaxsph.NeighborSettings(compact="on")
    short = neighbors.round_capacity(0.6 * 1.25 * 16 * 16 * 20)
    p_host, s_host, _ = jaxsph.prepare(p, params, physics, settings)
    assert s_host.compact == short  # the host's solve uses no block: it stays short
    bound = host_h.HOST_PAIRS
    monkeypatch.setattr(host_h, "HOST_PAIRS", 0)  # the device's solve
    p1, first, nbrs = jaxsph.prepare(p, params, physics, settings)
    assert first.compact >= 1.2 * short
    monkeypatch.setattr(host_h, "HOST_PAIRS", bound)
    tight = jaxsph.run_particles(p, params, physics, 0.12, chunk_steps=10, neighbor=settings)
    assert tight.stats.reallocations >= 1 and tight.search.compact >= 1.2 * short
    plain = jaxsph.run_particles(p, params, physics, 0.12, chunk_steps=10,
                                 neighbor=jaxsph.NeighborSettings(compact="off"))
    assert plain.search.compact == 0 and tight.search.compact > 0
    assert int(tight.final.step) == int(plain.final.step)
    _assert_same_final(tight, plain)
    # Mid-run: the state after a few steps, then a block one pair short of its pairs.
    state = bootstrap(p1, nbrs, params, physics, first)
    t_end, dt_min = jnp.asarray(1.0), jnp.asarray(1e-12)
    state, nb, status, *_ = jax.jit(make_chunk(physics, first, 5))(state, nbrs, params,
                                                                   t_end, dt_min)
    assert int(status) == 0
    blk, bits = compact_block(state.particles.position, nb, first)
    assert int(bits) == 0
    short = replace(first, compact=int(np.sum(np.asarray(blk.mask))) - 1)
    out = jax.jit(make_chunk(physics, short, 5))(state, nb, params, t_end, dt_min)
    assert int(out[2]) & NEIGHBOR_OVERFLOW and int(out[5]) & COMPACT_FULL
    assert int(out[0].step) == int(state.step)  # frozen at the step that raised it


def test_steps_dispatched_from_the_host_give_the_loops_results(monkeypatch):
    """A chunk run as one compiled step called from the host (the driver's form for large
    lists) returns what the compiled loop returns: the same state, list and flags, the
    freeze at the first step that overflows its list included; and a driver run in that
    form, through its re-allocations, ends where the loop's does."""
    import jax

    import jaxsph.integrate as integrate
    from jaxsph.integrate import bootstrap, compile_chunk

    p, physics = _converging_flow()
    params = jaxsph.Params.create()
    p1, search, nbrs = jaxsph.prepare(p, params, physics,
                                      jaxsph.NeighborSettings(capacity_multiplier=1.0))
    state = bootstrap(p1, nbrs, params, physics, search)
    t_end, dt_min = jnp.asarray(1.0), jnp.asarray(1e-12)
    outs = [compile_chunk(physics, search, 40, state, nbrs, params, t_end, dt_min,
                          dispatch=d)(state, nbrs, params, t_end, dt_min)
            for d in (False, True)]
    loop, host = outs
    assert int(loop[2]) & NEIGHBOR_OVERFLOW  # the tight list overflowed within the chunk
    assert 0 < int(loop[3]) < 40 and int(loop[0].step) == int(loop[3]) - 1
    for a, b in zip(jax.tree.leaves(loop), jax.tree.leaves(host), strict=True):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-13, atol=1e-300)
    assert not integrate.dispatch_steps(search, p.n)  # this list is small: a loop
    runs = []
    for slots in (integrate.DISPATCH_SLOTS, 0):
        monkeypatch.setattr(integrate, "DISPATCH_SLOTS", slots)
        runs.append(jaxsph.run_particles(p, params, physics, 0.12, chunk_steps=10,
                                         neighbor=jaxsph.NeighborSettings(
                                             capacity_multiplier=1.0, compact="off")))
    assert integrate.dispatch_steps(runs[1].search, p.n)  # the host dispatched its steps
    assert runs[1].stats.reallocations == runs[0].stats.reallocations >= 1
    assert int(runs[1].final.step) == int(runs[0].final.step)
    assert runs[1].stats.list_builds == runs[0].stats.list_builds
    _assert_same_final(runs[1], runs[0])
