"""The one adapter over ``jax_md.partition`` and ``jax_md.space``.

jax-md has one global cutoff, so the list is built with
``r_cut = support * max(h) * cutoff_margin`` plus a skin (``dr_threshold``), and
every pair is then masked by its own support inside the kernels (which are exactly
zero beyond it). Padded slots hold the index ``n``; :func:`pair_geometry` masks them and
guards the distance so that gradients on them are zero, not NaN.

1-D: jax-md's cell lists need 2 or 3 dimensions, so a line is embedded in a thin
periodic 2-D strip (``y = 0`` for every particle, strip height several cutoffs) and the
cell list runs there, which keeps the search O(n). Where the line is too short for a
cell list (fewer than 3 cells) the O(n^2) search is used.

``allocate`` cannot run under jit or vmap; ``update`` can, under both and inside
``lax.scan``. The overflow flag travels in the list (``did_buffer_overflow`` covers the
cell list too) and the integrator checks it on the host after each chunk.
"""

from __future__ import annotations

import importlib.util
import sys
import types
from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from .state import Physics


def _import_partition_and_space():
    """Import ``jax_md.partition`` and ``jax_md.space`` without ``jax_md/__init__``.

    The package's ``__init__`` imports every jax-md module (energy, rigid_body, nn with
    e3nn and scipy.signal), which takes about 5 s here against 0.05 s for the two modules
    this adapter uses. A temporary package object lets the submodules import on their own;
    it is removed afterwards, so a later ``import jax_md`` runs the real ``__init__`` and
    reuses these same module objects.
    """
    if "jax_md" in sys.modules:
        from jax_md import partition, space

        return partition, space
    spec = importlib.util.find_spec("jax_md")
    if spec is None or spec.submodule_search_locations is None:
        raise ImportError("jax-md is not installed: pip install jax-md==0.2.29")
    stub = types.ModuleType("jax_md")
    stub.__path__ = list(spec.submodule_search_locations)
    sys.modules["jax_md"] = stub
    try:
        part = importlib.import_module("jax_md.partition")
        spc = importlib.import_module("jax_md.space")
    finally:
        del sys.modules["jax_md"]
    return part, spc


partition, space = _import_partition_and_space()


@dataclass(frozen=True)
class NeighborSettings:
    """Sizing of the neighbour list.

    Attributes:
        capacity_multiplier: headroom of the neighbour and cell buffers over the count
            at allocation (jax-md's ``capacity_multiplier``).
        cutoff_margin: ``r_cut = support * max(h) * cutoff_margin``; room for h to grow
            before the list must be rebuilt with a larger cutoff.
        skin: ``dr_threshold = skin * r_cut``; the list is rebuilt when a particle has
            moved more than half of it.

    The defaults (margin 1.05, skin 0.1) were measured on the 32^3 box of
    ``benchmarks/bench_box3d.py``: 100 list slots per particle and 0.21 s/step against
    182 slots and 0.32 s/step with margin 1.1 and skin 0.25; the Sod run is unchanged.
    h growing past the margin is caught and the list rebuilt with a larger cutoff.
        method: "auto" (cell list where it fits), "cell" or "brute" (O(n^2)).
    """

    capacity_multiplier: float = 1.25
    cutoff_margin: float = 1.05
    skin: float = 0.1
    method: str = "auto"

    def __post_init__(self):
        if not self.capacity_multiplier >= 1.0:
            raise ValueError(f"capacity_multiplier must be >= 1, got {self.capacity_multiplier}")
        if not self.cutoff_margin >= 1.0:
            raise ValueError(f"cutoff_margin must be >= 1, got {self.cutoff_margin}")
        if not self.skin >= 0.0:
            raise ValueError(f"skin must be >= 0, got {self.skin}")
        if self.method not in ("auto", "cell", "brute"):
            raise ValueError(f"method must be 'auto', 'cell' or 'brute', got {self.method!r}")


def make_space(physics: Physics):
    """``(displacement, shift)`` for the periodic box of ``physics`` (minimum image).

    ``displacement(r_a, r_b)`` acts on single positions ``[dim]`` (jax-md's periodic
    metric); ``shift(R [n, dim], dR [n, dim])`` wraps back into ``[0, L)``.
    """
    side = jnp.asarray(physics.box, physics.dtype)
    displacement, _ = space.periodic(side)

    def shift(position: Array, dr: Array) -> Array:
        return jnp.mod(position + dr, side[None, :])

    return displacement, shift


class Pairs(eqx.Module):
    """Geometry of the padded neighbour slots of every particle.

    Attributes:
        idx: ``[n, K]`` neighbour indices, ``n`` on padded slots (clamped for gathers).
        dr: ``[n, K, dim]`` minimum-image ``r_a - r_b``; zero on padded slots.
        r: ``[n, K]`` ``|r_ab|``, NaN-free in value and gradient (also at r = 0).
        mask: ``[n, K]`` True on real neighbours.
    """

    idx: Array
    dr: Array
    r: Array
    mask: Array


