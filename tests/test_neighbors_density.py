"""Neighbour lists against brute force; summation density on lattices (SPEC.md 2, 3)."""

import itertools
from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsph.neighbors import NeighborSettings, allocate, pairs_of
from jaxsph.pairs import make_pairs
from jaxsph.physics.density import compute_density
from jaxsph.state import Physics

# M4 support x default margin x (1 + the default skin of the dimension), written out
REACH = {1: 2.0 * 1.05 * 1.3, 2: 2.0 * 1.05 * 1.1, 3: 2.0 * 1.05 * 1.1}


def _min_image(d, box, periodic):
    d = d.copy()
    for k, per in enumerate(periodic):
        if per:
            d[..., k] -= box[k] * np.round(d[..., k] / box[k])
    return d


def _brute_pairs(pos, lim, box, periodic):
    """All (i, j), i != j, with distance < lim[i, j] (numpy, O(n^2))."""
    d = _min_image(pos[:, None, :] - pos[None, :, :], box, periodic)
    r = np.sqrt((d**2).sum(-1))
    i, j = np.nonzero(r < lim)
    return {(a, b) for a, b in zip(i.tolist(), j.tolist(), strict=True) if a != b}


def _list_pairs(nbrs):
    return {(a, int(b)) for a, row in enumerate(pairs_of(nbrs)) for b in row}


CASES = [  # dim, method, boundary, h spread (max/min)
    (1, "brute", "periodic", 1.0), (1, "cell", "periodic", 4.0), (2, "brute", "periodic", 3.0),
    (2, "cell", "periodic", 1.0), (2, "cell", "periodic", 6.0), (2, "cell", "open", 4.0),
    (2, "cell", (("wall", "wall"), "periodic"), 3.0), (3, "cell", "periodic", 1.0),
    (3, "cell", "periodic", 3.0), (2, "cell", "periodic", -6.0), (1, "cell", "periodic", -12.0),
    (1, "window", "periodic", 1.0), (1, "window", "periodic", 4.0), (1, "window", "open", -12.0),
    (1, "window", (("wall", "wall"),), 3.0),
]  # a negative spread: the large h spread over [1, |spread|] (several levels of large rows)


@pytest.mark.parametrize("dim,method,boundary,spread", CASES)
def test_neighbor_list_matches_brute_force(dim, method, boundary, spread):
    """The list holds exactly the pairs within max(R_a, R_b), and after moves every pair
    inside a support, for uniform and widely varying h (large-h particles handled apart)."""
    rng = np.random.default_rng(dim + int(10 * abs(spread)))
    box = np.array([1.0, 0.8, 0.9][:dim]) * (3.0 if dim == 1 else 1.0)
    n = {1: 600, 2: 900, 3: 1200}[dim]
    pos = rng.uniform(0, 1, (n, dim)) * box
    base = {1: 0.006, 2: 0.02, 3: 0.04}[dim]
    h = base * rng.uniform(1.0, 1.3, n)
    few = rng.uniform(0, 1, n) < 0.03
    if spread > 0:
        h[few] *= spread  # a few particles with large h
    else:
        h[few] *= np.abs(spread) ** rng.uniform(0, 1, few.sum())
    physics = Physics(dim=dim, box=tuple(box), boundary=boundary)
    periodic = [b[0] == "periodic" for b in physics.boundary]
    search, nbrs = allocate(physics, jnp.asarray(pos), jnp.asarray(h),
                            NeighborSettings(method=method))
    assert (search.grid is None) == (method in ("brute", "window"))
    assert (search.window > 0) == (method == "window")
    if method == "cell" and spread >= 3.0 and dim > 1:
        assert search.large_capacity > 0  # the large-reach path is exercised
    if spread < 0 and dim > 1:
        assert len(search.large) >= 2  # large rows in several levels
    assert int(nbrs.overflow) == 0
    R = REACH[dim] * h
    lim = np.maximum(R[:, None], R[None, :])
    listed = _list_pairs(nbrs)
    assert listed == _brute_pairs(pos, lim, box, periodic)
    assert all((b, a) in listed for a, b in listed)  # symmetric
    # The compiled build (every step's) lists the same pairs as the host's allocation.
    built = jax.jit(search.build)(jnp.asarray(pos), jnp.asarray(h), nbrs)
    assert int(built.overflow) == 0
    assert _list_pairs(built) == listed
    support = 2.0 * np.maximum(h[:, None], h[None, :])
    update = jax.jit(search.update)
    for scale in (0.2 * 0.1 * REACH[dim] * h.min(), 3.0 * base):
        moved = pos + rng.normal(0, scale, pos.shape)
        moved = np.where(periodic, np.mod(moved, box), moved)
        h2 = h * rng.uniform(0.95, 1.0, n)
        nb2 = update(jnp.asarray(moved), jnp.asarray(h2), nbrs)
        if int(nb2.overflow):
            _, nb2 = allocate(physics, jnp.asarray(moved), jnp.asarray(h2),
                              NeighborSettings(method=method), previous=search,
                              grow=int(nb2.overflow))
        needed = _brute_pairs(moved, 2.0 * np.maximum(h2[:, None], h2[None, :]), box,
                              periodic)
        assert needed <= _list_pairs(nb2)
    del support


