"""Neighbour lists against brute force; summation density on lattices (SPEC.md 2, 3)."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsph.neighbors import NeighborSettings, make_neighbor_search, make_space, pair_geometry
from jaxsph.physics.density import compute_density
from jaxsph.state import Physics


def _brute_pairs(pos, box, cutoff):
    """All (i, j), i != j, with minimum-image distance < cutoff (numpy, O(n^2))."""
    d = pos[:, None, :] - pos[None, :, :]
    d -= box[None, None, :] * np.round(d / box[None, None, :])
    r = np.sqrt((d**2).sum(-1))
    i, j = np.nonzero(r < cutoff)
    return {(a, b) for a, b in zip(i.tolist(), j.tolist(), strict=True) if a != b}


def _list_pairs(nbrs, pos, box, cutoff):
    idx = np.asarray(nbrs.idx)
    n = idx.shape[0]
    pairs = set()
    for a in range(n):
        for b in idx[a]:
            if b < n:
                d = pos[a] - pos[b]
                d -= box * np.round(d / box)
                if np.sqrt((d**2).sum()) < cutoff:
                    pairs.add((a, int(b)))
    return pairs


@pytest.mark.parametrize("dim,method", [(1, "brute"), (1, "cell"), (2, "brute"), (2, "cell"),
                                        (3, "cell")])
def test_neighbor_list_matches_brute_force(dim, method):
    rng = np.random.default_rng(dim)
    box = np.array([1.0, 0.8, 0.9][:dim]) * (3.0 if dim == 1 else 1.0)
    n = {1: 300, 2: 400, 3: 500}[dim]
    pos = rng.uniform(0, 1, (n, dim)) * box
    physics = Physics(dim=dim, box=tuple(box))
    h = {1: 0.01, 2: 0.03, 3: 0.05}[dim]
    search = make_neighbor_search(physics, h, NeighborSettings(method=method))
    nbrs = search.allocate(jnp.asarray(pos))
    assert not bool(nbrs.did_buffer_overflow)
    cutoff = search.r_cutoff
    assert cutoff >= 2.0 * h  # covers the M4 support of the largest h
    assert _list_pairs(nbrs, pos, box, cutoff) == _brute_pairs(pos, box, cutoff)
    # After moving the particles (inside the skin and beyond it) the update still finds
    # every pair.
    for scale in (0.2 * search.settings.skin * cutoff, 3.0 * cutoff):
        moved = np.mod(pos + rng.normal(0, scale, pos.shape), box)
        nb2 = jax.jit(search.update)(jnp.asarray(moved), nbrs)
        if bool(nb2.did_buffer_overflow):
            nb2 = search.allocate(jnp.asarray(moved))
        assert _list_pairs(nb2, moved, box, cutoff) == _brute_pairs(moved, box, cutoff)


def test_overflow_is_flagged():
    physics = Physics(dim=2, box=(1.0, 1.0))
    rng = np.random.default_rng(0)
    pos = rng.uniform(0, 1, (400, 2))
    search = make_neighbor_search(physics, 0.03)
    nbrs = search.allocate(jnp.asarray(pos))
    packed = np.mod(0.5 + 0.1 * (pos - 0.5), 1.0)  # squeeze everything into a small patch
    assert bool(search.update(jnp.asarray(packed), nbrs).did_buffer_overflow)


def _lattice(dim, n, dx, offset=0.5):
    axes = [(np.arange(n) + offset) * dx] * dim
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, dim)


def _density(pos, mass, h, physics):
    search = make_neighbor_search(physics, float(np.max(h)))
    nbrs = search.allocate(jnp.asarray(pos))
    disp, _ = make_space(physics)
    pairs = pair_geometry(jnp.asarray(pos), nbrs.idx, disp)
    return compute_density(pairs, jnp.asarray(mass), jnp.asarray(h), physics)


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
    from jaxsph.integrate import prepare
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
    search = make_neighbor_search(physics, 0.08, NeighborSettings(capacity_multiplier=2.0))
    nbrs = search.allocate(jnp.asarray(pos))
    assert np.any(np.asarray(nbrs.idx) == 64)  # there are padded slots
    disp, _ = make_space(physics)

    def loss(x, h):
        pairs = pair_geometry(x, nbrs.idx, disp)
        return jnp.sum(compute_density(pairs, jnp.ones(64), h, physics).density ** 2)

    gx, gh = jax.grad(loss, argnums=(0, 1))(jnp.asarray(pos), jnp.full(64, 0.08))
    assert np.all(np.isfinite(np.asarray(gx))) and np.all(np.isfinite(np.asarray(gh)))
    assert np.any(np.asarray(gx) != 0)