def safe_norm(dr: Array) -> Array:
    """|dr| over the last axis with the double-``where`` guard: zero value and gradient at 0."""
    r2 = jnp.sum(dr * dr, axis=-1)
    ok = r2 > 0
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, r2, 1.0)), 0.0)


def pair_geometry(position: Array, idx: Array, displacement) -> Pairs:
    """Pairs for ``position [n, dim]`` and a dense neighbour index ``idx [n, K]``.

    The minimum-image displacement is always evaluated from the lower index to the higher
    one and negated for the other order, so ``dr_ba == -dr_ab`` bit for bit (the periodic
    wrap alone is not exactly antisymmetric in floating point); with the symmetric pair
    terms this makes each pair force exactly antisymmetric.
    """
    n = position.shape[0]
    mask = idx < n
    j = jnp.where(mask, idx, 0)
    i = jnp.arange(n)[:, None]
    lower = i < j
    xi = jnp.broadcast_to(position[:, None, :], (n, j.shape[1], position.shape[1]))
    xj = position[j]
    first = jnp.where(lower[..., None], xi, xj)
    second = jnp.where(lower[..., None], xj, xi)
    d = jax.vmap(jax.vmap(displacement))(first, second)
    dr = jnp.where(lower[..., None], d, -d)
    dr = jnp.where(mask[..., None], dr, 0.0)
    return Pairs(idx=j, dr=dr, r=safe_norm(dr), mask=mask)


@dataclass(frozen=True)
class NeighborSearch:
    """A neighbour-list builder for one box and one cutoff (static; closes over jax-md).

    Use :meth:`allocate` on the host and :meth:`update` anywhere (jit, vmap, scan).
    """

    physics: Physics
    r_cutoff: float
    settings: NeighborSettings
    fns: partition.NeighborListFns
    embed_1d: bool

    def _embed(self, position: Array) -> Array:
        if self.embed_1d:
            return jnp.concatenate([position, jnp.zeros_like(position)], axis=1)
        return position

    def allocate(self, position: Array, extra_capacity: int = 0) -> partition.NeighborList:
        """Build a list sized from ``position`` (host only; not under jit or vmap)."""
        # jax-md broadcasts implicitly; our own code stays under the strict setting.
        with jax.numpy_rank_promotion("allow"):
            return self.fns.allocate(self._embed(jnp.asarray(position)),
                                     extra_capacity=extra_capacity)

    def update(self, position: Array, nbrs: partition.NeighborList) -> partition.NeighborList:
        """Refresh ``nbrs`` at ``position`` (jit/vmap/scan-safe; sets the overflow flag)."""
        with jax.numpy_rank_promotion("allow"):
            return self.fns.update(self._embed(position), nbrs)


def cutoff_for(physics: Physics, max_h: float, settings: NeighborSettings) -> float:
    """The global cutoff covering the largest support, with the configured margin."""
    return float(physics.kernel_obj.support * max_h * settings.cutoff_margin)


def make_neighbor_search(physics: Physics, max_h: float,
                         settings: NeighborSettings | None = None) -> NeighborSearch:
    """Neighbour search for ``physics`` covering supports up to ``support * max_h``."""
    settings = settings or NeighborSettings()
    r_cut = cutoff_for(physics, max_h, settings)
    skin = settings.skin * r_cut
    box = np.asarray(physics.box, dtype=np.float64)
    if np.any(r_cut + skin > 0.5 * box):
        # Minimum image: a support wider than half the box would see a neighbour twice.
        raise ValueError(f"the kernel support (cutoff {r_cut + skin:.4g} with skin) must be "
                         f"smaller than half the box {tuple(box)}: use more particles or "
                         f"smaller h")
    reach = r_cut + skin
    fits_cells = bool(np.all(reach < box / 3.0))
    method = settings.method
    if method == "auto":
        method = "cell" if fits_cells else "brute"
    if method == "cell" and not fits_cells:
        raise ValueError(f"a cell list needs at least 3 cells per side: box {tuple(box)} vs "
                         f"cutoff {reach:.4g}")
    embed_1d = physics.dim == 1 and method == "cell"
    if embed_1d:
        strip = np.array([box[0], 4.0 * reach])
        disp, _ = space.periodic(jnp.asarray(strip, physics.dtype))
        nl_box = strip
    else:
        disp, _ = make_space(physics)
        nl_box = box
    fns = partition.neighbor_list(
        disp,
        jnp.asarray(nl_box),
        r_cut,
        dr_threshold=skin,
        capacity_multiplier=settings.capacity_multiplier,
        disable_cell_list=(method == "brute"),
        mask_self=True,
        format=partition.Dense,
    )
    return NeighborSearch(physics=physics, r_cutoff=r_cut, settings=settings, fns=fns,
                          embed_1d=embed_1d)
