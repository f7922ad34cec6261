"""Pair geometry on the neighbour list, and the mirror ghosts of reflecting walls.

The physics passes sum over *pair blocks*. The first block is the real one: every particle
``a`` (row) and its listed neighbours ``b``. Walls (SPEC.md section 8) add one block per
mirror image ``T`` (a wall, or two or three walls meeting at an edge or corner): its rows are
the particles near those walls and its columns the ghosts ``T(b)`` of their neighbours and of
themselves. A ghost has its source's m, h, rho, P, e and velocity with the normal components
reversed (free slip); it contributes to the row particle's density and forces and is never
integrated.

Why the real list is enough for the ghosts: for a plane wall, ``|r_a - T(r_b)| >= |r_a - r_b|``
whenever a and b lie on the inner side (the wall-normal component of the mirrored distance
is ``d_a + d_b >= |d_a - d_b|``, d the distances to the plane), so every ghost inside a's
support is the ghost of a listed neighbour of a, or of a itself. The same holds for each
plane of an edge or corner image.

Where ``search.compact`` is set (flows with a wide range of h; see :mod:`jaxsph.neighbors`),
the real block is instead :func:`compact_block`: the listed pairs inside their own supports
(with the margin for h), gathered at every CALCFORCE into one flat block, one pair a row.

Rows of a ghost block: the particles within reach of every wall of the image, reach being
the largest listing reach (``support * margin * h_b`` at the list's build) over the
particle and its neighbours. They are gathered into a fixed-size buffer of
``search.ghost_capacity[i]`` rows with a mask, rebuilt at every CALCFORCE; more near-wall
particles than rows raise ``GHOSTS_FULL``, and the host re-allocates.

Each real pair's displacement is evaluated from the lower index to the higher one and negated
for the other order, so ``dr_ba == -dr_ab`` bit for bit (the periodic wrap alone is not
exactly antisymmetric in floating point); with symmetric pair terms this makes each real pair
force exactly antisymmetric.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from .boundary import wall_images
from .neighbors import NeighborList, NeighborSearch, make_space
from .state import Physics

GHOSTS_FULL = 8  # more near-wall particles than a ghost block holds
COMPACT_FULL = 32  # more pairs within their supports than the compacted block holds


class PairBlock(eqx.Module):
    """Geometry of one block of pairs.

    Attributes:
        rows: ``[R]`` the row particle of each block row (``None`` for the real block, whose
            rows are all particles in order); padded rows hold ``n`` and are fully masked.
        idx: ``[R, K]`` neighbour (source) indices, clamped to valid indices for gathers.
        dr: ``[R, K, dim]`` ``r_a - r_b`` (``r_a - T(r_b)`` for ghosts); zero where masked.
        r: ``[R, K]`` ``|dr|``, NaN-free in value and gradient (also at r = 0).
        mask: ``[R, K]`` True on real pairs.
        flip: ``[R, dim]`` +1 or -1 per row and axis, the sign applied to the neighbours'
            velocities (ghosts reverse the normal components); None for the real block.
    """

    rows: Array | None
    idx: Array
    dr: Array
    r: Array
    mask: Array
    flip: Array | None = None

    @property
    def all_rows(self) -> bool:
        return self.rows is None

    def row_index(self, n: int) -> Array:
        """``[R]`` row particle indices, clamped (padded rows point at particle 0)."""
        if self.rows is None:
            return jnp.arange(n)
        return jnp.where(self.rows < n, self.rows, 0)

    def gather_rows(self, x: Array) -> Array:
        """The row particles' values of ``x`` (``[n, ...]`` -> ``[R, ...]``)."""
        return x if self.rows is None else x[self.row_index(x.shape[0])]

    def neighbor_velocity(self, velocity: Array) -> Array:
        """``[R, K, dim]`` the neighbours' velocities as this block sees them."""
        vb = velocity[self.idx]
        return vb if self.flip is None else vb * self.flip[:, None, :]

    def scatter(self, total: Array, per_row: Array) -> Array:
        """``total [n, ...]`` plus ``per_row [R, ...]`` added at the block's rows."""
        if self.rows is None:
            return total + per_row
        return total.at[self.rows].add(per_row, mode="drop")

    def scatter_many(self, totals: tuple, per_rows: tuple) -> tuple:
        """:meth:`scatter` of several quantities (``[n]`` or ``[n, k]`` each) in one scatter
        (on the CPU a scatter of ``[R, k]`` costs about what one of ``[R]`` does)."""
        if self.rows is None or len(totals) == 1:
            return tuple(self.scatter(t, v) for t, v in zip(totals, per_rows, strict=True))
        cols = [v.reshape(v.shape[0], -1) for v in per_rows]
        summed = jnp.zeros((totals[0].shape[0], sum(c.shape[1] for c in cols)),
                           cols[0].dtype).at[self.rows].add(jnp.concatenate(cols, axis=1),
                                                            mode="drop")
        out, at = [], 0
        for t, c in zip(totals, cols, strict=True):
            out.append(t + summed[:, at:at + c.shape[1]].reshape(t.shape))
            at += c.shape[1]
        return tuple(out)


