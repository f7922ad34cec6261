"""Ensembles: many members of one scene in one compiled program.

Members share the particle count, the static physics and one neighbour-list sizing; they
may differ in their particles' values and in the differentiable parameters. The batched
step (:func:`jaxsph.integrate.simulate_ensemble`) takes one rebuild decision for the whole
batch, so that the lists are rebuilt only on the steps where some member needs it.
"""

from __future__ import annotations

import time as _time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from functools import partial

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import programs
from ._host import device_array
from .driver import (
    FATAL,
    RunStats,
    _Fatal,
    _more_iterations,
    check_run_args,
    frame_of,
    make_observer,
    prepare,
)
from .integrate import (
    H_BEYOND_LIST,
    H_NOT_CONVERGED,
    NEIGHBOR_OVERFLOW,
    NONFINITE,
    RECOVERABLE,
    SimState,
    blank_state,
    make_ensemble_chunk,
    with_boot_flag,
)
from .neighbors import NeighborList, NeighborSearch, NeighborSettings, allocate
from .state import Params, Particles, Physics

ENSEMBLE_NEIGHBORS = NeighborSettings(cutoff_margin=1.3, skin=0.3, method="cell")
"""The list settings 1-D batches used before the 1-D window search: more room for h to grow
and particles to move than a single run's, and a cell list even where a single run tested
every pair. Against the engine's O(n^2) test it won (``benchmarks/bench_ensemble.py``, Sod,
810 particles, 64 members: 46 list builds in 200 steps instead of 99, 231 ms per member
instead of 594); against the window it loses (the same benchmark, ``--levels driver``:
216 ms per member against 149, with 46 builds against 54), so batches now take the
engine's settings in every dimension. Kept for that comparison."""


def ensemble_neighbors(dim: int) -> NeighborSettings:
    """The default list settings of a batch of ``dim``-dimensional members: the engine's
    (:class:`~jaxsph.neighbors.NeighborSettings`; in 1-D its window search)."""
    return NeighborSettings()