@pytest.mark.parametrize("pair_kernels", ["xla", "native"])
def test_a_list_is_rebuilt_only_past_half_a_skin(pair_kernels):
    if pair_kernels == "native":
        from jaxsph import native

        ok, why = native.available()
        if not ok:
            pytest.skip(f"native pair kernels unavailable: {why}")
    physics = Physics(dim=2, box=(1.0, 1.0), pair_kernels=pair_kernels)
    pos = np.random.default_rng(0).uniform(0, 1, (700, 2))
    h = np.full(700, 0.03)
    search, nbrs = allocate(physics, jnp.asarray(pos), jnp.asarray(h))
    half_skin = 0.5 * 0.1 * 2.0 * 1.05 * 0.03
    shift = np.zeros_like(pos)
    # Motion counts relative to the mid-range of all displacements: two particles moving
    # apart, each by 0.9 (then 1.1) half-skins.
    shift[5, 0], shift[6, 0] = 0.9 * half_skin, -0.9 * half_skin
    assert not bool(search.needs_rebuild(jnp.asarray(pos + shift), jnp.asarray(h), nbrs))
    shift[5, 0], shift[6, 0] = 1.1 * half_skin, -1.1 * half_skin
    assert bool(search.needs_rebuild(jnp.asarray(pos + shift), jnp.asarray(h), nbrs))
    # One particle alone past a half-skin, the rest still: the pair distances changed by
    # at most 1.1 half-skins, within the two half-skins, so the list still holds.
    one = np.zeros_like(pos)
    one[5, 0] = 1.1 * half_skin
    assert not bool(search.needs_rebuild(jnp.asarray(pos + one), jnp.asarray(h), nbrs))
    one[5, 0] = 2.1 * half_skin
    assert bool(search.needs_rebuild(jnp.asarray(pos + one), jnp.asarray(h), nbrs))
    # The whole set advected together by many skins: no pair changed, no rebuild.
    moved = np.mod(pos + np.asarray([7.0, -3.0]) * half_skin, 1.0)
    assert not bool(search.needs_rebuild(jnp.asarray(moved), jnp.asarray(h), nbrs))
    grown = h.copy()
    grown[9] *= 1.03  # past sqrt(1.05)
    assert bool(search.needs_rebuild(jnp.asarray(pos), jnp.asarray(grown), nbrs))


def test_overflow_is_flagged():
    physics = Physics(dim=2, box=(1.0, 1.0))
    rng = np.random.default_rng(0)
    pos = rng.uniform(0, 1, (900, 2))
    h = jnp.full(900, 0.02)
    search, nbrs = allocate(physics, jnp.asarray(pos), h, NeighborSettings(method="cell"))
    assert search.grid is not None
    packed = np.mod(0.5 + 0.1 * (pos - 0.5), 1.0)  # squeeze everything into a small patch
    assert bool(search.build(jnp.asarray(packed), h, nbrs).did_buffer_overflow)


