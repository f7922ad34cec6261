"""Row chunks (``Physics.row_chunk``) change how the passes are scheduled, not what they sum:
every result equals the one with all rows at once (``row_chunk=0``) to round-off, on Sod,
the uniform lattice and 3-D flows (walls with their ghosts, widely varying h, every
optional term), and so do the gradients."""

from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsph
from jaxsph.neighbors import NeighborSettings, allocate
from jaxsph.pairs import RowChunks, make_pairs
from jaxsph.physics.density import compute_density
from jaxsph.physics.forces import calcforce
from jaxsph.state import Params, Physics

FIELDS = ("position", "velocity", "internal_energy", "density", "smoothing_length")


@pytest.fixture(autouse=True)
def _chunks_at_any_size(monkeypatch):
    """These small systems take the chunked path as large lists do (by default only lists
    of at least ``CHUNK_SLOTS`` slots run in chunks)."""
    import jaxsph.pairs

    monkeypatch.setattr(jaxsph.pairs, "CHUNK_SLOTS", 0)


def _close(a, b, what, rtol=1e-12):
    a, b = np.asarray(a), np.asarray(b)
    scale = max(float(np.max(np.abs(b))), 1e-300)
    np.testing.assert_allclose(a, b, rtol=rtol, atol=rtol * scale, err_msg=what)


def _same_runs(chunked, whole, rtol=1e-9):
    """Every frame's fields alike to ``rtol`` of each field's largest value: the sums agree
    to the last bits and a run's hundreds of steps (a shock's steep profile among them) grow
    that to about 1e-11."""
    assert len(chunked.frames) == len(whole.frames)
    for fa, fb in zip(chunked.frames, whole.frames, strict=True):
        assert fa["time"] == pytest.approx(fb["time"], rel=1e-12)
        for k in FIELDS:
            _close(fa[k], fb[k], k, rtol)


def test_sod_in_chunks_equals_all_rows_at_once():
    """Sod at n = 400 in chunks of 64 rows (7 chunks, the last one padded) against all rows
    at once: the first evaluation's derivatives to 1e-13, and every frame's fields to 1e-9
    of their scale after the whole run (hundreds of steps)."""
    kw = {"n": 400, "t_end": 0.06}
    whole = jaxsph.run("sod", row_chunk=0, **kw)
    chunked = jaxsph.run("sod", row_chunk=64, **kw)
    assert chunked.summary["steps"] == whole.summary["steps"] > 100
    _same_runs(chunked, whole)
    scene = jaxsph.make_scene("sod", n=400, row_chunk=64)
    p, search, nbrs = jaxsph.prepare(scene.particles, scene.params, scene.physics)
    whole_search = replace(search, physics=scene.physics.replace(row_chunk=0))
    args = (p.position, p.velocity, p.internal_energy, p.mass, p.smoothing_length, nbrs,
            scene.params)
    a = calcforce(*args, scene.physics, search)
    b = calcforce(*args, whole_search.physics, whole_search)
    for k in ("accel", "dedt", "density", "smoothing_length"):
        _close(getattr(a, k), getattr(b, k), k, 1e-13)


def test_the_chunked_path_is_taken_where_there_are_more_rows_than_a_chunk():
    physics = Physics(dim=1, box=(1.0,), row_chunk=100)
    x = jnp.linspace(0.0, 1.0, 300, endpoint=False)[:, None]
    h = jnp.full(300, 1.2 / 300)
    search, nbrs = allocate(physics, x, h)
    assert isinstance(make_pairs(x, nbrs, search)[0][0], RowChunks)
    search0 = replace(search, physics=physics.replace(row_chunk=0))
    assert not isinstance(make_pairs(x, nbrs, search0)[0][0], RowChunks)
    big = replace(search, physics=physics.replace(row_chunk=300))  # one chunk: no chunks
    assert not isinstance(make_pairs(x, nbrs, big)[0][0], RowChunks)


def test_rows_are_chunked_only_for_lists_of_many_slots(monkeypatch):
    """At the default threshold a short list (300 rows of a few slots) takes all its rows
    at once, however many chunks of rows it would make; one at the threshold is chunked."""
    import jaxsph.pairs

    physics = Physics(dim=1, box=(1.0,), row_chunk=100)
    x = jnp.linspace(0.0, 1.0, 300, endpoint=False)[:, None]
    search, nbrs = allocate(physics, x, jnp.full(300, 1.2 / 300))
    monkeypatch.setattr(jaxsph.pairs, "CHUNK_SLOTS", 1 << 20)
    assert not isinstance(make_pairs(x, nbrs, search)[0][0], RowChunks)
    monkeypatch.setattr(jaxsph.pairs, "CHUNK_SLOTS", int(np.prod(nbrs.idx.shape)))
    assert isinstance(make_pairs(x, nbrs, search)[0][0], RowChunks)


@pytest.mark.parametrize("options", [
    {}, {"gradient": "iad", "conductivity": "price2008", "viscosity_switch": "mm97_balsara"},
    pytest.param({"viscosity_switch": "cd10"}, marks=pytest.mark.slow),
    pytest.param({"formulation": "averaged", "adaptive_h": False}, marks=pytest.mark.slow)])
def test_3d_lattice_with_noise_in_chunks_equals_all_rows(options):
    """The 3-D uniform lattice (8^3) with random velocities, in chunks of 60 rows (the last
    one padded) against all rows at once, for the default physics and every optional
    term."""
    kw = {"dim": 3, "n": 8, "velocity_noise": 0.2, "t_end": 0.05, **options}
    whole = jaxsph.run("uniform", row_chunk=0, **kw)
    chunked = jaxsph.run("uniform", row_chunk=60, **kw)
    assert chunked.summary["steps"] == whole.summary["steps"] >= 5
    _same_runs(chunked, whole)
    assert np.std(whole.frames[-1]["density"]) > 1e-4  # the lattice is disturbed: a flow