def stack(trees: Sequence):
    """The pytrees ``trees`` (equal shapes) stacked along a new leading member axis."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


def _fitting(physics: Physics, particles: Particles,
             settings: NeighborSettings) -> NeighborSettings:
    """``settings``, or with ``method="auto"`` where a cell list does not fit the box."""
    if settings.method != "cell":
        return settings
    try:
        allocate(physics, particles.position, particles.smoothing_length, settings)
    except ValueError as err:
        if "cell list needs" not in str(err):
            raise
        return replace(settings, method="auto")
    return settings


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
    settings = _fitting(physics, particles[0], settings or ensemble_neighbors(physics.dim))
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
    built = _build_all(search, batch.position, batch.smoothing_length,
                       _template(nbrs, batch.smoothing_length))
    bits = np.asarray(built.overflow)
    if np.any(bits):
        raise RuntimeError(f"the shared list sizing overflowed for members "
                           f"{np.nonzero(bits)[0].tolist()} (bits "
                           f"{int(np.bitwise_or.reduce(bits))})")
    return batch, search, built


# ----------------------------------------------------------------------------- the driver


@dataclass
class MemberFailure:
    """A member that stopped for good: its index, the cause (as
    :class:`~jaxsph.driver.SimulationError`'s), the message, the step and the particle."""

    member: int
    cause: str
    message: str
    step: int
    particle: int | None
    time: float


@dataclass
class BatchResult:
    """What :func:`run_batch` returns.

    Attributes:
        final: the members' last states (a batched :class:`~jaxsph.integrate.SimState`);
            a failed member's is its last good state.
        frames: per member, the frames saved (at the start, at each save time and at the
            end; a failed member's end at its last good state).
        failures: the members that stopped for good, by index.
        stats: counters and timings of the batch (one set for all members).
    """

    final: SimState
    frames: list[list[dict]]
    failures: dict[int, MemberFailure]
    stats: RunStats
    physics: Physics
    search: NeighborSearch
    nbrs: NeighborList


def _member(tree, i: int):
    return jax.tree.map(lambda x: x[i], tree)


def _allocate_batch(physics: Physics, states: list[tuple], settings: NeighborSettings, *,
                    previous: NeighborSearch | None = None, grow: int = 0,
                    margin: float | None = None, members: int):
    """One sizing that holds every ``(position [M, n, dim], h [M, n])`` batch in ``states``
    (the first is where the lists are built), and every member's list built with it."""
    pos, h = (np.asarray(a) for a in states[0])
    also = [(p[i], q[i]) for p, q in states for i in range(members)][1:]
    search, nbrs = allocate(physics, pos[0], h[0], settings, previous=previous, grow=grow,
                            margin=margin, also=tuple(also))
    built = _build_all(search, jnp.asarray(pos), jnp.asarray(h), _template(nbrs, h))
    return search, built


def _template(nbrs: NeighborList, h) -> NeighborList:
    """``nbrs`` (one member's) repeated for every member, each with its own h as the h of
    its last update, so that a build gives each the margin the sizing assumed."""
    h = jnp.asarray(h)
    rep = jax.tree.map(lambda x: jnp.broadcast_to(x, (h.shape[0],) + x.shape), nbrs)
    return eqx.tree_at(lambda nb: nb.h_last, rep, h.astype(rep.h_last.dtype))


@partial(jax.jit, static_argnums=0)
def _build_all(search, position, h, template):
    """Every member's list, one build after another."""
    return jax.lax.map(lambda a: search.build(*a), (position, h, template))


def run_batch(particles: Sequence[Particles], params: Sequence[Params], physics: Physics,
              t_end: float, *, fixed_dt: float | None = None, chunk_steps: int = 100,
              max_steps: int = 10_000_000, dt_min: float | None = None,
              neighbor: NeighborSettings | None = None, save_times: Sequence[float] = (),
              progress: Callable[[SimState, np.ndarray], None] | None = None,
              max_retries: int = 20, max_h_raises: int = 4,
              devices: Sequence | None = None) -> BatchResult:
    """:func:`jaxsph.driver.run` for a batch of members in one compiled program.

    Every member runs from its own ``particles`` with its own ``params`` (one particle
    count and one static ``physics`` for all) to ``t_end``. Chunks of ``chunk_steps`` steps
    (:func:`jaxsph.integrate.make_ensemble_chunk`) are checked after each, as in the single
    driver: an overflow or an h past the list's margin in any member re-allocates the list
    for the whole batch (one sizing that holds every member's state at the chunk's start and
    where it stopped) and re-runs the chunk from its start for every member, so each member's
    result is the one it has alone. A member that fails for good (non-finite values, negative
    energy, a particle through a wall, a collapsing step) stops at its last good state and is
    reported in ``failures`` by index with its cause, while the others go on.

    ``save_times``: times (in (0, t_end)) where every member saves a frame; the steps land on
    them exactly. Frames are also saved at the start and at the end.

    ``devices``: with more than one, the member axis is sharded over them
    (``jax.shard_map`` on a one-axis mesh): each device steps its own members, with its own
    rebuild decision, and the batch is padded with idle copies of member 0 to a multiple of
    the device count. Default: every device of this process (``jax.local_devices()``).
    """
    check_run_args(t_end, fixed_dt, chunk_steps)
    fixed_dt = None if fixed_dt is None else float(fixed_dt)  # a number the programs key
    marks = sorted(float(t) for t in save_times)
    if marks and not (marks[0] > 0 and marks[-1] <= t_end):
        raise ValueError(f"save_times must lie in (0, t_end = {t_end}], got {marks[0]:g} .. "
                         f"{marks[-1]:g}")
    settings = _fitting(physics, particles[0], neighbor or ensemble_neighbors(physics.dim))
    stats = RunStats()
    t_setup = _time.perf_counter()
    devices = list(jax.local_devices() if devices is None else devices)
    m_real = len(particles)
    pad = (-m_real) % len(devices)
    particles = list(particles) + [particles[0]] * pad
    params = list(params) + [params[0]] * pad
    batch, search, nbrs = batch_lists(particles, params, physics, settings)
    m = int(batch.position.shape[0])
    params_b = stack([q.astype(physics.dtype) for q in params])
    place, wrap = _placement(devices)
    dtype = batch.position.dtype
    alive = np.arange(m) < m_real  # padding members never move
    compiled: dict = {}

    def get_chunk(physics, search, nbrs, t_arr):
        """The ensemble chunk for this list, compiled with the booting flag (so the first
        force evaluation is its own first pass: no bootstrap program of its own)."""
        key = (physics, search)
        if key not in compiled:
            fn = wrap(make_ensemble_chunk(physics, search, chunk_steps, fixed_dt))
            t0 = _time.perf_counter()
            # over several devices the leaves' placement leaves no key: compiled, not kept
            program = programs.compiled(
                "ensemble_chunk", fn, (*place(states, nbrs, params_b), t_arr,
                                       *place(dt_min_arr, device_array(alive)),
                                       device_array(False)),
                (physics, search, chunk_steps, fixed_dt, len(devices), True))
            compiled[key] = with_boot_flag(program)
            stats.compile_s += _time.perf_counter() - t0
            stats.compiled_chunks += 1
        return compiled[key]

    zero = device_array(0.0, dtype)
    states = blank_state(batch, params_b, physics)
    dt_min_arr = device_array(np.zeros(m), dtype)  # dt_min follows from the first step
    everyone = device_array(np.ones(m, bool))
    compile_s = stats.compile_s
    for attempt in range(2):  # the first force evaluation, again with a larger list
        fn = get_chunk(physics, search, nbrs, zero)
        booted, booted_nbrs, _, _, _, detail, _ = fn(*place(states, nbrs, params_b), zero,
                                                     *place(dt_min_arr, everyone), boot=True)
        bits = int(np.bitwise_or.reduce(np.asarray(detail)))
        if not bits or attempt:
            break
        search, nbrs = _allocate_batch(physics, [(batch.position, batch.smoothing_length)],
                                       settings, previous=search, grow=bits, members=m)
    states, nbrs = booted, booted_nbrs
    jax.block_until_ready(states)
    stats.setup_s = _time.perf_counter() - t_setup - (stats.compile_s - compile_s)
    stats.list_builds = 1
    dts = np.asarray(states.derivs.dt, np.float64)
    first_dt = np.full(m, fixed_dt) if fixed_dt is not None else np.where(
        np.isfinite(dts), dts, t_end)
    if dt_min is None:
        dt_min_m = 1e-6 * first_dt if fixed_dt is None else np.zeros(m)
    else:
        dt_min_m = np.full(m, float(dt_min))
    dt_min_arr = device_array(dt_min_m, dtype)
    frames = [[frame_of(_member(states, i))] for i in range(m_real)]
    failures: dict[int, MemberFailure] = {}
    ctx = {"physics": physics, "search": search, "nbrs": nbrs, "grow": 0, "stats": stats,
           "margin": float(np.asarray(nbrs.base_margin)[0]), "max_h_raises": max_h_raises}

    t_stop = float(np.asarray(t_end, dtype))  # as the run's dtype represents it
    targets = [float(np.asarray(t, dtype)) for t in marks if t < t_end] + [t_stop]
    retries = 0
    observers: dict = {}
    for target in targets:
        t_arr = device_array(target, dtype)
        seen = None
        while True:
            times = np.asarray(states.time)
            running = alive & (times < target)
            if not running.any():
                break
            steps_now = np.asarray(states.step)
            if int(steps_now[running].max()) >= max_steps:
                for i in np.nonzero(running)[0]:
                    failures[int(i)] = MemberFailure(
                        int(i), "max_steps", f"stopped after max_steps = {max_steps} steps at "
                        f"t = {times[i]:.6g} < t_end = {t_end}", int(steps_now[i]), None,
                        float(times[i]))
                    alive[i] = False
                break
            physics, search, nbrs = ctx["physics"], ctx["search"], ctx["nbrs"]
            fn = get_chunk(physics, search, nbrs, t_arr)
            t0 = _time.perf_counter()
            out = fn(*place(states, nbrs, params_b), t_arr,
                     *place(dt_min_arr, device_array(alive)))
            new_states, new_nbrs, status, bad_step, bad_particle, detail, seen = out
            status = np.asarray(status).copy()
            stats.run_s += _time.perf_counter() - t0
            bad_step, bad_particle = np.asarray(bad_step), np.asarray(bad_particle)
            detail = np.asarray(detail)
            # As in the single driver: a non-finite h solve is not worth retrying, and a
            # truncated list can cause the h flags.
            nonfinite = ((status & NONFINITE) != 0) & ((status & (NEIGHBOR_OVERFLOW
                                                                  | H_BEYOND_LIST)) == 0)
            status[nonfinite] &= ~H_NOT_CONVERGED
            over = (status & NEIGHBOR_OVERFLOW) != 0
            status[over] &= ~(H_BEYOND_LIST | H_NOT_CONVERGED)
            union = int(np.bitwise_or.reduce(status & RECOVERABLE))
            if union:
                retries += 1
                stats.retried_chunks += 1
                who = np.nonzero(status & RECOVERABLE)[0]
                if retries > max_retries:
                    for i in np.nonzero(alive)[0]:
                        failures[int(i)] = MemberFailure(
                            int(i), "neighbors", f"recoverable trouble (status "
                            f"{int(status[who[0]])} in member {int(who[0])}) persisted after "
                            f"{max_retries} retries", int(bad_step[who[0]]), None,
                            float(times[i]))
                    alive[:] = False
                    break
                stats.recovered_at.append((int(bad_step[who[0]]), union,
                                           int(np.bitwise_or.reduce(detail[who]))))
                try:
                    if union & NEIGHBOR_OVERFLOW:
                        ctx["grow"] |= int(np.bitwise_or.reduce(detail[over]))
                        stats.reallocations += 1
                    if union & H_BEYOND_LIST:
                        ctx["margin"] = 1.0 + 2.0 * (ctx["margin"] - 1.0)
                        stats.cutoff_rebuilds += 1
                    if union & H_NOT_CONVERGED:
                        _more_iterations(ctx, union, 0)
                    ctx["search"], ctx["nbrs"] = _allocate_batch(
                        ctx["physics"], [(states.particles.position,
                                          states.particles.smoothing_length),
                                         (new_states.particles.position,
                                          new_states.particles.smoothing_length)],
                        settings, previous=ctx["search"], grow=ctx["grow"],
                        margin=ctx["margin"], members=m)
                    ctx["grow"] = 0
                    stats.list_builds += 1
                except (_Fatal, ValueError) as err:
                    cause = err.cause if isinstance(err, _Fatal) else "h_too_large"
                    what = err.what if isinstance(err, _Fatal) else str(err)
                    for i in who:
                        failures[int(i)] = MemberFailure(int(i), cause, what,
                                                         int(bad_step[i]),
                                                         int(bad_particle[i]),
                                                         float(times[i]))
                        alive[i] = False
                continue
            retries = 0
            for i in np.nonzero(status)[0]:
                for bit, cause, what in FATAL:
                    if status[i] & bit:
                        t_i = float(np.asarray(new_states.time)[i])
                        failures[int(i)] = MemberFailure(
                            int(i), cause, f"member {int(i)}: {what} at step "
                            f"{int(bad_step[i])}, particle {int(bad_particle[i])}; the last "
                            f"good state is step {int(bad_step[i]) - 1} at t = {t_i:.6g}",
                            int(bad_step[i]), int(bad_particle[i]), t_i)
                        alive[i] = False
                        break
            moved = np.asarray(new_states.step) > steps_now
            if not moved[alive & running].all() and not status.any():
                stuck = np.nonzero(alive & running & ~moved)[0]
                for i in stuck:
                    failures[int(i)] = MemberFailure(
                        int(i), "stalled", f"member {int(i)}: a chunk made no progress at "
                        f"t = {times[i]:.9g}", int(steps_now[i]), None, float(times[i]))
                    alive[i] = False
            states = new_states
            stats.list_builds += int(np.asarray(new_nbrs.builds).max()
                                     - np.asarray(nbrs.builds).max())
            ctx["nbrs"] = new_nbrs
            stats.chunks += 1
            if progress is not None:
                progress(states, alive)
        fields, bits = seen if seen is not None else (None, np.ones(m, np.int32))
        bits = np.asarray(bits)
        times = np.asarray(states.time)
        for i in range(m_real):
            if times[i] != target and i not in failures:
                continue
            if frames[i][-1]["step"] == int(np.asarray(states.step)[i]):
                continue  # a failed member's last good frame is saved once
            member = _member(states, i)
            if bits[i] == 0:
                obs = _member(fields, i)
            else:  # the chunk's own look at the state did not fit its list
                key = (ctx["physics"], ctx["search"])
                if key not in observers:
                    observers[key] = make_observer(*key)
                obs = observers[key](member, _member(ctx["nbrs"], i), _member(params_b, i))
            frames[i].append(frame_of(member, obs))
    stats.steps = int(np.asarray(states.step).max())
    nbrs = ctx["nbrs"]
    stats.neighbor_capacity = int(nbrs.idx.shape[-1])
    real = (lambda x: x[:m_real]) if pad else (lambda x: x)
    return BatchResult(final=jax.tree.map(real, states), frames=frames, failures=failures,
                       stats=stats, physics=ctx["physics"], search=ctx["search"],
                       nbrs=jax.tree.map(real, nbrs))


def _placement(devices: list):
    """``(place, wrap)``: put batched arguments on the devices, and wrap a chunk so that
    it runs there. One device: nothing to do. Several: a one-axis mesh ``members``, the
    member axis sharded (``NamedSharding``) and the chunk under ``jax.shard_map``, its
    ``t_end`` (the fourth argument) and the booting flag (the last) replicated."""
    if len(devices) == 1:
        return (lambda *trees: trees), (lambda fn: fn)
    from jax.sharding import Mesh, NamedSharding
    from jax.sharding import PartitionSpec as P

    mesh = Mesh(np.asarray(devices), ("members",))
    sharded = NamedSharding(mesh, P("members"))

    def place(*trees):
        return tuple(jax.device_put(t, sharded) for t in trees)

    def wrap(fn):
        spec = P("members")
        return jax.shard_map(fn, mesh=mesh, in_specs=(spec, spec, spec, P(), spec, spec, P()),
                             out_specs=spec, check_vma=False)

    return place, wrap