def test_a_1d_line_is_searched_in_a_window_of_its_x_order():
    """1-D "auto" lists each particle's neighbours from the particles next to it in x
    order. A window too short for the state, a crowded line or one particle whose reach
    spans more than the window, is flagged (CELLS_FULL), and the re-allocation that
    follows at least doubles it and lists every pair again."""
    from jaxsph.neighbors import CELLS_FULL

    rng = np.random.default_rng(5)
    n, L = 400, 4.0
    physics = Physics(dim=1, box=(L,))
    pos = np.sort(rng.uniform(0, L, n))[:, None]
    h = np.full(n, 0.012)
    search, nbrs = allocate(physics, jnp.asarray(pos), jnp.asarray(h))
    assert search.grid is None and 0 < search.window < n // 2
    build = jax.jit(lambda p, q, nb, s=search: s.build(p, q, nb))
    assert int(build(jnp.asarray(pos), jnp.asarray(h), nbrs).overflow) == 0
    crowded = pos.copy()
    span = crowded[199] - crowded[0]
    crowded[:200] = 1.0 + 0.2 * (crowded[:200] - crowded[0]) / span  # 200 particles in 0.2
    wide = h.copy()
    wide[300] = 0.012 * 1.5 * search.window  # one reach over about 4 windows of neighbours
    for p, q in ((crowded, h), (pos, wide)):
        bits = int(build(jnp.asarray(p), jnp.asarray(q), nbrs).overflow)
        assert bits & CELLS_FULL
        grown, nb2 = allocate(physics, jnp.asarray(p), jnp.asarray(q), previous=search,
                              grow=bits)
        assert grown.window >= 2 * search.window
        rebuilt = jax.jit(grown.build)(jnp.asarray(p), jnp.asarray(q), nb2)
        assert int(rebuilt.overflow) == 0
        R = REACH[1] * q
        expected = _brute_pairs(p, np.maximum(R[:, None], R[None, :]), (L,), [True])
        assert _list_pairs(rebuilt) == expected == _list_pairs(nb2)
    with pytest.raises(ValueError, match="window search is for 1-D"):
        allocate(Physics(dim=2, box=(1.0, 1.0)), jnp.asarray(rng.uniform(0, 1, (50, 2))),
                 jnp.full(50, 0.05), NeighborSettings(method="window"))


def test_a_1d_blast_grows_its_window_and_extra_block_twice_as_fast():
    """A line in a blast (``blast=True``) has no large set to mark its onset, and its hot
    gas's h grows many-fold: once its buffers overflow, the window and the extra block
    grow twice as fast as elsewhere (each size is a compilation), and the grown list still
    lists every pair. Without the setting, and in a re-sizing with no overflow (the solve
    before a run), the sizes are as before."""
    from jaxsph.neighbors import CELLS_FULL, EXTRA_FULL, SLOTS_FULL

    rng = np.random.default_rng(6)
    n, L = 400, 4.0
    physics = Physics(dim=1, box=(L,))
    pos = ((np.arange(n) + 0.5 + rng.uniform(-0.2, 0.2, n)) * L / n)[:, None]
    h = np.full(n, 1.2 * L / n)
    warm = h.copy()
    warm[195:205] *= 1.5  # a few long rows: the list has an extra block
    hot = h.copy()
    hot[192:208] *= 1.8  # the hot region grows: every buffer overflows
    sized = {}
    for blast in (False, True):
        settings = NeighborSettings(blast=blast)
        search, nbrs = allocate(physics, jnp.asarray(pos), jnp.asarray(warm), settings)
        assert search.extra_rows > 0
        bits = int(jax.jit(search.build)(jnp.asarray(pos), jnp.asarray(hot), nbrs).overflow)
        assert bits & CELLS_FULL and bits & SLOTS_FULL and bits & EXTRA_FULL, bits
        grown, nb2 = allocate(physics, jnp.asarray(pos), jnp.asarray(hot), settings,
                              previous=search, grow=bits)
        rebuilt = jax.jit(grown.build)(jnp.asarray(pos), jnp.asarray(hot), nb2)
        assert int(rebuilt.overflow) == 0
        R = REACH[1] * hot
        expected = _brute_pairs(pos, np.maximum(R[:, None], R[None, :]), (L,), [True])
        assert _list_pairs(rebuilt) == expected == _list_pairs(nb2)
        again, _ = allocate(physics, jnp.asarray(pos), jnp.asarray(hot), settings,
                            previous=search)
        sized[blast] = (search, grown, again)
    (s0, plain, again0), (s1, fast, again1) = sized[False], sized[True]
    assert replace(s1, settings=s0.settings) == s0  # the same list before the overflow
    assert plain.window >= 2 * s0.window and fast.window >= 2 * plain.window
    assert fast.extra_rows >= 2 * plain.extra_rows
    assert fast.extra_capacity >= 2 * plain.extra_capacity
    assert fast.capacity == plain.capacity  # K: the typical row, as before
    assert again0 == replace(again1, settings=again0.settings)


