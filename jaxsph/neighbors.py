"""Neighbour lists whose size follows the real pairs, built on ``jax_md.partition.cell_list``.

SPH needs the pairs with ``r_ab < support * max(h_a, h_b)``. jax-md's own neighbour list has
one global cutoff, so one hot, thin region (a blast's centre, a free surface) would size every
particle's list. This list instead keeps, for every particle, only the pairs within each
pair's own reach:

    include (a, b)  iff  r_ab < max(R_a, R_b),   R_a = support * m_a * (1 + skin) * h_a

where ``h_a`` is the smoothing length when the list was built, ``m_a`` the room left for
its h to grow and ``skin`` the room left for particles to move. ``m_a`` is the base margin
times the particle's growth of h over the last step to the eighth power (capped at 1.1 a
step): a blast's emptying centre or a free surface peeling off, whose h grows by percents a
step, gets room for about four steps between rebuilds, while the rest keeps a tight list.
The list is rebuilt when any particle has moved, relative to the common motion of all, more
than half of its own skin (``skin * support * m_a * h_a / 2``) or its h, one step ahead at
its present rate, would pass ``sqrt(m_a) h_a``; between rebuilds every pair that can enter a
support is listed (the triangle inequality on the two half-skins). A step whose h outgrows
``m_a`` is flagged by the integrator and re-run with a wider base margin.

Candidates come from jax-md's cell list with cells sized for the typical reach; the few
particles whose reach exceeds a cell ("large", e.g. the hot centre of a blast) are handled
apart, in at most two levels: reaches up to 2 cells, whose rows search the 5^dim cells
around them, and the rest, whose rows search a stencil of 1.5 times the largest reach (or
every particle, where that is cheaper); a large row lists its neighbours of its own and
lower levels, and gives each lower one the pair back by transposition, so the list stays
symmetric. A level's rows are searched in batches (a loop with as many trips as the level
has members), so its capacity, which is generous because a blast's hot region keeps
growing, costs memory and no candidate tests; the pairs given back are gathered into a
buffer of their own (``transposed``) before they are ranked. The cell size is chosen on the
host by a cost model (candidates tested per particle, large rows included, plus a fixed
cost per level) from quantiles of the reach.

Allocation (sizing, and the first list) runs on the host with a k-d tree
(``scipy.spatial.cKDTree``), so a new size costs no compilation of its own; the compiled
build, which runs inside the steps, lists the same pairs.

Layout: two dense blocks, so that the slots follow the typical row rather than the
fullest one. ``idx [n, K]`` holds every row's first K pairs; the few rows with more (beside a
blast's hot centre, at a free surface) continue in ``extra_idx [M, K2]``, their particles
listed in ``extra_rows [M]``. ``n`` marks a padded slot or row. K, M and K2 are chosen on
the host to minimise ``n K + M K2`` for the pair counts seen, and every capacity is rounded
up to a few sizes (``2^k * {1, 1.25, 1.5, 1.75}``) so that a re-allocation mostly reuses a
compiled step.

The list holds more than the physics needs: its skin, the margins of growing h and the
blocks' padding (a blast's list holds three to five slots per pair inside a support). Where
the slots exceed twice what the pairs inside their own supports need (``compact``), the
physics passes instead run on those pairs alone, compacted into one flat block at every
CALCFORCE (:func:`jaxsph.pairs.compact_block`; its size ``search.compact`` is chosen here and
grows, like the other buffers, when it fills). Smooth flows keep the dense blocks, which are
faster where rows are long and evenly filled.

Axes follow the boundaries of :mod:`jaxsph.boundary`: periodic axes wrap (minimum image);
open and wall axes use a grid over the particles' bounding box. Positions that leave that box
are still found (jax-md hashes cell indices modulo the grid, so neighbours stay in adjacent
cells); the crowding it causes is caught by the cell-capacity flag and the host re-allocates
over the new bounding box.

1-D lines ("auto") are searched in x order instead: each build sorts the line, and every
row's candidates are the ``window`` particles on either side of it, plus one more each side
that checks nothing was missed (:func:`_window_candidates`); h may vary along the line as it
likes. Measured on Sod (1440 particles, float64): a build took 2.7 ms with cells (each row
tested 360 candidates, for about 6 listed pairs, in a 2-D grid one cell row high, which
``method="cell"`` still uses) and 1.3 ms in a window of 20; the run 1.46 s -> 1.23 s.

``allocate`` runs on the host (it sizes the buffers); ``update`` and ``build`` run anywhere
(jit, vmap, scan). Overflow bits travel in the list and the integrator checks them on the host
after each chunk.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field, replace

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from . import _jaxmd
from ._host import device_array
from ._jaxmd import space  # noqa: F401  (re-exported for users)
from .boundary import make_displacement, make_shift
from .state import Physics

# Overflow bits of a list (8 is GHOSTS_FULL of jaxsph.pairs).
SLOTS_FULL = 1  # a row has more pairs than K + K2
CELLS_FULL = 2  # a cell holds more particles than its capacity
LARGE_FULL = 4  # more large-reach particles than the large set holds
EXTRA_FULL = 16  # more rows than M need slots beyond K
# (32 is COMPACT_FULL of jaxsph.pairs.)


def round_capacity(x: float, minimum: int = 4) -> int:
    """The smallest of ``2^k * {1, 1.25, 1.5, 1.75}`` (k >= 0) that is >= ``x`` and >= minimum."""
    x = max(float(x), float(minimum))
    k = max(0, math.floor(math.log2(x)))
    while True:
        for f in (1.0, 1.25, 1.5, 1.75):
            c = int(round(f * 2**k))
            if c >= x:
                return c
        k += 1


DEFAULT_SKIN = {1: 0.3, 2: 0.1, 3: 0.1}  # NeighborSettings.skin = None, by dimension


@dataclass(frozen=True)
class NeighborSettings:
    """Sizing of the neighbour list.

    Attributes:
        capacity_multiplier: headroom of every buffer over the count at allocation.
        cutoff_margin: room for each particle's h to grow before its pairs must be
            re-listed (the base margin above); a step that outgrows it is re-run with more.
        skin: room for particles to move, as a fraction of each particle's reach. None (the
            default): :data:`DEFAULT_SKIN` for the dimension, 0.3 in 1-D and 0.1 in 2-D and
            3-D (:meth:`for_dim`).
        method: "auto" (in 1-D the sorted window; else a cell list where it fits and the
            system is not tiny), "cell", "window" (1-D only: each particle tests the
            particles next to it in x order, see :func:`_window_candidates`) or "brute"
            (every particle tests every other, O(n^2)).
        blast: the flow is a blast (its hot centre's h grows many-fold while the gas it
            sweeps up crowds the cells): when particles first reach past a cell, every
            buffer is sized for what follows at once, not grown step by step (each
            re-allocation costs a compilation). On a 1-D line, which has no cells, an
            overflowing window and extra block grow twice as fast instead. The blast
            scenes set it (Sedov, Noh and the two blasts between walls).
        compact: "auto", "on" or "off": whether the physics passes run on the listed pairs
            compacted, at every CALCFORCE, to those within their own supports (see
            :func:`jaxsph.pairs.compact_block`). "auto" compacts where the list's slots are
            more than ``COMPACT_WHEN`` times the compacted pairs' buffer (a flow with a wide
            range of h, or a list padded for a few long rows).

    The defaults (margin 1.05, skin 0.1) were measured on the 32^3 box of
    ``benchmarks/bench_box3d.py``. In 1-D the skin is 0.3: a 1-D row is short, so the wider
    skin costs a few slots, and the shocked gas of a tube crosses a tenth of a reach in one
    or two steps. Measured (``jaxsph.run`` on the scene's defaults, float64):

    - Sod, 1940 steps: 645 list builds and one re-allocation (a second compilation) at skin
      0.1, 252 builds and none at 0.3; run 1.70 s -> 1.30 s, compile 6.3 s -> 2.4 s, the
      same L1(rho) to the digits printed. Skin 0.6: 154 builds, 1.37 s; 1.0: 1.9 s.
    - the blast between walls, 9539 steps: 6694 builds at 0.1, 2411 at 0.3; run 10.0 s ->
      5.6 s, L1(rho) equal to 1e-11 relative.
    """

    capacity_multiplier: float = 1.25
    cutoff_margin: float = 1.05
    skin: float | None = None
    method: str = "auto"
    blast: bool = False
    compact: str = "auto"

    def __post_init__(self):
        if not self.capacity_multiplier >= 1.0:
            raise ValueError(f"capacity_multiplier must be >= 1, got {self.capacity_multiplier}")
        if not self.cutoff_margin > 1.0:
            raise ValueError(f"cutoff_margin must be > 1, got {self.cutoff_margin}")
        if self.skin is not None and not self.skin >= 0.0:
            raise ValueError(f"skin must be >= 0, got {self.skin}")
        if self.method not in ("auto", "cell", "window", "brute"):
            raise ValueError(f"method must be 'auto', 'cell', 'window' or 'brute', got "
                             f"{self.method!r}")
        if self.compact not in ("auto", "on", "off"):
            raise ValueError(f"compact must be 'auto', 'on' or 'off', got {self.compact!r}")

    def for_dim(self, dim: int) -> NeighborSettings:
        """These settings with the skin resolved for ``dim`` (:data:`DEFAULT_SKIN` where
        None); :func:`allocate` resolves it, so every search holds a number."""
        return self if self.skin is not None else replace(self, skin=DEFAULT_SKIN[dim])


def make_space(physics: Physics):
    """``(displacement, shift)`` for the boundaries of ``physics``.

    ``displacement(r_a, r_b)`` acts on arrays ``[..., dim]`` (minimum image on periodic
    axes); ``shift(R [n, dim], dR [n, dim])`` moves and wraps the periodic axes into [0, L).
    """
    return (make_displacement(physics.box, physics.boundary, physics.dtype),
            make_shift(physics.box, physics.boundary, physics.dtype))


@dataclass(frozen=True)
class CellGrid:
    """A static cell grid: ``origin`` and ``extent`` per grid axis, ``cells`` per axis.

    For a 1-D line the grid has a second axis one row of 3 cells high (jax-md's cell list
    needs 2 or 3 dimensions) holding every particle at y = 0.
    """

    origin: tuple[float, ...]
    extent: tuple[float, ...]
    cell: float
    cells: tuple[int, ...]
    capacity: int

    @property
    def cell_size(self) -> float:
        return min(e / c for e, c in zip(self.extent, self.cells, strict=True))


class NeighborList(eqx.Module):
    """A neighbour list (two dense blocks) and the state it was built from.

    Attributes:
        idx: ``[n, K]`` every row's first K neighbours, ``n`` on padded slots.
        extra_rows: ``[M]`` the particles whose rows continue past K (``n``: unused).
        extra_idx: ``[M, K2]`` their further neighbours.
        counts: ``[n]`` pairs per row at the last build (for the host's sizing).
        n_large: int32, particles in the large set at the last build.
        position: ``[n, dim]`` positions at the last build.
        h: ``[n]`` smoothing lengths at the last build.
        margin: ``[n]`` each particle's room for h to grow since the last build.
        base_margin: scalar, the margin of a particle whose h does not grow (a traced value,
            so that the driver can widen it without recompiling).
        h_last: ``[n]`` h at the last update (for the growth rate of h).
        overflow: int32 bits (``SLOTS_FULL``, ``CELLS_FULL``, ``LARGE_FULL``,
            ``EXTRA_FULL``); sticky.
        builds: int32, the number of builds so far.

    The pairs are symmetric (b in a's row iff a in b's) unless an overflow bit is set.
    """

    idx: Array
    extra_rows: Array
    extra_idx: Array
    counts: Array
    n_large: Array
    position: Array
    h: Array
    margin: Array
    base_margin: Array
    h_last: Array
    overflow: Array
    builds: Array

    @property
    def did_buffer_overflow(self) -> Array:
        return self.overflow != 0


@dataclass(frozen=True)
class NeighborSearch:
    """Static description of a list: boundaries, sizing and capacities (hashable).

    Use :func:`allocate` on the host to make one from a state, :meth:`update` anywhere.

    Attributes:
        physics: the static physics (dimension, box, boundaries, kernel).
        settings: margin, skin and the capacity multiplier.
        capacity: K, slots of every row.
        grid: the cell grid, or None for the O(n^2) search.
        extra_rows: M, rows that may continue past K (0: none).
        extra_capacity: K2, their further slots.
        large: the levels of the large-reach set, ``(capacity, s)`` each, s increasing: a
            level holds the particles whose reach lies between the previous level's s and
            its own s cell sizes (the first: above one cell, the last: everything above),
            and its rows search (2 s + 1)^dim cells (s = 0: all particles). Empty: none.
        transposed: entries for the pairs that large rows give to lower levels' rows.
        ghost_capacity: per wall image, rows of near-wall particles (see :mod:`jaxsph.pairs`).
        compact: pairs of the compacted block the physics passes run on (0: none; they run
            on the list's blocks).
        window: 1-D only (with ``grid`` None): each row's candidates are the ``window``
            particles on either side of it in x order, and the next one on each side is
            the check that none was missed (0: no window; with ``grid`` None, every
            particle is a candidate).
    """

    physics: Physics
    settings: NeighborSettings
    capacity: int
    grid: CellGrid | None
    extra_rows: int = 0
    extra_capacity: int = 0
    large: tuple[tuple[int, int], ...] = ()
    transposed: int = 0
    ghost_capacity: tuple[int, ...] = field(default=())
    compact: int = 0
    window: int = 0

    @property
    def large_capacity(self) -> int:
        """Slots of the large-reach set, over all its levels."""
        return sum(cap for cap, _ in self.large)

    def radius(self, h: Array, margin) -> Array:
        """Each particle's listing reach ``R = support * margin * (1 + skin) * h``."""
        return self.physics.kernel_obj.support * margin * (1.0 + self.settings.skin) * h

    def needs_rebuild(self, position: Array, h: Array, nbrs: NeighborList) -> Array:
        """True when a particle moved past half its skin or its h, one step ahead at its
        present rate, would pass ``sqrt(m_a)`` times its h at the build.

        Motion is measured relative to a common shift ``u`` (the mid-range of all the
        displacements): a pair's distance changes by at most ``|d_a - d_b| <= |d_a - u| +
        |d_b - u|`` for any ``u``, so the half-skin argument holds unchanged, and a flow
        advected as a whole (a moving square, a shear layer's mean) does not rebuild."""
        if self.physics.pair_kernels == "native":  # one pass, not several over [n, dim]
            from . import native

            return native.needs_rebuild(
                position, h, nbrs,
                0.5 * self.settings.skin * self.physics.kernel_obj.support, self.physics)
        disp, _ = make_space(self.physics)
        d = disp(position, nbrs.position)
        d = d - 0.5 * (jnp.max(d, axis=0, keepdims=True) + jnp.min(d, axis=0, keepdims=True))
        moved2 = jnp.sum(d * d, axis=-1)
        half = (0.5 * self.settings.skin * self.physics.kernel_obj.support * nbrs.margin
                * nbrs.h)
        ahead = h * jnp.maximum(h / nbrs.h_last, 1.0)
        grown = ahead > jnp.sqrt(nbrs.margin) * nbrs.h
        return jnp.any(moved2 > half * half) | jnp.any(grown)

    def build(self, position: Array, h: Array, nbrs: NeighborList) -> NeighborList:
        """A fresh list at ``position`` with reaches from ``h`` (jit/vmap-safe)."""
        # The reference state only decides when to rebuild: no gradient flows through it.
        position, h = jax.lax.stop_gradient(position), jax.lax.stop_gradient(h)
        growth = jnp.clip(h / nbrs.h_last, 1.0, 1.1)
        margin = nbrs.base_margin * growth**8  # room for about four steps at this rate
        out = _build(self, position, h, margin)
        return NeighborList(idx=out["idx"], extra_rows=out["extra_rows"],
                            extra_idx=out["extra_idx"], counts=out["counts"],
                            n_large=out["n_large"], position=position, h=h, margin=margin,
                            base_margin=nbrs.base_margin, h_last=h,
                            overflow=(nbrs.overflow | out["bits"]).astype(jnp.int32),
                            builds=(nbrs.builds + 1).astype(jnp.int32))

    def update(self, position: Array, h: Array, nbrs: NeighborList) -> NeighborList:
        """Rebuild ``nbrs`` if :meth:`needs_rebuild`, else return it (jit/vmap/scan-safe)."""
        kept = eqx.tree_at(lambda nb: nb.h_last, nbrs, jax.lax.stop_gradient(h))
        return jax.lax.cond(self.needs_rebuild(position, h, nbrs),
                            lambda: self.build(position, h, nbrs), lambda: kept)


# ----------------------------------------------------------------------------- building


def _grid_positions(grid: CellGrid, position: Array) -> Array:
    origin = jnp.asarray(grid.origin[: position.shape[1]], position.dtype)
    local = position - origin[None, :]
    if len(grid.extent) > position.shape[1]:  # 1-D line in a 2-D grid
        local = jnp.concatenate([local, jnp.zeros_like(local)], axis=1)
    return local


def _cell_list(grid: CellGrid, position: Array):
    """jax-md's cell list of ``position`` on ``grid``."""
    fns = _jaxmd.partition.cell_list(np.asarray(grid.extent, np.float64), grid.cell)
    with jax.numpy_rank_promotion("allow"):  # jax-md broadcasts implicitly
        return fns.update(_grid_positions(grid, position), grid.capacity)


def _cell_candidates(grid: CellGrid, position: Array, dim: int,
                     rows: Array | None = None, reach: int = 1,
                     cl=None) -> tuple[Array, Array]:
    """``(candidates [R, S * capacity], overflow)``: the particles in the ``S = (2 reach +
    1)^dim`` cells around each particle of ``rows`` (all particles if None); ``cl``: the
    cell list, if already made."""
    gdim = len(grid.extent)
    if cl is None:
        cl = _cell_list(grid, position)
    cells = jnp.asarray(grid.cells, jnp.int32)
    # Shifts over the physical axes only (the 1-D line's second grid axis stays at 0).
    ranges = [np.arange(-reach, reach + 1)] * dim + [np.zeros(1, int)] * (gdim - dim)
    shifts = np.stack(np.meshgrid(*ranges, indexing="ij"), axis=-1).reshape(-1, gdim)
    own = cl.particle_cell_id if rows is None else cl.particle_cell_id[
        jnp.minimum(rows, position.shape[0] - 1)]
    cell_of = own[:, None, :] + jnp.asarray(shifts, jnp.int32)[None]
    cell_of = jnp.mod(cell_of, cells[None, None, :])
    mult = np.concatenate([[1], np.cumprod(grid.cells[:-1])]).astype(np.int32)
    flat = jnp.sum(cell_of * jnp.asarray(mult)[None, None, :], axis=-1)  # [R, S]
    ids = cl.id_buffer.reshape(-1, grid.capacity)[flat]  # [R, S, capacity]
    return ids.reshape(own.shape[0], -1), cl.did_buffer_overflow


def _line_order(physics: Physics, x: np.ndarray | Array, xp=np):
    """``(order, rank)`` of a 1-D line's particles along x (periodic: on the circle, x
    taken modulo the box); ``xp`` is numpy (host) or jax.numpy (the compiled build)."""
    if physics.boundary[0][0] == "periodic":
        x = xp.mod(x, physics.box[0])
    n = x.shape[0]
    order = xp.argsort(x).astype(xp.int32)
    if xp is np:
        rank = np.empty(n, np.int32)
        rank[order] = np.arange(n, dtype=np.int32)
    else:
        rank = jnp.zeros(n, jnp.int32).at[order].set(jnp.arange(n, dtype=jnp.int32))
    return order, rank


def _window_candidates(search: NeighborSearch, position: Array) -> tuple[Array, Array]:
    """1-D: ``(cand [n, 2 W + 2], outer [2 W + 2])``, every particle's ``W + 1`` nearest
    particles in x order on either side (``W = search.window``; ``n`` past an open end),
    and which columns are the outermost ones (offset ``W + 1``).

    A pair listed within ``max(R_a, R_b)`` is missed only if some outermost candidate lies
    within reach: along a sorted line, if a and c are more than W + 1 apart in order and
    ``r_ac < R_c``, the particle W + 1 places from c towards a is nearer to c than a is, so
    it lies within ``R_c`` too (on a periodic line, along the shorter arc, which holds any
    pair since the reach is below half the box). The build flags that as ``CELLS_FULL``.
    Rows are in particle order; each row's candidates run outward in x.
    """
    n = position.shape[0]
    W = search.window
    order, rank = _line_order(search.physics, position[:, 0], jnp)
    offsets = np.concatenate([np.arange(-W - 1, 0), np.arange(1, W + 2)]).astype(np.int32)
    at = rank[:, None] + jnp.asarray(offsets)[None, :]
    if search.physics.boundary[0][0] == "periodic":
        # at lies in [-W - 1, n + W] and the window is below n: one wrap either way (an
        # integer remainder here cost 0.6 ms a build at n = 1440, a third of it)
        cand = order[jnp.where(at < 0, at + n, jnp.where(at >= n, at - n, at))]
    else:
        cand = jnp.where((at >= 0) & (at < n), order[jnp.clip(at, 0, n - 1)], n)
    return cand, np.abs(offsets) == W + 1


def _window_need(physics: Physics, pos: np.ndarray, a: np.ndarray, b: np.ndarray) -> int:
    """Host: the largest distance in x order (on the circle where periodic) of the pairs
    ``(a, b)`` of a 1-D line: the window they need."""
    if a.size == 0:
        return 1
    n = pos.shape[0]
    _, rank = _line_order(physics, np.asarray(pos, np.float64)[:, 0])
    d = np.abs(rank[a].astype(np.int64) - rank[b])
    if physics.boundary[0][0] == "periodic":
        d = np.minimum(d, n - d)
    return int(d.max())


def _select(search: NeighborSearch, position: Array, reach: Array, rows: Array,
            cand: Array) -> Array:
    """``[R, C]`` True where candidate ``cand`` of row ``rows`` lies within max(R_a, R_b)."""
    n = position.shape[0]
    disp, _ = make_space(search.physics)
    rows_c = jnp.minimum(rows, n - 1)
    cand_c = jnp.minimum(cand, n - 1)
    d = disp(position[rows_c][:, None, :], position[cand_c])
    r2 = jnp.sum(d * d, axis=-1)
    lim = jnp.maximum(reach[rows_c][:, None], reach[cand_c])
    return (cand < n) & (cand != rows[:, None]) & (rows[:, None] < n) & (r2 < lim * lim)


def _kth(running: Array, cand: Array, start: int, width: int, n: int) -> Array:
    """``[R, width]``: each row's valid candidates of ranks ``start .. start + width - 1``
    (``n`` past the row's count), given the running count of valid ones along the row."""
    q = jnp.arange(start + 1, start + width + 1, dtype=running.dtype)
    at = jax.vmap(lambda row: jnp.searchsorted(row, q, side="left"))(running)
    C = cand.shape[1]
    got = jnp.take_along_axis(cand, jnp.minimum(at, C - 1), axis=1)
    return jnp.where(at < C, got, n).astype(jnp.int32)


# Rows of at most this many candidates (the 1-D window's) are compacted by one sort of
# their column numbers instead of a running count and a search: the same entries, and a
# program that compiles faster (measured on Sod's chunk, see :func:`_sorted_columns`).
SORT_ROWS_UPTO = 64


def _sorted_columns(ok: Array) -> Array:
    """``[R, C]``: each row's columns where ``ok``, in order, then ``C``. Ranks ``start ..
    start + width - 1`` of :func:`_kth` are its columns ``start .. start + width - 1``.

    For a narrow row (the 1-D window: 42 candidates) this one sort is cheaper to compile
    than the running count (a reduce-window) and the search (a while loop), and as fast."""
    C = ok.shape[1]
    return jnp.sort(jnp.where(ok, jnp.arange(C, dtype=jnp.int32), C), axis=1)


def _kth_sorted(cols: Array, cand: Array, start: int, width: int, n: int) -> Array:
    """:func:`_kth` from :func:`_sorted_columns` ``cols`` of the same rows."""
    C = cand.shape[1]
    cols = cols[:, start:start + width]
    if cols.shape[1] < width:  # fewer candidates than ranks asked for: the rest is empty
        cols = jnp.pad(cols, ((0, 0), (0, width - cols.shape[1])), constant_values=C)
    got = jnp.take_along_axis(cand, jnp.minimum(cols, C - 1), axis=1)
    return jnp.where(cols < C, got, n).astype(jnp.int32)


def _indices_where(mask: Array, size: int) -> Array:
    """``[size]`` the indices where the 1-D ``mask`` is True, in order, then
    ``mask.shape[0]``: ``jnp.nonzero(mask, size=size, fill_value=n)``, by one sort. The
    build's few such sets (long rows, large-reach members) compile in a fraction of
    ``nonzero``'s time (measured alone: 0.05-0.07 s against 0.35-0.49 s, at 1440 to 10^6
    entries), at a cost in run time that only 10^6 particles notice (31 ms against 11 ms a
    build, which there takes seconds)."""
    n = mask.shape[0]
    key = jnp.where(mask, jnp.arange(n, dtype=jnp.int32), n)
    if size > n:
        key = jnp.concatenate([key, jnp.full(size - n, n, jnp.int32)])
    return jnp.sort(key)[:size]


def _transposed(large: Array, ok: Array, cand: Array, offset: Array, n: int, size: int):
    """``(entries, count, full)``: entries giving each candidate ``a`` of a large row ``b``
    (where ``ok``) the pair (a, b), ranked after the row's own ``offset`` pairs.

    The valid ones are first gathered into ``size`` entries (``full`` if there are more),
    then ranked in the order of one sort by ``a`` (of packed ``a T + t`` keys: on the CPU
    much faster than a stable argsort).
    """
    flat = ok.reshape(-1)
    at = jnp.cumsum(flat, dtype=jnp.int32) - 1
    full = at[-1] >= size
    slot = jnp.where(flat & (at < size), at, size)
    a = jnp.full(size + 1, n, jnp.int32).at[slot].set(cand.reshape(-1).astype(jnp.int32))[:size]
    b = jnp.full(size + 1, n, jnp.int32).at[slot].set(
        jnp.broadcast_to(large[:, None], ok.shape).reshape(-1))[:size]
    T = size
    key = jnp.sort(a.astype(jnp.int64) * T + jnp.arange(T, dtype=jnp.int64))
    order = (key % T).astype(jnp.int32)
    sa = (key // T).astype(jnp.int32)
    pos = jnp.arange(T, dtype=jnp.int32)
    start = jnp.concatenate([jnp.ones(1, bool), sa[1:] != sa[:-1]])
    first = jax.lax.cummax(jnp.where(start, pos, 0))
    rank = jnp.zeros_like(a).at[order].set(pos - first)
    valid = a < n
    ac = jnp.minimum(a, n - 1)
    count = jnp.zeros(n, jnp.int32).at[ac].add(valid.astype(jnp.int32))
    return (ac, b, jnp.where(valid, offset[ac] + rank, 0), valid), count, full


# Rows of a large-reach level are searched in batches of this many, and only as many
# batches as the level has members: its capacity (generous, so that a growing blast does
# not re-allocate at every step) costs memory but no candidate tests.
_LEVEL_BATCH = 32


def _level_rows(search: NeighborSearch, position: Array, reach: Array, cl, large: Array,
                count: Array, s: int, allowed: Array, width: int) -> tuple[Array, Array]:
    """``(cand [L, width], count [L])``: the listed neighbours of the level's rows ``large``
    (``[L]``, the ``count`` members first, then ``n``), each row compacted to its first
    ``width`` pairs in candidate order, and each row's number of pairs. Candidates are the
    ``(2 s + 1)^dim`` cells around the row (every particle if ``s == 0``), restricted to
    ``allowed [n + 1]`` (the levels this row lists directly)."""
    n, dim = position.shape
    L = large.shape[0]
    B = min(_LEVEL_BATCH, L)
    batches = -(-L // B)
    padded = jnp.concatenate([large, jnp.full(batches * B - L, n, jnp.int32)])
    everyone = jnp.arange(n, dtype=jnp.int32)

    def batch(i, carry):
        out, counts = carry
        at = (i * B).astype(jnp.int32)
        rows = jax.lax.dynamic_slice(padded, (at,), (B,))
        if s:
            cand, _ = _cell_candidates(search.grid, position, dim, rows, s, cl=cl)
        else:
            cand = jnp.broadcast_to(everyone[None, :], (B, n))
        ok = _select(search, position, reach, rows, cand) & allowed[cand]
        kept = _kth(jnp.cumsum(ok, axis=1, dtype=jnp.int32), cand, 0, width, n)
        out = jax.lax.dynamic_update_slice(out, kept, (at, jnp.int32(0)))
        counts = jax.lax.dynamic_update_slice(counts, jnp.sum(ok, axis=1, dtype=jnp.int32),
                                              (at,))
        return out, counts

    trips = (jnp.minimum(count, L).astype(jnp.int32) + B - 1) // B
    init = (jnp.full((batches * B, width), n, jnp.int32), jnp.zeros(batches * B, jnp.int32))
    out, counts = jax.lax.fori_loop(0, trips, batch, init)
    return out[:L], counts[:L]



# The build tests every row's candidates at once up to this many (n times 3^dim times the
# cell capacity), and in row chunks beyond. All at once it holds several arrays of that
# many entries (a displacement each: 24 bytes an entry in float64); in chunks it is slower
# inside the step's loop (measured on the 32^3 box, 10.6 M candidates: a rebuild took
# 0.36 s at once, 0.49 s in chunks of 4096 rows).
_BUILD_AT_ONCE = 1 << 24


def _row_chunks(small, n: int, K: int, width: int, chunk: int) -> tuple[Array, Array]:
    """``(counts [n], idx [n, K])`` of the small rows: ``small(rows) -> (ok, cand)`` with
    ``width`` candidates a row, each row's first K valid candidates in candidate order,
    ``chunk`` rows at a time (``Physics.row_chunk``) where there are more than
    :data:`_BUILD_AT_ONCE` candidates, else all at once."""

    def rows_of(r):
        ok, cand = small(r)
        return (jnp.sum(ok, axis=1, dtype=jnp.int32),
                _kth(jnp.cumsum(ok, axis=1, dtype=jnp.int32), cand, 0, K, n))

    if not chunk or n <= chunk or n * width <= _BUILD_AT_ONCE:
        return rows_of(jnp.arange(n, dtype=jnp.int32))
    C = -(-n // chunk)
    rows = jnp.arange(C * chunk, dtype=jnp.int32).reshape(C, chunk)
    counts, idx = jax.lax.map(rows_of, rows)
    return counts.reshape(-1)[:n], idx.reshape(-1, K)[:n]


def _level_of(search: NeighborSearch, reach, xp=np):
    """Each particle's level (0: small, j + 1: level j of ``search.large``) from its
    reach; ``xp`` is numpy (host sizing) or jax.numpy (the compiled build), which assign
    them alike."""
    lev = xp.zeros(reach.shape[0], xp.int32)
    if search.grid is None or not search.large:
        return lev
    cs = lo = search.grid.cell_size
    for j, (_, s) in enumerate(search.large):
        last = j == len(search.large) - 1 or not s
        member = (reach > lo) if last else (reach > lo) & (reach <= s * cs)
        lev = xp.where(member, j + 1, lev)
        if last:
            break
        lo = s * cs
    return lev


def _build(search: NeighborSearch, position: Array, h: Array, margin) -> dict:
    """The list at ``position`` and ``h``: ``idx``, ``extra_rows``, ``extra_idx``,
    ``counts`` (pairs per row), ``n_large`` and the overflow ``bits``.

    Small rows take the particles of their 3^dim cells (large ones excluded); each large
    particle's row takes those of the ``(2 s + 1)^dim`` cells around it (``s`` of its level
    in ``search.large``; every particle if 0), and its small neighbours get it back by
    transposition, so the list stays symmetric.
    """
    n, dim = position.shape
    reach = search.radius(h, margin)
    rows = jnp.arange(n, dtype=jnp.int32)
    bits = jnp.asarray(0, jnp.int32)
    grid = search.grid
    K, M, K2 = search.capacity, search.extra_rows, search.extra_capacity
    n_large = jnp.asarray(0, jnp.int32)
    entries, own = [], None
    if grid is None:
        if search.window:
            cand, outer = _window_candidates(search, position)
        else:
            cand = jnp.broadcast_to(rows[None, :], (n, n))
        ok = _select(search, position, reach, rows, cand)
        if search.window:  # an outermost candidate within reach: the window is too short
            bits = bits | jnp.where(jnp.any(ok[:, outer]), CELLS_FULL, 0)
        counts = jnp.sum(ok, axis=1, dtype=jnp.int32)
        small_rows = (ok, cand)
    else:
        cl = _cell_list(grid, position)
        bits = bits | jnp.where(cl.did_buffer_overflow, CELLS_FULL, 0)
        levels = search.large
        if levels:
            cs = grid.cell_size
            is_large = reach > cs
            n_large = jnp.sum(is_large).astype(jnp.int32)
            flag = jnp.concatenate([is_large, jnp.zeros(1, bool)])
        else:  # a reach past the cells would miss pairs: the host adds a large set
            bits = bits | jnp.where(jnp.any(reach > grid.cell_size), LARGE_FULL, 0)

        def small(r):
            """``(ok, cand)`` of the rows ``r``: their 3^dim cells' particles, the large
            ones left out (they come by transposition)."""
            cand, _ = _cell_candidates(grid, position, dim, rows=r, cl=cl)
            if levels:
                cand = jnp.where(flag[cand], n, cand)
            ok = _select(search, position, reach, r, cand)
            if levels:
                ok = ok & ~flag[jnp.minimum(r, n)][:, None]
            return ok, cand

        if search.physics.pair_kernels == "native" and not levels:
            from . import native

            counts, idx = native.list_rows(position, reach, cl.particle_cell_id,
                                           cl.id_buffer, grid.capacity, grid.cells, K,
                                           search.physics, grid.origin, grid.extent)
        else:
            counts, idx = _row_chunks(small, n, K, 3 ** dim * grid.capacity,
                                      search.physics.row_chunk)
        small_rows = small
        if levels:
            # Level of every particle (0: small, j + 1: level j; padding: past all). A row
            # of level j lists its candidates of levels <= j + 1 directly and gives the pair
            # to those of lower levels by transposition (a lower level's stencil may not
            # reach it).
            own_level = _level_of(search, reach, jnp)
            members = [own_level == j + 1 for j in range(len(levels))]
            lev = jnp.concatenate([own_level, jnp.full(1, len(levels) + 1, jnp.int32)])
            larges, lcands, lcounts, lrank = [], [], [], []
            for j, ((cap, s), member) in enumerate(zip(levels, members, strict=True)):
                members_j = jnp.sum(member)
                bits = bits | jnp.where(members_j > cap, LARGE_FULL, 0)
                large = _indices_where(member, cap)
                if s and j == len(members) - 1:
                    too_far = jnp.any((large < n) & (reach[jnp.minimum(large, n - 1)]
                                                     > s * cs))
                    bits = bits | jnp.where(too_far, LARGE_FULL, 0)
                lcand, lcount = _level_rows(search, position, reach, cl, large, members_j,
                                            s, lev <= j + 1, K + K2)
                lcounts.append(lcount)
                larges.append(large)
                lrank.append(jnp.full(cap, j + 1, jnp.int32))
                lcands.append(lcand)
            large = jnp.concatenate(larges)
            # A large row's transposed pairs come after its own (and add to its count).
            counts = counts.at[large].set(jnp.concatenate(lcounts), mode="drop")
            own = (large, jnp.concatenate(lcands))
            lower = (own[1] < n) & (lev[own[1]] < jnp.concatenate(lrank)[:, None])
            trans, tc, t_full = _transposed(large, lower, own[1], counts, n,
                                            search.transposed)
            bits = bits | jnp.where(t_full, LARGE_FULL, 0)
            entries.append(trans)
            counts = counts + tc
    bits = bits | jnp.where(jnp.max(counts) > K + K2, SLOTS_FULL, 0)
    out = {"counts": counts, "n_large": n_large}
    # Small rows: their own pairs come first in each row, in candidate order, read off the
    # running count of each row (a gather: much cheaper here than scattering every
    # candidate). Large rows and transposed pairs are few: they are scattered on top.
    narrow = grid is None and small_rows[1].shape[1] <= SORT_ROWS_UPTO
    if grid is None:
        ok, cand = small_rows
        if narrow:
            cols = _sorted_columns(ok)
            idx = _kth_sorted(cols, cand, 0, K, n)
        else:
            running = jnp.cumsum(ok, axis=1, dtype=jnp.int32)
            idx = _kth(running, cand, 0, K, n)
    long_rows = counts > K
    bits = bits | jnp.where(jnp.sum(long_rows) > M, EXTRA_FULL, 0)
    if own is not None:  # the large rows' own pairs, already compacted in rank order
        idx = idx.at[own[0]].set(own[1][:, :K], mode="drop")
    if entries:
        er, ec, ek, ev = (jnp.concatenate(x) for x in zip(*entries, strict=True))
        er = jnp.minimum(er, n - 1)
        idx = jnp.concatenate([idx, jnp.full((n, 1), n, jnp.int32)], axis=1)
        idx = idx.at[er, jnp.where(ev & (ek < K), ek, K)].set(ec.astype(jnp.int32))[:, :K]
    if M:
        extra_rows = _indices_where(long_rows, M)
        rows_c = jnp.minimum(extra_rows, n - 1)
        if narrow:
            extra_idx = _kth_sorted(cols[rows_c], cand[rows_c], K, K2, n)
        elif grid is None:
            extra_idx = _kth(running[rows_c], cand[rows_c], K, K2, n)
        else:  # the long rows' candidates again (they are few)
            ok_e, cand_e = small_rows(rows_c)
            extra_idx = _kth(jnp.cumsum(ok_e, axis=1, dtype=jnp.int32), cand_e, K, K2, n)
        extra_idx = jnp.where((extra_rows < n)[:, None], extra_idx, n)
        where = jnp.full(n + 1, M, jnp.int32).at[extra_rows].set(
            jnp.arange(M, dtype=jnp.int32), mode="drop")
        if own is not None:
            extra_idx = extra_idx.at[where[own[0]]].set(own[1][:, K:], mode="drop")
        if entries:
            slot = ek - K
            keep = ev & (slot >= 0) & (slot < K2) & (where[er] < M)
            extra_idx = jnp.concatenate([extra_idx, jnp.full((M, 1), n, jnp.int32)], axis=1)
            extra_idx = jnp.concatenate([extra_idx, jnp.full((1, K2 + 1), n, jnp.int32)])
            extra_idx = extra_idx.at[jnp.where(keep, where[er], M),
                                     jnp.where(keep, slot, K2)].set(
                ec.astype(jnp.int32))[:M, :K2]
    else:
        extra_rows = jnp.zeros((0,), jnp.int32)
        extra_idx = jnp.zeros((0, 0), jnp.int32)
    out.update(idx=idx, extra_rows=extra_rows, extra_idx=extra_idx, bits=bits)
    return out


# ----------------------------------------------------------------------------- allocation


def _occupancy(local: np.ndarray, extent: np.ndarray, cells: np.ndarray) -> int:
    """Largest number of particles in one cell (host; jax-md's hashing, modulo the grid)."""
    size = extent / cells
    ij = np.mod(np.trunc(local / size).astype(np.int64), cells)
    mult = np.concatenate([[1], np.cumprod(cells[:-1])])
    return int(np.bincount(ij @ mult, minlength=int(np.prod(cells))).max())


def _grid_for(physics: Physics, pos: np.ndarray, cell: float, capacity_multiplier: float,
              min_capacity: int = 0) -> CellGrid | None:
    """A grid with cells of at least ``cell``, or None where an axis would have < 3 cells."""
    dim = physics.dim
    origin, extent = [], []
    for k in range(dim):
        if physics.boundary[k][0] == "periodic":
            origin.append(0.0)
            extent.append(float(physics.box[k]))
        else:
            lo, hi = float(pos[:, k].min()), float(pos[:, k].max())
            if physics.boundary[k][0] == "wall":
                lo = min(lo, 0.0)
            if physics.boundary[k][1] == "wall":
                hi = max(hi, float(physics.box[k]))
            pad = max(2.0 * cell, 0.5 * (hi - lo))  # room to move before a re-allocation
            count = max(3, int(math.ceil((hi - lo + 2 * pad) / cell)))
            count = round_capacity(count, 3)  # a few grid sizes, so recompiles are rare
            origin.append(lo - pad)
            extent.append((count + 0.5) * cell)
    if dim == 1:
        origin.append(0.0)
        extent.append(3.5 * cell)
    ext = np.asarray(extent)
    cl = np.floor(ext / cell).astype(np.int64)  # as jax-md's cell_list computes it
    cells = [int(c) for c in cl]
    if min(cells) < 3:
        return None
    local = pos - np.asarray(origin[:dim])[None, :]
    if dim == 1:
        local = np.concatenate([local, np.zeros_like(local)], axis=1)
    occ = _occupancy(local, ext, cl)
    cap = round_capacity(max(occ * capacity_multiplier, occ + 2, min_capacity))
    return CellGrid(origin=tuple(origin), extent=tuple(extent), cell=float(cell),
                    cells=tuple(cells), capacity=cap)


def _large_levels(physics: Physics, grid: CellGrid, reaches: list, n: int,
                  previous: tuple = (), headroom: float = 1.5, minimum: float = 16.0,
                  force: bool = False) -> tuple[tuple[int, int], ...]:
    """``((need, s), ...)``: the levels of the large set for ``reaches`` (one per state).

    At most two: reaches up to 2 cells (stencil 2), and the rest, whose stencil is
    ``headroom`` times the largest reach (never below the previous largest stencil, so that
    lists do not shrink back and forth); a stencil that would wrap onto the grid or test
    more candidates than there are particles becomes "all" (0). ``need`` is twice the most
    particles a level holds over the states, counting (above the first level) those within a
    quarter of its lower bound, which are about to move up; at least ``minimum``. With
    ``force`` there is a large set even if no reach exceeds a cell yet (one did, a step on).
    """
    dim = physics.dim
    cs = grid.cell_size
    cells = [np.asarray(r) / cs for r in reaches]
    top = max(float(c.max()) for c in cells)
    if top <= 1.0 and not (previous or force):
        return ()
    goal = max(headroom * top, max((s for _, s in previous), default=0))
    plan = [2] if goal <= 2 else [2, int(math.ceil(goal))]
    levels, lo = [], 1.0
    for j, s in enumerate(plan):
        fits = 2 * s + 1 <= min(grid.cells[:dim]) and (2 * s + 1) ** dim * grid.capacity < n
        if j and previous and previous[-1][1] == 0:
            fits = False  # the top level searched every particle: it keeps doing so
        last = j == len(plan) - 1 or not fits
        floor = lo / 1.25 if j else lo  # (the first level's floor is the cell itself)
        count = max(int(np.sum((c > floor) & ((c <= s) | last))) for c in cells)
        levels.append((max(2.0 * count, minimum), s if fits else 0))
        if last:
            break
        lo = s
    return tuple(levels)


# A level's fixed cost, in candidate tests: its own compiled code, and the re-allocations
# as its population changes. Measured: Sod 720 (1440 particles, 1-D) took 10 s with cells at
# the largest reach and 20-30 s with levels, whose candidates were fewer; a 2-D blast at
# 10^4 particles gains from them.
_LEVEL_OVERHEAD = 2e5


def _large_cost(levels, grid: CellGrid, n: int, dim: int) -> float:
    """Candidates the large rows test, per particle (with each level's fixed cost)."""
    return sum(cap * (n if s == 0 else (2 * s + 1) ** dim * grid.capacity) + _LEVEL_OVERHEAD
               for cap, s in levels) / n


def _grid_cost(physics: Physics, pos: np.ndarray, reach: np.ndarray, cell: float,
               capacity_multiplier: float):
    """``(cost, grid, large)``: candidates tested per particle with cells of ``cell``
    (small rows' 3^dim cells, plus the large rows' stencils), the grid and the number of
    large-reach particles."""
    grid = _grid_for(physics, pos, cell, capacity_multiplier)
    if grid is None:
        return math.inf, None, 0
    n = pos.shape[0]
    large = int(np.sum(reach > grid.cell_size))
    levels = _large_levels(physics, grid, [reach], n)
    return 3**physics.dim * grid.capacity + _large_cost(levels, grid, n, physics.dim), grid, large


# Cells that hold every particle's reach are this much wider than the largest: room for h
# to grow before a reach crosses them. Without it a near-uniform box whose side is a whole
# number of reaches plus a sliver (64^3 at h = 1.2 dx: cells 0.4 % past the reach) overflowed
# within a few steps, and the re-allocation added a large-reach set (a slower list build
# for 5 % of the particles, the whole run long).
CELL_HEADROOM = 1.03


def _choose_grid(physics: Physics, pos: np.ndarray, reach: np.ndarray,
                 settings: NeighborSettings):
    """``(cost, grid, large)`` minimising the candidates tested per particle (the cells
    holding every reach get ``CELL_HEADROOM``)."""
    best = (math.inf, None, 0)
    qs = np.quantile(reach, [0.5, 0.75, 0.9, 0.95, 0.98, 0.99, 1.0])
    qs = np.where(qs >= qs[-1], qs[-1] * CELL_HEADROOM, qs)
    for q in sorted(set(qs)):
        cand = _grid_cost(physics, pos, reach, float(q), settings.capacity_multiplier)
        if cand[0] < best[0]:
            best = cand
    return best


# Rows per k-d-tree query on the host: the pairs of one query are held as Python lists, so
# the memory of a query grows with its rows (8192 rows of 100 pairs: about 30 MB).
HOST_ROWS = 8192
# Pairs per piece of the host's work on all pairs (displacements, ranks).
_HOST_PAIRS = 1 << 22


def _sorted_unique(a: np.ndarray, b: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Host: the distinct pairs ``(a, b)`` sorted by a then b (a sort, not numpy's hashed
    ``unique``, which is several times slower at these sizes)."""
    key = np.sort(a.astype(np.int64) * n + b)
    if key.size:
        key = key[np.concatenate([[True], key[1:] != key[:-1]])]
    return (key // n).astype(np.int32), (key % n).astype(np.int32)


def _host_pairs(physics: Physics, pos: np.ndarray, reach: np.ndarray,
                rows: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Host: ``(a, b)`` (int32), every ordered pair with ``r_ab < max(R_a, R_b)``, a != b,
    sorted by a then b (a k-d tree, periodic where the box is).

    The rows are queried ``rows`` at a time (default ``HOST_ROWS``), each with its own reach,
    so only the pairs themselves are held whole (8 bytes a pair). A pair that the row with
    the smaller reach does not find (``R_a <= r_ab < R_b``) is found by the other row and
    handed back to it: these few, gathered over all queries, join their rows at the end.
    """
    n, dim = pos.shape
    if dim == 1:
        return _line_pairs(physics, pos, reach)
    from scipy.spatial import cKDTree

    rows = int(rows or HOST_ROWS)
    x = np.array(pos, np.float64)
    reach = np.asarray(reach, np.float64)
    side = []
    for k in range(dim):
        if physics.boundary[k][0] == "periodic":
            L = float(physics.box[k])
            x[:, k] = np.mod(x[:, k], L)
            x[:, k] = np.where(x[:, k] >= L, 0.0, x[:, k])
            side.append(L)
        else:  # no wrap: a box wider than the particles' span plus the reach
            x[:, k] -= x[:, k].min()
            side.append(float(x[:, k].max()) + 2.0 * float(reach.max()) + 1.0)
    tree = cKDTree(x, boxsize=side)
    own, back = [], []
    for r0 in range(0, n, rows):
        r1 = min(r0 + rows, n)
        balls = tree.query_ball_point(x[r0:r1], r=reach[r0:r1], return_sorted=True)
        lens = np.fromiter((len(q) for q in balls), np.int64, r1 - r0)
        a = np.repeat(np.arange(r0, r1, dtype=np.int32), lens)
        b = np.fromiter(itertools.chain.from_iterable(balls), np.int32, int(lens.sum()))
        del balls
        keep = a != b
        a, b = a[keep], b[keep]
        d2 = np.sum(_host_displacement(physics, pos, a, b) ** 2, axis=1)
        ra, rb = reach[a], reach[b]
        inside = d2 < np.maximum(ra, rb) ** 2
        # b's own query may miss a (d2 at or past R_b): hand the pair back to b's row. The
        # relative 1e-9 covers the tree's rounding; a pair found twice is kept once.
        give = inside & (d2 >= (rb * (1.0 - 1e-9)) ** 2)
        back.append((b[give], a[give]))
        own.append((a[inside], b[inside]))
    if not any(t.size for t, _ in back):
        return (np.concatenate([a for a, _ in own]), np.concatenate([b for _, b in own]))
    ta, tb = _sorted_unique(np.concatenate([t for t, _ in back]),
                            np.concatenate([u for _, u in back]), n)
    cut = np.searchsorted(ta, np.arange(0, n + rows, rows))
    out_a, out_b = [], []
    for j in range(len(own)):
        a, b = own[j]
        own[j] = None  # freed as the merged rows are made
        lo, hi = cut[j], cut[j + 1]
        if hi > lo:
            a, b = _sorted_unique(np.concatenate([a, ta[lo:hi]]),
                                  np.concatenate([b, tb[lo:hi]]), n)
        out_a.append(a)
        out_b.append(b)
    return np.concatenate(out_a), np.concatenate(out_b)


def _line_pairs(physics: Physics, pos: np.ndarray, reach: np.ndarray):
    """Host, 1-D: :func:`_host_pairs` by sorting (no k-d tree: importing scipy's costs
    about 0.25 s, more than a 1-D line's whole allocation). Each particle takes the
    particles within its own reach in x order (an interval of the sorted line, widened by
    a relative 1e-9 for rounding, on the circle where periodic); the exact test keeps
    those within ``max(R_a, R_b)``, and every pair found is listed both ways (a pair
    within the larger of its two reaches is found by that particle)."""
    n = pos.shape[0]
    reach = np.asarray(reach, np.float64)
    x = np.asarray(pos, np.float64)[:, 0]
    periodic = physics.boundary[0][0] == "periodic"
    if periodic:
        L = float(physics.box[0])
        x = np.mod(x, L)
    order = np.argsort(x, kind="stable")
    xs = x[order]
    idx = order
    if periodic:  # the line with a copy on either side: intervals that wrap stay contiguous
        xs = np.concatenate([xs - L, xs, xs + L])
        idx = np.concatenate([order, order, order])
    wide = reach * (1.0 + 1e-9)
    lo = np.searchsorted(xs, x - wide, side="left")
    hi = np.searchsorted(xs, x + wide, side="right")
    lens = (hi - lo).astype(np.int64)
    a = np.repeat(np.arange(n, dtype=np.int32), lens)
    start = np.repeat(lo - np.concatenate([[0], np.cumsum(lens)[:-1]]), lens)
    b = idx[start + np.arange(a.size)].astype(np.int32)
    keep = a != b
    a, b = a[keep], b[keep]
    d2 = np.sum(_host_displacement(physics, pos, a, b) ** 2, axis=1)
    inside = d2 < np.maximum(reach[a], reach[b]) ** 2
    a, b = a[inside], b[inside]
    return _sorted_unique(np.concatenate([a, b]), np.concatenate([b, a]), n)


def _host_displacement(physics: Physics, pos: np.ndarray, a: np.ndarray,
                       b: np.ndarray) -> np.ndarray:
    """Host: ``r_a - r_b`` of the pairs ``(a, b)``, the minimum image on periodic axes, as the
    compiled displacement takes it (``mod(d + L/2, L) - L/2``, bit for bit: the mod, slow in
    numpy, runs only where it changes its argument)."""
    x = np.asarray(pos, np.float64)
    d = np.empty((a.size, physics.dim))
    for k in range(physics.dim):
        col = np.ascontiguousarray(x[:, k])
        d[:, k] = col.take(a) - col.take(b)
    return _host_wrap(physics, d)


def _host_wrap(physics: Physics, d: np.ndarray) -> np.ndarray:
    """Host: the differences ``d [P, dim]`` (float64) as minimum images on the periodic axes,
    in place (see :func:`_host_displacement`)."""
    for k in range(physics.dim):
        if physics.boundary[k][0] == "periodic":
            L = float(physics.box[k])
            dk = d[:, k] + 0.5 * L
            out = (dk < 0.0) | (dk >= L)
            dk[out] = np.mod(dk[out], L)
            d[:, k] = dk - 0.5 * L
    return d


def _within(physics: Physics, pos: np.ndarray, a: np.ndarray, b: np.ndarray,
            c: np.ndarray) -> np.ndarray:
    """Host: ``[pairs]`` whether each pair ``(a, b)`` lies within ``max(c_a, c_b)``."""
    d = _host_displacement(physics, pos, a, b)
    lim = np.maximum(c[a], c[b])
    return np.sum(d * d, axis=1) < lim * lim


def _host_compact_count(physics: Physics, pos: np.ndarray, h: np.ndarray, margin: float,
                        a: np.ndarray, b: np.ndarray) -> int:
    """Host: how many of the pairs ``(a, b)`` lie within ``max(c_a, c_b)``, ``c = support *
    margin * h`` (what :func:`jaxsph.pairs.compact_block` keeps of a fresh list)."""
    c = physics.kernel_obj.support * margin * np.asarray(h, np.float64)
    # in pieces: a displacement is 24 bytes a pair
    return sum(int(np.sum(_within(physics, pos, a[s:s + _HOST_PAIRS], b[s:s + _HOST_PAIRS], c)))
               for s in range(0, a.size, _HOST_PAIRS))


# "auto" compacts the pairs for the physics passes where the list's slots exceed the
# compacted buffer by this factor. Measured here (2-D, f64, CALCFORCE on one state): the
# compaction costs about a quarter of a dense pass over the list's slots, and a flat pass
# over short rows (Sedov's ~20 pairs) about what a dense pass costs at twice the slots;
# Sedov 104^2 at a ratio of 2.1 ran in the same time either way, Gresho 48^2 (~160 pairs a
# row) at 1.4 took 58 s compacted against 39 s.
COMPACT_WHEN = 2.0


def _host_list(search: NeighborSearch, a: np.ndarray, b: np.ndarray, n: int):
    """Host: ``(idx, extra_rows, extra_idx, counts)`` of the pairs ``(a, b)`` (sorted by a)
    in the layout of ``search``."""
    K, M, K2 = search.capacity, search.extra_rows, search.extra_capacity
    counts = np.bincount(a, minlength=n).astype(np.int32)
    start = np.concatenate([[0], np.cumsum(counts, dtype=np.int64)[:-1]])
    idx = np.full((n, K), n, np.int32)
    extra_rows = np.full(M, n, np.int32)
    extra_idx = np.full((M, K2 if M else 0), n, np.int32)
    where = np.full(n, M, np.int64)
    if M:
        long_rows = np.nonzero(counts > K)[0][:M]
        extra_rows[:long_rows.size] = long_rows
        where[long_rows] = np.arange(long_rows.size)
    for s in range(0, a.size, _HOST_PAIRS):  # in pieces: the ranks are 8 bytes a pair
        aa, bb = a[s:s + _HOST_PAIRS], b[s:s + _HOST_PAIRS]
        rank = np.arange(s, s + aa.size) - start[aa]
        first = rank < K
        idx[aa[first], rank[first]] = bb[first]
        if M:
            more = (rank >= K) & (rank < K + K2) & (where[aa] < M)
            extra_idx[where[aa[more]], rank[more] - K] = bb[more]
    return idx, extra_rows, extra_idx, counts


def _layout(counts: np.ndarray, mult: float) -> tuple[int, int, int]:
    """``(K, M, K2)`` minimising the slots ``n K + M K2`` for the pair counts seen.

    Every row's count fits (with ``mult`` headroom on the largest); a second block is only
    used where it saves at least a quarter of the slots.
    """
    n = counts.size
    top = round_capacity(max(int(counts.max()), 1) * mult)
    best = (n * top, top, 0, 0)
    for k in sorted({round_capacity(q * mult) for q in np.quantile(counts, [0.5, 0.75, 0.9,
                                                                           0.95, 0.98, 0.99])}):
        if k >= top:
            continue
        m = round_capacity(np.sum(counts > k / mult) * mult + 4)
        if m >= n:
            continue
        k2 = round_capacity(top - k)
        total = n * k + m * k2
        if total < 0.75 * best[0]:
            best = (total, k, m, k2)
    return best[1], best[2], best[3]


def allocate(physics: Physics, position: Array, h: Array,
             settings: NeighborSettings | None = None, *,
             previous: NeighborSearch | None = None, grow: int = 0,
             margin: float | None = None,
             also: tuple = ()) -> tuple[NeighborSearch, NeighborList]:
    """Size a list for ``position`` and ``h`` and build it there (host only).

    Args:
        settings: skin, capacity headroom and method; ``settings.cutoff_margin`` is the
            margin unless ``margin`` is given.
        previous: the search being replaced during a run: its cell size is kept unless
            fresh cells would test far fewer candidates, no capacity shrinks below its own,
            and each full one (bits in ``grow``) at least triples, so that a retried chunk
            cannot fail the same way and the buffers do not oscillate.
        grow: overflow bits of the list being replaced (``SLOTS_FULL``, ``CELLS_FULL``,
            ``LARGE_FULL``, ``EXTRA_FULL``, and ``GHOSTS_FULL`` and ``COMPACT_FULL`` of
            :mod:`jaxsph.pairs`).
        margin: the h margin (default ``settings.cutoff_margin``).
        also: further ``(position, h)`` states every capacity must hold (the driver passes
            the state where a chunk overflowed).

    Raises:
        ValueError: a reach wider than half a periodic box (the minimum image would see a
            neighbour twice), or a cell list asked for where it cannot fit.
    """
    from .pairs import COMPACT_FULL, GHOSTS_FULL, count_ghost_rows

    settings = (settings or NeighborSettings()).for_dim(physics.dim)
    margin = float(settings.cutoff_margin if margin is None else margin)
    states = [(np.asarray(position, np.float64), np.asarray(h, np.float64))] + [
        (np.asarray(p, np.float64), np.asarray(q, np.float64)) for p, q in also]
    n, dim = states[0][0].shape
    proto = NeighborSearch(physics=physics, settings=settings, capacity=1, grid=None)
    reaches = [np.asarray(proto.radius(q, margin)) for _, q in states]
    r_max = max(float(r.max()) for r in reaches)
    for k, (lo, _) in enumerate(physics.boundary):
        if lo == "periodic" and 2.0 * r_max >= physics.box[k]:
            raise ValueError(f"the kernel support (reach {r_max:.4g} with margin and skin) must "
                             f"be smaller than half the box {tuple(physics.box)}: use more "
                             f"particles or smaller h")
    keep = previous is not None

    def settle(need: float, old: int, bit: int, factor: float = 3.0,
               ahead: float = 1.5) -> int:
        """A capacity for ``need``: a full buffer grows by ``factor`` (a flow that filled it
        is likely to keep filling it, as a blast's hot region grows with its area, and every
        new size costs a compilation; cells, whose every slot is searched at each build,
        double, the other buffers triple), one that grows without filling gets half again
        its need (``ahead``); any other keeps its old size unless the need fell below half
        of it (hysteresis, so that small swings do not recompile)."""
        if not keep:
            return round_capacity(need)
        if grow & bit:
            return round_capacity(max(need * 1.5, factor * old))
        if 0.5 * old < need <= old or (grow and need <= old):
            return int(old)  # nothing shrinks while recovering from an overflow
        return round_capacity(need * ahead if need > old else need)

    full = bool(grow & LARGE_FULL)
    # In a blast, a large set appearing during the run is its hot centre setting in: it
    # keeps growing, the gas it sweeps up crowds the cells, and its rows are long. Its
    # buffers are sized for that at once (a level's capacity costs memory, not candidate
    # tests), since every re-allocation costs a compilation. (A smooth flow whose highest
    # reaches crossed the cell size looks the same at that moment, h spread by 2 %, but its
    # large set stays small and its rows short: hence the setting.)
    onset = keep and full and not previous.large and settings.blast
    # A blast on a line has no large set: its hot gas's h grows many-fold and the window
    # with it, step after step (the two blasts between walls grew theirs 5 -> 10 -> 24 ->
    # 56 -> 112, each size a compilation of 5 s against a run of 5 s). Once its buffers
    # overflow, the window and the extra block grow twice as fast.
    boost = 2.0 if dim == 1 and keep and grow and settings.blast else 1.0
    mult = settings.capacity_multiplier
    grid, large = None, 0
    line = dim == 1 and settings.method in ("auto", "window")
    if settings.method == "window" and dim != 1:
        raise ValueError(f"the window search is for 1-D lines, got dim = {dim}: use "
                         f"method 'auto', 'cell' or 'brute'")
    if settings.method != "brute" and not line and not (keep and previous.grid is None):
        cost, g, _ = _choose_grid(physics, states[-1][0], reaches[-1], settings)
        cell = None if g is None else g.cell
        if keep:  # keep the cells unless fresh ones test far fewer candidates
            kept = _grid_cost(physics, states[-1][0], reaches[-1], previous.grid.cell, mult)[0]
            if kept <= 1.5 * cost:
                cell = previous.grid.cell
        elif settings.method == "auto" and n <= 1024:
            # Below this the O(n^2) test is as fast and compiles faster (measured: Noh 30^2
            # 4.5 s against 21.5 s with cells, Sedov 32^2 10.1 s against 21.2 s, Gresho
            # 32^2 7.6 s against 6.9 s; at 64^2 cells win, Gresho 26 s against 90 s).
            cell = None
        if cell is not None:
            grids = [_grid_for(physics, p, cell, mult) for p, _ in states]
            cap = max(g.capacity for g in grids)
            if keep and previous.grid is not None and previous.grid.cell == cell:
                cap = settle(cap, previous.grid.capacity, CELLS_FULL, 2.0)
            grid = replace(grids[0], capacity=cap)
            large = max(int(np.sum(r > grid.cell_size)) for r in reaches)
        if grid is None and settings.method == "cell":
            raise ValueError(f"a cell list needs at least 3 cells per side: box "
                             f"{tuple(physics.box)} vs reach {r_max:.4g}")
    levels: tuple = ()
    if onset and grid is not None:
        grid = replace(grid, capacity=max(grid.capacity,
                                          round_capacity(2 * previous.grid.capacity)))
    # An overflow of the large set (or of the cells, where there was none) makes a large
    # set with room to grow, unless the new cells hold every reach seen with
    # ``CELL_HEADROOM`` to spare in a flow that is not a blast and had no large set (a
    # near-uniform box whose h rose by a percent or two: wider cells serve it better). The
    # cells must be new ones: where the same cells overflowed, a reach grew past them a
    # step after the states seen here, and only a large set holds it.
    roomy = (grid is not None and not settings.blast and not (keep and previous.large)
             and CELL_HEADROOM * r_max <= grid.cell_size
             and not (keep and previous.grid is not None
                      and tuple(previous.grid.cells) == tuple(grid.cells)))
    if grid is not None and (large > 0 or (full and not roomy)):
        # Large rows cost little (a stencil of cells each): be generous, since a filling
        # large set keeps filling (a blast's centre, a free surface).
        prev = [cap for cap, _ in previous.large] if keep else []
        plan = _large_levels(physics, grid, reaches, n, previous.large if keep else (),
                             headroom=10.0 if onset else 3.0 if full else 1.5, force=full)
        floor = (n / 8, n / 32) if onset else (n / 32, 0)
        levels = tuple((min(settle(max(need, floor[min(j, 1)]),
                                   prev[j] if j < len(prev) else 0, LARGE_FULL), n), st)
                       for j, (need, st) in enumerate(plan))
    search = NeighborSearch(physics=physics, settings=settings, capacity=1, grid=grid,
                            large=levels)
    # Sizing and the first list are computed on the host (a k-d tree): no program to
    # compile for each new size. The compiled build (in every step) agrees pair for pair.
    pairs = [_host_pairs(physics, p, r) for (p, _), r in zip(states, reaches, strict=True)]
    need = np.maximum.reduce([np.bincount(a, minlength=n) for a, _ in pairs])
    if line:
        # The window: the farthest listed pair in x order, with the buffers' headroom (a
        # shock that compresses the line brings more particles within a reach).
        w_need = max(_window_need(physics, p, a, b)
                     for (p, _), (a, b) in zip(states, pairs, strict=True)) * mult + 1
        w = settle(w_need, previous.window, CELLS_FULL, 2.0 * boost,
                   1.5 * boost) if keep else round_capacity(
            w_need, 2)
        if 2 * w + 3 <= n:
            search = replace(search, window=int(w))
        elif settings.method == "window":
            raise ValueError(f"the window search needs more than 2 * window + 2 particles: "
                             f"{n} particles, window {w}; use method 'brute'")
    K, M, K2 = _layout(need, mult)
    if keep:
        # K keeps its size unless the typical row changed; long rows go to the extra
        # block, which is made generous when rows overflowed without one (the rows that
        # did are a step past the state seen here) or a blast's large set appears (it
        # makes long rows: its own, and its neighbours').
        slots_full = bool(grow & SLOTS_FULL) or onset
        # Where the typical row is nearly full (a compression as a whole), K itself grows.
        crowded = bool(grow & SLOTS_FULL) and np.mean(need >= 0.9 * previous.capacity) > 0.25
        K = settle(K, previous.capacity, SLOTS_FULL if crowded else 0, ahead=1.0)
        long_rows = int(np.sum(need * mult > K))
        if long_rows or previous.extra_rows or slots_full:
            rows_need = long_rows * mult + 4
            if slots_full and not previous.extra_rows:
                rows_need = max(rows_need, n / 32)
            M = settle(rows_need, previous.extra_rows, EXTRA_FULL, 2.0 * boost, 1.5 * boost)
            K2 = settle(max(float(need.max()) * mult - K, (4 * K if onset else K)
                            if slots_full else 1), previous.extra_capacity, SLOTS_FULL,
                        3.0 * boost, 1.5 * boost)
        else:
            M, K2 = 0, 0
    K = min(K, max(n - 1, 1))
    M = min(M, n)
    search = replace(search, capacity=K, extra_rows=M, extra_capacity=K2 if M else 0)
    if levels:
        # The pairs large rows give back to lower levels: at least K per large slot (the
        # large set's own headroom), and every state seen with room to grow.
        levs = [_level_of(search, r) for r in reaches]
        given = max(int(np.sum(lev[b] > lev[a]))
                    for (a, b), lev in zip(pairs, levs, strict=True))
        prev_t = previous.transposed if keep else 0
        t_need = max(given * mult, search.large_capacity * K / 2)
        search = replace(search, transposed=settle(t_need, prev_t, LARGE_FULL))
    if settings.compact != "off":
        inside = max(_host_compact_count(physics, p, q, margin, a, b)
                     for (p, q), (a, b) in zip(states, pairs, strict=True))
        prev_c = previous.compact if keep else 0
        # A total over all pairs changes smoothly: it grows by half when full, by 15 % ahead.
        size = (settle(inside * mult + 4, prev_c, COMPACT_FULL, 1.5, 1.15) if prev_c
                else round_capacity(inside * mult + 4))
        slots = n * search.capacity + search.extra_rows * search.extra_capacity
        if settings.compact == "on" or prev_c or slots > COMPACT_WHEN * size:
            search = replace(search, compact=int(size))
    pos_j, h_j = jnp.asarray(position), jnp.asarray(h)
    lists = [_host_list(search, a, b, n) for a, b in pairs]
    idx, extra_rows, extra_idx, counts = lists[0]
    n_large = int(np.sum(reaches[0] > grid.cell_size)) if grid is not None else 0
    nbrs = NeighborList(idx=device_array(idx), extra_rows=device_array(extra_rows),
                        extra_idx=device_array(extra_idx), counts=device_array(counts),
                        n_large=device_array(n_large, np.int32), position=pos_j, h=h_j,
                        margin=device_array(np.full(n, margin, pos_j.dtype)),
                        base_margin=device_array(margin, pos_j.dtype), h_last=h_j,
                        overflow=device_array(0, np.int32), builds=device_array(1, np.int32))
    ghosts = count_ghost_rows(search, nbrs)
    if ghosts:
        for (p, q), (i2, r2, x2, _) in zip(states[1:], lists[1:], strict=True):
            # the other states' near-wall rows, on lists of their own
            other = eqx.tree_at(lambda nb: (nb.idx, nb.extra_rows, nb.extra_idx, nb.position,
                                            nb.h), nbrs,
                                (jnp.asarray(i2), jnp.asarray(r2), jnp.asarray(x2),
                                 jnp.asarray(p), jnp.asarray(q)))
            ghosts = [max(a, b) for a, b in zip(ghosts, count_ghost_rows(search, other),
                                                 strict=True)]
        prev = previous.ghost_capacity if keep else (0,) * len(ghosts)
        search = replace(search, ghost_capacity=tuple(
            min(settle(c * mult + 4, old, GHOSTS_FULL), n)
            for c, old in zip(ghosts, prev, strict=True)))
    return search, nbrs


def pairs_of(nbrs: NeighborList) -> list[np.ndarray]:
    """Host: each particle's listed neighbours (both blocks), as index arrays."""
    idx = np.asarray(nbrs.idx)
    n = idx.shape[0]
    rows = [r[r < n] for r in idx]
    for a, more in zip(np.asarray(nbrs.extra_rows), np.asarray(nbrs.extra_idx), strict=True):
        if a < n:
            rows[a] = np.concatenate([rows[a], more[more < n]])
    return rows


def list_stats(search: NeighborSearch, nbrs: NeighborList, h: Array) -> dict:
    """Host diagnostics: slots per particle against the pairs inside each pair's support
    (counted in pieces of rows, so that a list of 10^8 pairs needs no copy of its own)."""
    idx = np.asarray(nbrs.idx)
    n = idx.shape[0]
    pos = np.asarray(nbrs.position, np.float64)
    c = search.physics.kernel_obj.support * np.asarray(h, np.float64)
    real = np.zeros(n, np.int64)
    listed = np.zeros(n, np.int64)

    def count(a, b):
        real[:] += np.bincount(a[_within(search.physics, pos, a, b, c)], minlength=n)
        listed[:] += np.bincount(a, minlength=n)

    step = max(1, _HOST_PAIRS // max(idx.shape[1], 1))
    for r0 in range(0, n, step):
        rows, cols = np.nonzero(idx[r0:r0 + step] < n)
        count(rows + r0, idx[r0:r0 + step][rows, cols])
    extra_rows, extra_idx = np.asarray(nbrs.extra_rows), np.asarray(nbrs.extra_idx)
    if extra_idx.size:
        rows, cols = np.nonzero((extra_idx < n) & (extra_rows < n)[:, None])
        count(extra_rows[rows], extra_idx[rows, cols])
    slots = search.capacity + search.extra_rows * search.extra_capacity / n
    # The physics passes run on the compacted block where there is one.
    force = search.compact / n if search.compact else slots
    return {"slots": float(slots), "force_slots": float(force),
            "force_slots_over_real": float(force / max(real.mean(), 1)),
            "compact": search.compact, "capacity": search.capacity,
            "extra_rows": search.extra_rows, "extra_capacity": search.extra_capacity,
            "listed_mean": float(listed.mean()), "real_mean": float(real.mean()),
            "real_max": int(real.max()), "slots_over_real": float(slots / max(real.mean(), 1)),
            "cell_capacity": search.grid.capacity if search.grid else None,
            "cells": list(search.grid.cells) if search.grid else None,
            "large_capacity": search.large_capacity,
            "ghost_capacity": list(search.ghost_capacity)}
