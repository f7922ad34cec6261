"""Ensembles: many members of one scene in one compiled program.

Members share the particle count, the static physics and one neighbour-list sizing; they
may differ in their particles' values and in the differentiable parameters. The batched
step (:func:`jaxsph.integrate.simulate_ensemble`) takes one rebuild decision for the whole
batch, so that the lists are rebuilt only on the steps where some member needs it.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from .driver import prepare
from .neighbors import NeighborList, NeighborSearch, NeighborSettings, allocate
from .state import Params, Particles, Physics


def stack(trees: Sequence):
    """The pytrees ``trees`` (equal shapes) stacked along a new leading member axis."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


def batch_lists(particles: Sequence[Particles], params: Sequence[Params], physics: Physics,
                settings: NeighborSettings | None = None
                ) -> tuple[Particles, NeighborSearch, NeighborList]:
    """Prepare every member (validation, converged h) and one list sizing for them all.

    Returns ``(particles, search, nbrs)``: the members' particles stacked, one
    :class:`~jaxsph.neighbors.NeighborSearch` whose capacities hold every member (allocated
    once for the largest need), and each member's list built with it (stacked).
    """
    if not particles:
        raise ValueError("an ensemble needs at least one member")
    if len(params) != len(particles):
        raise ValueError(f"got {len(particles)} members' particles but {len(params)} "
                         f"members' params")
    settings = settings or NeighborSettings()
    ready = []
    for k, (p, q) in enumerate(zip(particles, params, strict=True)):
        try:
            ready.append(prepare(p, q, physics, settings)[0])
        except ValueError as err:
            raise ValueError(f"member {k}: {err}") from None
    counts = {int(p.position.shape[0]) for p in ready}
    if len(counts) > 1:
        raise ValueError(f"ensemble members must have one particle count, got {sorted(counts)}")
    first = ready[0]
    search, nbrs = allocate(physics, first.position, first.smoothing_length, settings,
                            also=tuple((p.position, p.smoothing_length) for p in ready[1:]))
    batch = stack(ready)
    template = jax.tree.map(lambda x: jnp.broadcast_to(x, (len(ready),) + x.shape), nbrs)
    built = jax.jit(jax.vmap(search.build))(batch.position, batch.smoothing_length, template)
    bits = np.asarray(built.overflow)
    if np.any(bits):
        raise RuntimeError(f"the shared list sizing overflowed for members "
                           f"{np.nonzero(bits)[0].tolist()} (bits "
                           f"{int(np.bitwise_or.reduce(bits))})")
    return batch, search, built