def _ranked_reference(ok, cand, start, width, n):
    """Each row's valid candidates of ranks start .. start + width - 1, then n (numpy)."""
    out = np.full((ok.shape[0], width), n, np.int64)
    for r in range(ok.shape[0]):
        got = cand[r][ok[r]][start:start + width]
        out[r, :got.size] = got
    return out


@pytest.mark.parametrize("C", [1, 5, 42])
def test_narrow_rows_are_compacted_by_one_sort(C):
    """The 1-D window's rows are compacted by sorting their column numbers; the entries are
    each row's valid candidates in order, at every rank range (past the row's end too), as
    a plain loop gives them. The index sets of the long rows and the large-reach members
    are those of ``np.flatnonzero``, cut or padded with n."""
    from jaxsph.neighbors import _indices_where, _kth_sorted, _sorted_columns

    rng = np.random.default_rng(C)
    R, n = 300, 1000
    ok = rng.uniform(0, 1, (R, C)) < 0.4
    ok[0] = True
    ok[1] = False
    cand = rng.integers(0, n, (R, C))
    cols = jax.jit(_sorted_columns)(jnp.asarray(ok))
    for start, width in ((0, 8), (8, 16), (0, C), (3, 2 * C + 1)):
        got = _kth_sorted(cols, jnp.asarray(cand), start, width, n)
        np.testing.assert_array_equal(np.asarray(got),
                                      _ranked_reference(ok, cand, start, width, n))
    for m in (0.01, 0.3, 1.0):
        mask = rng.uniform(0, 1, n) < m
        truth = np.flatnonzero(mask)
        for size in (1, 48, truth.size, n, n + 7):
            want = np.full(size, n)
            want[:min(size, truth.size)] = truth[:size]
            np.testing.assert_array_equal(
                np.asarray(_indices_where(jnp.asarray(mask), size)), want)


@pytest.mark.parametrize("boundary", ["periodic", "open"])
def test_the_sorted_window_build_equals_the_counted_one(monkeypatch, boundary):
    """The window build compacted by sorting (narrow rows) and by the running count and
    search (the wider rows' way) give the same list, entry for entry, long rows included."""
    import jaxsph.neighbors as nb_mod

    rng = np.random.default_rng(11)
    n, L = 500, 3.0
    pos = np.sort(rng.uniform(0, L, n))[:, None]
    h = 0.01 * rng.uniform(1.0, 1.3, n)
    h[rng.uniform(0, 1, n) < 0.05] *= 2.0  # long rows: the extra block is used
    physics = Physics(dim=1, box=(L,), boundary=boundary)
    search, nbrs = allocate(physics, jnp.asarray(pos), jnp.asarray(h))
    assert search.window and search.extra_rows > 0
    assert 2 * search.window + 2 <= nb_mod.SORT_ROWS_UPTO
    moved = jnp.asarray(pos + rng.normal(0, 0.002, pos.shape))
    if boundary == "periodic":
        moved = jnp.mod(moved, L)
    lists = []
    for upto in (nb_mod.SORT_ROWS_UPTO, 0):
        monkeypatch.setattr(nb_mod, "SORT_ROWS_UPTO", upto)
        lists.append(jax.jit(lambda p, q, nb, s=search: s.build(p, q, nb))(
            moved, jnp.asarray(h), nbrs))
    sorted_, counted = lists
    assert int(sorted_.overflow) == 0 and int(jnp.sum(sorted_.extra_rows < n)) > 0
    for name in ("idx", "extra_rows", "extra_idx", "counts"):
        np.testing.assert_array_equal(np.asarray(getattr(sorted_, name)),
                                      np.asarray(getattr(counted, name)), err_msg=name)


