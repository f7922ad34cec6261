"""One run's particles spread over several devices (``jax.sharding``).

A run is sharded along its particles: every array whose leading axis is the particle axis
(positions, velocities, the neighbour list's rows, the derivatives) is split into equal
blocks of consecutive particles, one block a device, and everything else (scalars, the few
rows of the extra block, the parameters) is replicated. The compiled chunk is the
unsharded one; XLA's partitioner splits its work by the rows each device holds and brings
in the neighbours' fields from the other devices where a row needs them. Each row's sums
run over its own slots in the same order as on one device, so the sharded run reproduces
the unsharded one; only sums over all particles (the diagnostics, the common motion that
the rebuild test subtracts) may add in another order.

Row chunks (``Physics.row_chunk``) are a sequential loop over the particle axis, which the
partitioner cannot split: it runs every chunk on every device (measured: a 32^3 box took
0.71 and 1.48 s a step on 2 and 4 host devices against 0.24 on one). A sharded run
therefore takes its rows all at once (:func:`physics_for`), each device holding n/D of
them; on 2 cores and 4 host devices it then runs as fast as on one (0.27 s a step).

Neighbours mostly live on the same device when consecutive particles are close:
:func:`order_by_cell` sorts a scene's particles by the cell they lie in (the slowest axis
last), so that each device holds a slab of the box and only the particles near a slab's
faces need another device's fields.

    mesh = jaxsph.shard.particle_mesh(4)
    p = jaxsph.shard.order_by_cell(scene.particles, scene.physics)
    result = jaxsph.run_particles(p, scene.params, scene.physics, t_end, mesh=mesh)

On a CPU, ``XLA_FLAGS=--xla_force_host_platform_device_count=4`` (set before jax is
imported) makes four host devices of one machine's cores.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from .state import Particles, Physics

AXIS = "particles"


def particle_mesh(devices: int | Sequence | None = None) -> Mesh:
    """A one-axis mesh over ``devices`` (a count of the first local devices, a list of
    devices, or every local device where None).

    Raises:
        ValueError: more devices asked for than there are.
    """
    have = jax.devices()
    if devices is None:
        chosen = have
    elif isinstance(devices, int):
        if not 1 <= devices <= len(have):
            raise ValueError(f"a mesh of {devices} devices asked for, but jax sees "
                             f"{len(have)} ({have[0].platform}); on a CPU set XLA_FLAGS="
                             f"--xla_force_host_platform_device_count={devices} before jax "
                             f"is imported")
        chosen = have[:devices]
    else:
        chosen = list(devices)
    return Mesh(np.asarray(chosen), (AXIS,))


def physics_for(physics: Physics, mesh: Mesh | None) -> Physics:
    """``physics`` as a run over ``mesh`` takes it: without row chunks where the mesh has
    more than one device (the partitioner would repeat the chunks' loop on every device)."""
    if mesh is None or mesh.size == 1 or not physics.row_chunk:
        return physics
    return physics.replace(row_chunk=0)


def check_mesh(mesh: Mesh, n: int) -> None:
    """ValueError unless ``mesh`` is a one-axis mesh whose size divides ``n`` particles."""
    if not isinstance(mesh, Mesh) or len(mesh.axis_names) != 1:
        raise ValueError(f"mesh must be a one-axis jax.sharding.Mesh (jaxsph.shard."
                         f"particle_mesh), got {mesh!r}")
    if n % mesh.size:
        raise ValueError(f"{n} particles do not split evenly over the mesh's {mesh.size} "
                         f"devices: use a multiple of {mesh.size} particles")


def placer(mesh: Mesh | None, n: int | None):
    """``place(tree)``: every array leaf of ``tree`` whose leading axis has ``n`` entries
    split over ``mesh`` along it, every other leaf replicated (identity where ``mesh`` is
    None). Leaves already placed so are not copied."""
    if mesh is None:
        return lambda tree: tree
    check_mesh(mesh, n)
    split = NamedSharding(mesh, PartitionSpec(mesh.axis_names[0]))
    whole = NamedSharding(mesh, PartitionSpec())

    def put(x):
        if not isinstance(x, (jax.Array, np.ndarray)):
            return x
        return jax.device_put(x, split if x.ndim and x.shape[0] == n else whole)

    return lambda tree: jax.tree_util.tree_map(put, tree)


def cell_order(physics: Physics, position, cell: float) -> np.ndarray:
    """The permutation that sorts ``position [n, dim]`` by the cell of side ``cell`` each
    lies in, the first axis fastest and the last slowest (cells start at 0 on periodic axes,
    the positions wrapped into the box, and at the lowest coordinate on the others);
    particles of one cell keep their order."""
    x = np.array(position, np.float64)
    keys = []
    for k in range(physics.dim):
        if physics.boundary[k][0] == "periodic":
            x[:, k] = np.mod(x[:, k], float(physics.box[k]))
        else:  # cells from the particles' lowest coordinate
            x[:, k] -= x[:, k].min()
        keys.append(np.floor(x[:, k] / cell).astype(np.int64))
    return np.lexsort(keys)  # lexsort's last key is the primary one


def order_by_cell(particles: Particles, physics: Physics, cell: float | None = None):
    """``particles`` reordered by :func:`cell_order` (default cell: the largest kernel
    support, ``support * max(h)``)."""
    if cell is None:
        cell = physics.kernel_obj.support * float(np.max(np.asarray(
            particles.smoothing_length)))
    perm = cell_order(physics, particles.position, cell)
    return jax.tree_util.tree_map(
        lambda v: v[perm] if getattr(v, "ndim", 0) and v.shape[0] == particles.n else v,
        particles)