class RowChunks(eqx.Module):
    """The real block, evaluated ``chunk`` rows at a time (``Physics.row_chunk``).

    A pass over the real pairs only keeps per-row sums, but evaluated over all n rows at
    once each of its element-wise steps holds an ``[n, K(, dim)]`` array: at 10^6
    particles in 3-D several GB each. Here every pass maps (``lax.map``) over chunks of
    rows, each chunk taking its geometry from the positions and its neighbours' fields by
    gather, so that a pass holds a chunk's intermediates only; the h solve runs each chunk's
    Newton steps on that chunk's geometry. This bounds memory, not time: inside the step's
    loop, on the 32^3 box, a force evaluation took about as long either way (measured here,
    float64: 181 ms over all rows at once, 170-178 ms in chunks of 1024-4096 rows; float32
    116 ms against 135-164 ms). The sums are the same per row; only the order in which XLA
    fuses them can move the last bit.

    ``map(fn)`` calls ``fn`` on each chunk as a :class:`PairBlock` whose ``rows`` are the
    chunk's particles (padded with ``n`` past the last one) and returns its per-row outputs
    for all ``n`` rows in order, so a pass written for a block with rows (a wall's ghosts,
    the long rows' further slots) runs on it unchanged.
    """

    position: Array
    idx: Array
    physics: Physics = eqx.field(static=True)
    chunk: int = eqx.field(static=True)

    rows = None  # all particles, in order
    all_rows = True

    def map(self, fn):
        n, K = self.idx.shape
        B = min(self.chunk, n)
        C = -(-n // B)
        idx = self.idx
        if C * B > n:
            idx = jnp.concatenate([idx, jnp.full((C * B - n, K), n, idx.dtype)])
        rows = jnp.arange(C * B, dtype=jnp.int32).reshape(C, B)
        displacement, _ = make_space(self.physics)

        def one(chunk):
            r, j = chunk
            return fn(pair_geometry(self.position, j, displacement, rows=r))

        out = jax.lax.map(one, (rows, idx.reshape(C, B, K)))
        return jax.tree.map(lambda o: o.reshape((C * B,) + o.shape[2:])[:n], out)

    def scatter_many(self, totals: tuple, per_rows: tuple) -> tuple:
        """``totals`` plus the per-row values of :meth:`map` (one per particle)."""
        return tuple(t + v for t, v in zip(totals, per_rows, strict=True))


def per_row(blk, fn):
    """``fn(blk)``'s per-row values: on each chunk of a :class:`RowChunks`, else at once."""
    return blk.map(fn) if isinstance(blk, RowChunks) else fn(blk)


def sum_rows(blocks, fn, totals: tuple) -> tuple:
    """``totals`` (``[n, ...]`` each) plus, for every block, ``fn(block)``'s per-row values
    (a tuple like ``totals``) added at the block's rows."""
    for blk in blocks:
        totals = blk.scatter_many(totals, per_row(blk, fn))
    return totals


def slot_reduce(sums: tuple, maxes: tuple = ()) -> tuple:
    """Per-row sums of the ``[R, K]`` arrays ``sums`` and maxima of ``maxes`` over the slot
    axis, all in one variadic reduction (``jax.lax.reduce``).

    One reduction for every per-slot term lets XLA fuse the whole pair computation into
    it, each slot's shared intermediates (the kernel at both h, the viscosity) computed
    once; a separate ``jnp.sum`` per output left XLA to write the intermediates they share
    out to memory and read them back in each. Measured on the 32^3 box (CALCFORCE, jitted,
    medians of 8 alternating calls): float64 225 -> 158 ms, float32 119 -> 102 ms.

    The derivative is the plain reductions' (a ``jax.custom_jvp`` whose tangents are
    ``jnp.sum`` and ``jnp.max``'s: a max's tangent split equally among ties, as
    ``jnp.max`` does). JAX's own rule for a variadic reduction goes through a tree of
    slices and pads. Maxima start from -inf (an empty row gives -inf, with a zero
    tangent)."""
    sums, maxes = tuple(sums), tuple(maxes)
    return _slot_reduce(sums, maxes)


@jax.custom_jvp
def _slot_reduce(sums: tuple, maxes: tuple) -> tuple:
    ops = sums + maxes
    ns = len(sums)
    init = tuple(jnp.zeros((), x.dtype) for x in sums) + tuple(
        jnp.full((), -jnp.inf, x.dtype) for x in maxes)

    def combine(x, y):
        return tuple(x[i] + y[i] if i < ns else jnp.maximum(x[i], y[i])
                     for i in range(len(ops)))

    return tuple(jax.lax.reduce(ops, init, combine, (1,)))


@_slot_reduce.defjvp
def _slot_reduce_jvp(primals, tangents):
    sums, maxes = primals
    d_sums, d_maxes = tangents
    out = _slot_reduce(sums, maxes)
    d_out = tuple(jnp.sum(d, axis=1) for d in d_sums) + tuple(
        jax.jvp(lambda x: jnp.max(x, axis=1), (x,), (dx,))[1] if x.shape[1]
        else jnp.zeros(x.shape[:1] + x.shape[2:], x.dtype)
        for x, dx in zip(maxes, d_maxes, strict=True))
    return out, d_out


def safe_norm(dr: Array) -> Array:
    """|dr| over the last axis with the double-``where`` guard: zero value and gradient at 0."""
    r2 = jnp.sum(dr * dr, axis=-1)
    ok = r2 > 0
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, r2, 1.0)), 0.0)