def test_large_levels_follow_their_members_not_their_capacity():
    """Large rows are searched in batches, as many as a level has members: a level with far
    more room than members, searched over several batches, lists exactly the pairs of a
    tight one; a buffer for the pairs given back to lower levels that is too small raises
    LARGE_FULL instead of losing them."""
    from dataclasses import replace

    from jaxsph.neighbors import _LEVEL_BATCH, LARGE_FULL

    rng = np.random.default_rng(3)
    n = 1600
    pos = rng.uniform(0, 1, (n, 2))
    h = 0.015 * rng.uniform(1.0, 1.3, n)
    few = rng.uniform(0, 1, n) < 0.08
    h[few] *= 6.0 ** rng.uniform(0.3, 1, few.sum())
    physics = Physics(dim=2, box=(1.0, 1.0))
    search, nbrs = allocate(physics, jnp.asarray(pos), jnp.asarray(h),
                            NeighborSettings(method="cell"))
    assert search.large and int(nbrs.n_large) > _LEVEL_BATCH  # several batches of rows
    listed = _list_pairs(nbrs)
    roomy = replace(search, large=tuple((min(4 * cap, n), s) for cap, s in search.large))
    built = jax.jit(roomy.build)(jnp.asarray(pos), jnp.asarray(h), nbrs)
    assert int(built.overflow) == 0
    assert _list_pairs(built) == listed
    tight = replace(search, transposed=8)
    assert int(jax.jit(tight.build)(jnp.asarray(pos), jnp.asarray(h), nbrs).overflow) \
        & LARGE_FULL


def _lattice(dim, n, dx, offset=0.5):
    axes = [(np.arange(n) + offset) * dx] * dim
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, dim)


def _density(pos, mass, h, physics):
    search, nbrs = allocate(physics, jnp.asarray(pos), jnp.asarray(h))
    blocks, _ = make_pairs(jnp.asarray(pos), nbrs, search)
    return compute_density(blocks, jnp.asarray(mass), jnp.asarray(h), physics)


def test_m4_lattice_density_is_exact_in_1d_at_h_equal_dx():
    """The M4 spline is the cubic B-spline: with h = dx its lattice shifts sum to 1/dx."""
    n, dx = 64, 1.0 / 64
    physics = Physics(dim=1, box=(1.0,), formulation="averaged", adaptive_h=False)
    pos = _lattice(1, n, dx, offset=0.37)
    res = _density(pos, np.full(n, 2.0 * dx), np.full(n, dx), physics)
    np.testing.assert_allclose(res.density, 2.0, rtol=1e-13)


@pytest.mark.parametrize("dim,n", [(1, 64), (2, 24), (3, 12)])
def test_lattice_density_matches_direct_sum(dim, n):
    """Fixed h = 1.2 dx: the engine's density equals the lattice sum written out here."""
    dx = 1.0 / n
    h = 1.2 * dx
    physics = Physics(dim=dim, box=(1.0,) * dim, formulation="averaged", adaptive_h=False)
    pos = _lattice(dim, n, dx)
    m = dx**dim
    res = _density(pos, np.full(n**dim, m), np.full(n**dim, h), physics)
    sigma = {1: 2 / 3, 2: 10 / (7 * np.pi), 3: 1 / np.pi}[dim]
    total = 0.0
    for k in itertools.product(range(-3, 4), repeat=dim):
        q = np.sqrt(np.sum(np.square(k))) * dx / h
        f = 1 - 1.5 * q**2 + 0.75 * q**3 if q < 1 else (0.25 * (2 - q) ** 3 if q < 2 else 0.0)
        total += m * sigma / h**dim * f
    np.testing.assert_allclose(res.density, total, rtol=1e-12)
    np.testing.assert_allclose(res.density, 1.0, rtol=1e-2)  # near the nominal m / dx^d


@pytest.mark.parametrize("dim,n", [(1, 64), (2, 24), (3, 12)])
def test_adaptive_h_solves_its_relation_on_a_lattice(dim, n):
    """Adaptive h: h = eta (m / rho)^(1/d) holds at the solution, rho from the own-h sum."""
    from jaxsph.driver import prepare
    from jaxsph.state import Params, Particles

    dx = 1.0 / n
    physics = Physics(dim=dim, box=(1.0,) * dim)
    pos = _lattice(dim, n, dx)
    count = n**dim
    p = Particles(jnp.asarray(pos), jnp.zeros((count, dim)), jnp.ones(count),
                  jnp.full(count, dx**dim), jnp.full(count, 1.5 * dx))  # a poor first guess
    p, search, nbrs = prepare(p, Params.create(), physics)
    res = _density(pos, np.asarray(p.mass), np.asarray(p.smoothing_length), physics)
    h = np.asarray(res.smoothing_length)
    rho = np.asarray(res.density)
    np.testing.assert_allclose(h, physics.eta_h * (dx**dim / rho) ** (1 / dim), rtol=1e-9)
    np.testing.assert_allclose(h, h[0], rtol=1e-10)  # uniform lattice, uniform h