def _walled_3d(rng, n=700):
    """A 3-D box with walls on x (open on y and z) and a wide range of h (a few particles
    2.5x), random velocities: ghost blocks, long rows and large levels alongside the chunked
    rows."""
    box = np.array([1.0, 0.8, 0.9])
    pos = rng.uniform(0.02, 0.98, (n, 3)) * box
    h = 0.06 * rng.uniform(1.0, 1.3, n)
    few = rng.uniform(0, 1, n) < 0.05
    h[few] *= 2.5 ** rng.uniform(0, 1, few.sum())
    physics = Physics(dim=3, box=tuple(box), boundary=(("wall", "wall"), "open", "open"),
                      viscosity_switch="balsara", row_chunk=100)
    return physics, pos, h


def _walled_case():
    rng = np.random.default_rng(7)
    physics, pos, h, = _walled_3d(rng)
    n = pos.shape[0]
    m = jnp.asarray(rng.uniform(0.9, 1.1, n) * 1e-3)
    settings = NeighborSettings(method="cell", cutoff_margin=1.5, compact="off")
    search, nbrs = allocate(physics, jnp.asarray(pos), jnp.asarray(h), settings)
    h = compute_density(make_pairs(jnp.asarray(pos), nbrs, search)[0], m, jnp.asarray(h),
                        physics).smoothing_length
    search, nbrs = allocate(physics, jnp.asarray(pos), h, settings)
    assert search.ghost_capacity and search.large
    whole = replace(search, physics=physics.replace(row_chunk=0))
    blocks = make_pairs(jnp.asarray(pos), nbrs, search)[0]
    assert isinstance(blocks[0], RowChunks) and len(blocks) >= 2  # chunks, ghosts
    v = jnp.asarray(rng.normal(0, 0.3, (n, 3)))
    e = jnp.asarray(rng.uniform(1.0, 2.0, n))

    def derivs(s, params, x):
        return calcforce(x, v, e, m, h, nbrs, params, s.physics, s)

    return search, whole, derivs, jnp.asarray(pos)


@pytest.mark.slow
def test_3d_walls_and_varied_h_in_chunks_equal_all_rows():
    """CALCFORCE in a walled 3-D box with widely varying h (ghosts, large levels) in chunks
    of 100 rows equals all rows at once to 1e-12. (Slow: 24 s; the default run keeps the
    3-D lattice and Sod in chunks.)"""
    search, whole, derivs, x = _walled_case()
    f = jax.jit(derivs, static_argnums=0)
    params = Params.create(alpha=1.0, beta=2.0)
    a, b = f(search, params, x), f(whole, params, x)
    assert int(a.overflow) == 0 and int(b.overflow) == 0
    for k in ("accel", "dedt", "density", "smoothing_length", "omega", "dt"):
        _close(getattr(a, k), getattr(b, k), k)


@pytest.mark.slow
def test_3d_walls_and_varied_h_in_chunks_have_the_same_gradients():
    """The gradients of a loss of CALCFORCE in alpha, beta, gamma and the positions, in the
    walled 3-D box of varied h, agree in chunks and with all rows at once (1e-10)."""
    search, whole, derivs, x = _walled_case()
    params = Params.create(alpha=1.0, beta=2.0)

    def loss(s, params, x):
        d = derivs(s, params, x)
        return jnp.sum(d.accel ** 2) + jnp.sum(d.dedt * d.density)

    grad = jax.jit(jax.grad(loss, argnums=(1, 2)), static_argnums=0)
    (pa, xa), (pb, xb) = grad(search, params, x), grad(whole, params, x)
    for k in ("alpha", "beta", "gamma"):
        assert float(getattr(pb, k)) != 0.0
        assert float(getattr(pa, k)) == pytest.approx(float(getattr(pb, k)), rel=1e-10)
    _close(xa, xb, "d loss / d position", rtol=1e-10)


def test_row_chunk_must_be_a_non_negative_integer():
    for bad in (-1, 1.5, "64"):
        with pytest.raises(ValueError, match="row_chunk"):
            Physics(dim=1, box=(1.0,), row_chunk=bad)


def test_a_rebuild_in_row_chunks_lists_the_same_pairs(monkeypatch):
    """Past ``_BUILD_AT_ONCE`` candidates the compiled rebuild runs in row chunks: it gives
    the list of all rows at once slot for slot (the first K pairs, the long rows' further
    ones, the counts), with large levels and long rows, before and after the particles
    move."""
    import jaxsph.neighbors as nbmod

    monkeypatch.setattr(nbmod, "_BUILD_AT_ONCE", 0)  # chunk every build
    rng = np.random.default_rng(3)
    physics, pos, h = _walled_3d(rng)
    search, nbrs = allocate(physics, jnp.asarray(pos), jnp.asarray(h),
                            NeighborSettings(method="cell"))
    assert search.large and search.extra_rows
    whole = replace(search, physics=physics.replace(row_chunk=0))
    moved = pos + rng.normal(0, 0.01, pos.shape)
    moved[:, 0] = np.clip(moved[:, 0], 0.0, physics.box[0])
    for x in (jnp.asarray(pos), jnp.asarray(moved)):
        a = jax.jit(search.build)(x, jnp.asarray(h), nbrs)
        b = jax.jit(whole.build)(x, jnp.asarray(h), nbrs)
        assert int(a.overflow) == int(b.overflow) == 0
        for k in ("idx", "extra_rows", "extra_idx", "counts", "n_large"):
            np.testing.assert_array_equal(np.asarray(getattr(a, k)),
                                          np.asarray(getattr(b, k)), err_msg=k)