def pair_geometry(position: Array, idx: Array, displacement,
                  rows: Array | None = None) -> PairBlock:
    """A real block: rows ``rows`` (all particles if None) and their neighbours ``idx``."""
    n, dim = position.shape
    i = (jnp.arange(n) if rows is None else rows)[:, None]
    mask = (idx < n) & (i < n)
    j = jnp.where(mask, idx, 0)
    ic = jnp.where(i < n, i, 0)
    lower = (ic < j)[..., None]
    xi = jnp.broadcast_to(position[ic], (ic.shape[0], j.shape[1], dim))
    xj = position[j]
    d = displacement(jnp.where(lower, xi, xj), jnp.where(lower, xj, xi))
    dr = jnp.where(lower, d, -d)
    dr = jnp.where(mask[..., None], dr, 0.0)
    return PairBlock(rows=rows, idx=j, dr=dr, r=safe_norm(dr), mask=mask)


def neighbors_of(nbrs: NeighborList, rows: Array) -> Array:
    """``[R, K + K2]`` the listed neighbours of ``rows`` (both blocks; ``n`` where empty)."""
    n = nbrs.idx.shape[0]
    rows_c = jnp.where(rows < n, rows, 0)
    main = nbrs.idx[rows_c]
    M = nbrs.extra_rows.shape[0]
    if M == 0:
        return main
    where = jnp.full(n, M, jnp.int32).at[nbrs.extra_rows].set(jnp.arange(M, dtype=jnp.int32),
                                                              mode="drop")
    more = jnp.concatenate([nbrs.extra_idx, jnp.full((1, nbrs.extra_idx.shape[1]), n,
                                                     nbrs.extra_idx.dtype)])
    return jnp.concatenate([main, more[where[rows_c]]], axis=1)


def _reach(search: NeighborSearch, nbrs: NeighborList) -> Array:
    """``[n]`` the largest support (with margin) over each particle and its neighbours."""
    hr = search.physics.kernel_obj.support * nbrs.margin * nbrs.h
    n = hr.shape[0]
    ext = jnp.concatenate([hr, jnp.zeros(1, hr.dtype)])
    out = jnp.maximum(hr, jnp.max(ext[jnp.minimum(nbrs.idx, n)], axis=1))
    if nbrs.extra_rows.shape[0]:
        more = jnp.max(ext[jnp.minimum(nbrs.extra_idx, n)], axis=1)
        out = out.at[nbrs.extra_rows].max(more, mode="drop")
    return out