def test_padded_slots_have_finite_gradients():
    """Gradients of a density-based loss are finite with padded slots and r = 0 pairs."""
    physics = Physics(dim=2, box=(1.0, 1.0), formulation="averaged", adaptive_h=False)
    rng = np.random.default_rng(3)
    pos = rng.uniform(0, 1, (64, 2))
    pos[1] = pos[0]  # a coincident pair, r = 0
    search, nbrs = allocate(physics, jnp.asarray(pos), jnp.full(64, 0.08),
                            NeighborSettings(capacity_multiplier=2.0))
    assert np.any(np.asarray(nbrs.idx) == 64)  # there are padded slots

    def loss(x, h):
        blocks, _ = make_pairs(x, nbrs, search)
        return jnp.sum(compute_density(blocks, jnp.ones(64), h, physics).density ** 2)

    gx, gh = jax.grad(loss, argnums=(0, 1))(jnp.asarray(pos), jnp.full(64, 0.08))
    assert np.all(np.isfinite(np.asarray(gx))) and np.all(np.isfinite(np.asarray(gh)))
    assert np.any(np.asarray(gx) != 0)


def test_a_blast_is_sized_at_its_onset():
    """With ``blast`` set, the first large set of a run gets room for a blast's growth at
    once (levels of n/8, n/32 rows continuing to 5 K, cells of twice the capacity); without it,
    a smooth flow's few crossing particles get a small set and the rows they need."""
    from jaxsph.neighbors import LARGE_FULL

    rng = np.random.default_rng(4)
    n = 2500
    ax = (np.arange(50) + 0.5) / 50
    pos = np.stack(np.meshgrid(ax, ax, indexing="ij"), -1).reshape(-1, 2)
    h = np.full(n, 1.2 / 50)
    physics = Physics(dim=2, box=(1.0, 1.0))
    sized = {}
    for blast in (False, True):
        settings = NeighborSettings(method="cell", blast=blast)
        first, _ = allocate(physics, jnp.asarray(pos), jnp.asarray(h), settings)
        assert not first.large
        hot = h * np.where(rng.uniform(0, 1, n) < 0.01, 1.3, 1.0)  # a few past the cells
        sized[blast], nbrs = allocate(physics, jnp.asarray(pos), jnp.asarray(hot), settings,
                                      previous=first, grow=LARGE_FULL)
        assert int(nbrs.overflow) == 0
    calm, blast = sized[False], sized[True]
    assert blast.large[0][0] >= n / 8 > calm.large[0][0]
    assert blast.extra_rows >= n / 32
    assert blast.extra_rows * blast.extra_capacity > 4 * calm.extra_rows * calm.extra_capacity
    assert blast.extra_capacity >= 4 * blast.capacity > calm.extra_capacity
    assert blast.grid.capacity >= 2 * calm.grid.capacity


def test_cells_leave_room_for_h_to_grow_and_a_roomy_overflow_adds_no_large_set():
    """A uniform lattice whose side is a whole number of reaches plus a sliver gets cells
    ``CELL_HEADROOM`` past its reach (not the sliver), and a smooth flow whose h rose past
    the cells is re-allocated on wider cells with no large-reach set when they hold every
    reach with that room (a blast still gets one)."""
    from jaxsph.neighbors import CELL_HEADROOM, LARGE_FULL

    n_side = 64
    ax = (np.arange(n_side) + 0.5) / n_side
    pos = np.stack(np.meshgrid(ax, ax, indexing="ij"), -1).reshape(-1, 2)
    physics = Physics(dim=2, box=(1.0, 1.0))
    settings = NeighborSettings(method="cell")
    # reach 0.999 / 20 of the box: 20 cells would be 0.1 % past it
    h = np.full(n_side**2, 0.999 / 20 / (2 * 1.05 * 1.1))
    first, _ = allocate(physics, jnp.asarray(pos), jnp.asarray(h), settings)
    reach = float(first.radius(jnp.asarray(h[:1]), settings.cutoff_margin)[0])
    assert first.grid.cell_size >= CELL_HEADROOM * reach
    assert first.grid.cells[0] < 20
    # cells a sliver past the reach (h 3 % lower: 20 cells), then h up 2 % past them
    tight = allocate(physics, jnp.asarray(pos), jnp.asarray(h / 1.03), settings)[0]
    assert tight.grid.cells[0] == 20 and not tight.large
    grown = h * 1.02
    for blast in (False, True):
        s2 = replace(settings, blast=blast)
        again, nbrs = allocate(physics, jnp.asarray(pos), jnp.asarray(grown), s2,
                               previous=replace(tight, settings=s2.for_dim(2)),
                               grow=LARGE_FULL)
        assert int(nbrs.overflow) == 0
        r2 = float(again.radius(jnp.asarray(grown[:1]), settings.cutoff_margin)[0])
        assert r2 > tight.grid.cell_size
        if blast:
            assert again.large
        else:
            assert not again.large and again.grid.cell_size >= CELL_HEADROOM * r2


