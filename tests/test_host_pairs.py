"""The host's first list, built from k-d-tree queries of a few rows at a time, against every
pair found by brute force; and the list diagnostics counted in pieces."""

from __future__ import annotations

import numpy as np
import pytest

import jaxsph
from jaxsph.neighbors import _host_displacement, _host_pairs, list_stats
from jaxsph.state import Physics


def brute_pairs(physics, pos, reach):
    n = pos.shape[0]
    a, b = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    a, b = a.ravel(), b.ravel()
    keep = a != b
    a, b = a[keep], b[keep]
    d = _host_displacement(physics, pos, a, b)
    inside = np.sum(d * d, axis=1) < np.maximum(reach[a], reach[b]) ** 2
    return a[inside], b[inside]


@pytest.mark.parametrize("boundary", ["periodic", "open"])
@pytest.mark.parametrize("dim", [2, 3])
def test_host_pairs_in_pieces_are_every_pair_once_sorted(dim, boundary):
    rng = np.random.default_rng(dim)
    n = 300
    physics = Physics(dim=dim, box=(1.0,) * dim, boundary=((boundary, boundary),) * dim)
    pos = rng.random((n, dim))
    # reaches over a factor of four: many pairs are found only by the row with the larger
    # reach and must be handed back to the other
    reach = (0.06 if dim == 2 else 0.12) * np.exp(rng.uniform(0, np.log(4.0), n))
    a0, b0 = brute_pairs(physics, pos, reach)
    given_back = np.sum(np.sum(_host_displacement(physics, pos, a0, b0) ** 2, 1)
                        >= reach[a0] ** 2)
    assert given_back > 100  # the case exercises the hand-back
    for rows in (7, 64, n):
        a, b = _host_pairs(physics, pos, reach, rows=rows)
        assert a.dtype == np.int32 and b.dtype == np.int32
        np.testing.assert_array_equal(a, a0)
        np.testing.assert_array_equal(b, b0)


def test_list_stats_counts_the_pairs_inside_the_supports():
    scene = jaxsph.make_scene("sedov", n=32)
    res = jaxsph.run_particles(scene.particles, scene.params, scene.physics, 0.02,
                               chunk_steps=50, save_frames=False)
    search, nbrs = res.search, res.nbrs
    assert search.extra_rows > 0  # the blast's long rows: the extra block is in use
    info = list_stats(search, nbrs, nbrs.h)
    pos = np.asarray(nbrs.position, np.float64)
    h = np.asarray(nbrs.h, np.float64)
    support = scene.physics.kernel_obj.support
    a, b = brute_pairs(scene.physics, pos, support * h)
    assert info["real_mean"] == pytest.approx(a.size / pos.shape[0], rel=1e-12)
    assert info["real_max"] == np.bincount(a).max()