def _near(position: Array, reach: Array, image) -> Array:
    near = jnp.ones(position.shape[0], bool)
    for w in image:
        near = near & (jnp.abs(position[:, w.axis] - w.plane) < reach)
    return near


def ghost_block(position: Array, nbrs: NeighborList,
                search: NeighborSearch) -> tuple[PairBlock | None, Array]:
    """``(block, overflow)``: the ghost rows of every wall image in one block.

    Each image fills its own ``search.ghost_capacity[i]`` rows (``GHOSTS_FULL`` if more
    particles are near its walls); the rows of all images are stacked, each with its own
    velocity flip, so that the physics sees one ghost block however many walls there are.
    """
    physics = search.physics
    images = wall_images(physics.boundary, physics.box)
    if not images:
        return None, jnp.asarray(0, jnp.int32)
    n, dim = position.shape
    displacement, _ = make_space(physics)
    reach = _reach(search, nbrs)
    rows_all, mirrored_all, flips = [], [], []
    overflow = jnp.asarray(0, jnp.int32)
    for image, cap in zip(images, search.ghost_capacity, strict=True):
        near = _near(position, reach, image)
        overflow = overflow | jnp.where(jnp.sum(near) > cap, GHOSTS_FULL, 0)
        rows = jnp.nonzero(near, size=cap, fill_value=n)[0].astype(jnp.int32)
        rows_c = jnp.where(rows < n, rows, 0)
        cols = jnp.concatenate([neighbors_of(nbrs, rows), rows_c[:, None]], axis=1)
        mirrored = position[jnp.where(cols < n, cols, 0)]
        flip = np.ones(dim)
        for w in image:
            mirrored = mirrored.at[..., w.axis].set(2.0 * w.plane - mirrored[..., w.axis])
            flip[w.axis] = -1.0
        rows_all.append((rows, cols))
        mirrored_all.append(mirrored)
        flips.append(np.broadcast_to(flip, (cap, dim)))
    rows = jnp.concatenate([r for r, _ in rows_all])
    cols = jnp.concatenate([c for _, c in rows_all])
    mirrored = jnp.concatenate(mirrored_all)
    mask = (cols < n) & (rows[:, None] < n)
    rows_c = jnp.where(rows < n, rows, 0)
    dr = displacement(position[rows_c][:, None, :], mirrored)
    dr = jnp.where(mask[..., None], dr, 0.0)
    flip = jnp.asarray(np.concatenate(flips), position.dtype)
    return PairBlock(rows=rows, idx=jnp.where(mask, cols, 0), dr=dr, r=safe_norm(dr),
                     mask=mask, flip=flip), overflow


def first_true(mask: Array, size: int) -> Array:
    """``[size]`` the indices where the 1-D ``mask`` is True, in order, then
    ``mask.shape[0]`` (``jnp.nonzero(mask, size=size)`` with that fill, by a running count
    and one scatter; measured here over the 683k slots of Sedov 104^2's list, 2.7 ms
    against 13 ms)."""
    S = mask.shape[0]
    at = jnp.cumsum(mask, dtype=jnp.int32) - 1
    slot = jnp.where(mask & (at < size), at, size)
    return jnp.full(size + 1, S, jnp.int32).at[slot].set(
        jnp.arange(S, dtype=jnp.int32), mode="drop")[:size]


def compact_reach(search: NeighborSearch, nbrs: NeighborList) -> Array:
    """``[n]`` the reach a compacted pair must lie within: ``support * m_a * h_a`` at the
    list's build (no skin), which bounds each support until the integrator flags an h that
    outgrew its margin (``H_BEYOND_LIST``)."""
    return jax.lax.stop_gradient(search.physics.kernel_obj.support * nbrs.margin * nbrs.h)