def _varied_state(dim, boundary, n, seed):
    rng = np.random.default_rng(seed)
    box = np.array([1.0, 0.8, 0.9][:dim])
    pos = rng.uniform(0.02, 0.98, (n, dim)) * box
    base, spread = {2: (0.025, 4.0), 3: (0.05, 2.5)}[dim]
    h = base * rng.uniform(1.0, 1.3, n)
    few = rng.uniform(0, 1, n) < 0.05
    h[few] *= spread ** rng.uniform(0, 1, few.sum())  # a wide range of h, as in a blast
    return Physics(dim=dim, box=tuple(box), boundary=boundary), pos, h, box, rng


@pytest.mark.parametrize("dim,boundary", [(2, "periodic"), (2, (("wall", "wall"), "open")),
                                          (3, "periodic")])
def test_compacted_pairs_are_the_listed_pairs_inside_their_supports(dim, boundary):
    """The compacted block holds exactly the listed pairs with r < max(c_a, c_b), c the
    support times the margin times h at the build (numpy, written out), and so every pair
    inside a support at any h the margin allows; too small a block raises COMPACT_FULL."""
    from dataclasses import replace

    from jaxsph.pairs import COMPACT_FULL, compact_block

    physics, pos, h, box, rng = _varied_state(dim, boundary, {2: 900, 3: 1200}[dim], 11 + dim)
    periodic = [b[0] == "periodic" for b in physics.boundary]
    search, nbrs = allocate(physics, jnp.asarray(pos), jnp.asarray(h),
                            NeighborSettings(method="cell", compact="on"))
    assert search.compact > 0
    moved = pos + rng.normal(0, 0.02 * 0.1 * REACH[dim] * h.min(), pos.shape)  # within the skin
    moved = np.where(periodic, np.mod(moved, box), moved)
    nb = jax.jit(search.update)(jnp.asarray(moved), jnp.asarray(h), nbrs)
    blk, bits = jax.jit(lambda x, nb: compact_block(x, nb, search))(jnp.asarray(moved), nb)
    assert int(bits) == 0 and int(nb.overflow) == 0
    rows, cols, mask = (np.asarray(v) for v in (blk.rows, blk.idx[:, 0], blk.mask[:, 0]))
    got = set(zip(rows[mask].tolist(), cols[mask].tolist(), strict=True))
    assert len(got) == int(mask.sum())  # no pair twice
    c = 2.0 * np.asarray(nb.margin) * np.asarray(nb.h)  # M4 support 2
    d = _min_image(moved[:, None, :] - moved[None, :, :], box, periodic)
    r = np.sqrt((d**2).sum(-1))
    inside = {(a, b) for a, b in zip(*np.nonzero(r < np.maximum(c[:, None], c[None, :])),
                                     strict=True) if a != b}
    listed = _list_pairs(nb)
    assert got == inside & listed
    # Every pair inside a support at h up to the margin is there.
    h_top = np.asarray(nb.margin) * np.asarray(nb.h) * 0.999
    needed = _brute_pairs(moved, 2.0 * np.maximum(h_top[:, None], h_top[None, :]), box,
                          periodic)
    assert needed <= got
    assert len(got) < 0.9 * len(listed)  # the skin's pairs are left out (1.1^-2 in 2-D)
    # The geometry of the block is that of its pairs.
    dr = np.asarray(blk.dr)[mask]
    want = _min_image(moved[rows[mask]] - moved[cols[mask]], box, periodic)
    np.testing.assert_allclose(dr[:, 0, :] if dr.ndim == 3 else dr, want, atol=1e-12)
    small = replace(search, compact=len(got) - 1)
    _, bits = jax.jit(lambda x, nb: compact_block(x, nb, small))(jnp.asarray(moved), nb)
    assert int(bits) & COMPACT_FULL


@pytest.mark.slow
@pytest.mark.parametrize("boundary", ["periodic", (("wall", "wall"), ("wall", "open"))])
def test_compacted_physics_equals_the_list_blocks(boundary):
    """CALCFORCE on the compacted pairs gives the derivatives of the list's own blocks
    (a wide range of h, walls with their ghosts) to rounding, and so do their gradients."""
    from dataclasses import replace

    from jaxsph.physics.forces import calcforce
    from jaxsph.state import Params

    physics, pos, h, box, rng = _varied_state(2, boundary, 900, 5)
    physics = physics.replace(viscosity_switch="balsara")
    n = pos.shape[0]
    m = jnp.asarray(rng.uniform(0.9, 1.1, n) * (h / h.mean()) ** 2 * 1e-3)
    settings = NeighborSettings(method="cell", compact="on", cutoff_margin=1.5)
    # h that solves its density relation, so that the solve inside stays within the margin
    search, nbrs = allocate(physics, jnp.asarray(pos), jnp.asarray(h), settings)
    h = np.asarray(compute_density(make_pairs(jnp.asarray(pos), nbrs, search)[0], m,
                                   jnp.asarray(h), physics).smoothing_length)
    search, nbrs = allocate(physics, jnp.asarray(pos), jnp.asarray(h), settings)
    plain = replace(search, compact=0)
    v = jnp.asarray(rng.normal(0, 0.3, (n, 2)))
    e = jnp.asarray(rng.uniform(1.0, 2.0, n))
    params = Params.create(alpha=1.0, beta=2.0)
    x = jnp.asarray(pos)

    def derivs(s, params):
        return calcforce(x, v, e, m, jnp.asarray(h), nbrs, params, physics, s)

    a, b = jax.jit(derivs, static_argnums=0)(search, params), jax.jit(
        derivs, static_argnums=0)(plain, params)
    assert int(a.overflow) == 0 and int(b.overflow) == 0
    assert np.all(np.asarray(b.smoothing_length) < np.asarray(nbrs.margin) * h)
    for f in ("accel", "dedt", "density", "smoothing_length", "dt"):
        want = np.asarray(getattr(b, f))
        np.testing.assert_allclose(np.asarray(getattr(a, f)), want, rtol=1e-11,
                                   atol=1e-11 * np.max(np.abs(want)), err_msg=f)

    def loss(s, params):
        d = derivs(s, params)
        return jnp.sum(d.accel ** 2) + jnp.sum(d.dedt)

    grad = jax.jit(jax.grad(loss, argnums=1), static_argnums=0)
    ga, gb = grad(search, params), grad(plain, params)
    for k in ("alpha", "beta"):
        assert float(getattr(gb, k)) != 0.0
        assert float(getattr(ga, k)) == pytest.approx(float(getattr(gb, k)), rel=1e-10)


def test_the_default_skin_follows_the_dimension():
    """skin None: 0.3 in 1-D, 0.1 in 2-D and 3-D, resolved by allocate into the search (and
    so into every reach and rebuild test); a skin given is kept in any dimension."""
    assert NeighborSettings().skin is None
    assert [NeighborSettings().for_dim(d).skin for d in (1, 2, 3)] == [0.3, 0.1, 0.1]
    assert NeighborSettings(skin=0.2).for_dim(1).skin == 0.2
    with pytest.raises(ValueError, match="skin must be >= 0"):
        NeighborSettings(skin=-0.1)
    for dim, want in ((1, 0.3), (2, 0.1)):
        pos = (np.arange(40) + 0.5)[:, None] / 40 if dim == 1 else np.stack(
            np.meshgrid(*[(np.arange(12) + 0.5) / 12] * 2, indexing="ij"), -1).reshape(-1, 2)
        h = np.full(len(pos), 1.2 / (40 if dim == 1 else 12))
        search, nbrs = allocate(Physics(dim=dim, box=(1.0,) * dim), jnp.asarray(pos),
                                jnp.asarray(h))
        assert search.settings.skin == want
        np.testing.assert_allclose(np.asarray(search.radius(jnp.asarray(h), 1.05)),
                                   2.0 * 1.05 * (1.0 + want) * h, rtol=1e-14)