def compact_block(position: Array, nbrs: NeighborList,
                  search: NeighborSearch) -> tuple[PairBlock, Array]:
    """``(block, overflow)``: the listed pairs that lie within their own supports now, as
    one flat block of ``search.compact`` pairs (rows ``a [P]``, one neighbour each).

    The list holds every pair that may enter a support before the next build (its skin, the
    room for h to grow, and each block's padding), on a blast three to five times the pairs
    inside one. The physics passes then run on these pairs only: ``r_ab < max(c_a, c_b)``,
    ``c`` from :func:`compact_reach`, taken at every CALCFORCE from the current positions.
    More such pairs than ``search.compact`` raise ``COMPACT_FULL``.
    """
    n = position.shape[0]
    displacement, _ = make_space(search.physics)
    K = nbrs.idx.shape[1]
    rows = [jnp.arange(n * K, dtype=jnp.int32) // K]
    cols = [nbrs.idx.reshape(-1)]
    if nbrs.extra_rows.shape[0]:
        K2 = nbrs.extra_idx.shape[1]
        rows.append(jnp.repeat(nbrs.extra_rows, K2))
        cols.append(nbrs.extra_idx.reshape(-1))
    rows = jnp.concatenate(rows).astype(jnp.int32)
    cols = jnp.concatenate(cols).astype(jnp.int32)
    # Which slots to keep (no gradient: an integer choice) ...
    x = jax.lax.stop_gradient(position)
    reach = compact_reach(search, nbrs)
    ok = (rows < n) & (cols < n)
    rc, cc = jnp.where(rows < n, rows, 0), jnp.where(cols < n, cols, 0)
    d = displacement(x[rc], x[cc])
    lim = jnp.maximum(reach[rc], reach[cc])
    inside = ok & (jnp.sum(d * d, axis=-1) < lim * lim)
    size = search.compact
    overflow = jnp.where(jnp.sum(inside) > size, COMPACT_FULL, 0).astype(jnp.int32)
    sel = first_true(inside, size)
    pad = jnp.full(1, n, jnp.int32)
    a = jnp.concatenate([rows, pad])[sel]
    b = jnp.concatenate([cols, pad])[sel]
    # ... and their geometry from the positions, so that a gradient's intermediates are
    # those of the kept pairs only.
    return pair_geometry(position, b[:, None], displacement, rows=a), overflow


# Row chunks only where the list holds at least this many slots (a pass's [n, K, dim]
# float64 array: 24 MB), since they bound memory and cost a loop. Below it, a 1-D Sod at
# n = 2880 (5760 particles, 8 slots a row) ran its passes in two chunks of 4096 rows, 8192
# padded, each a loop: 5.7 ms a step.
CHUNK_SLOTS = 1 << 20


def make_pairs(position: Array, nbrs: NeighborList,
               search: NeighborSearch) -> tuple[tuple[PairBlock, ...], Array]:
    """``(blocks, overflow bits)``: the real pairs (the compacted block where
    ``search.compact`` is set; otherwise every row's first K neighbours, in row chunks of
    ``physics.row_chunk`` where there are more particles than that and the list holds at
    least :data:`CHUNK_SLOTS`, then the long rows' further ones), then the ghost block of
    the walls."""
    overflow = jnp.asarray(0, jnp.int32)
    if search.compact:
        blk, overflow = compact_block(position, nbrs, search)
        blocks = [blk]
    else:
        displacement, _ = make_space(search.physics)
        chunk = search.physics.row_chunk
        n, K = nbrs.idx.shape
        if chunk and n > chunk and n * K >= CHUNK_SLOTS:
            blocks = [RowChunks(position, nbrs.idx, search.physics, chunk)]
        else:
            blocks = [pair_geometry(position, nbrs.idx, displacement)]
        if nbrs.extra_rows.shape[0]:
            blocks.append(pair_geometry(position, nbrs.extra_idx, displacement,
                                        nbrs.extra_rows))
    ghosts, ghost_bits = ghost_block(position, nbrs, search)
    overflow = overflow | ghost_bits
    if ghosts is not None:
        blocks.append(ghosts)
    return tuple(blocks), overflow


def count_ghost_rows(search: NeighborSearch, nbrs: NeighborList) -> list[int]:
    """Host: near-wall particles per wall image at the list's own state (for sizing)."""
    physics = search.physics
    images = wall_images(physics.boundary, physics.box)
    if not images:
        return []
    reach = _reach(search, nbrs)
    return [int(np.sum(np.asarray(_near(nbrs.position, reach, im)))) for im in images]
