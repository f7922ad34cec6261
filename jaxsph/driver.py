"""The host driver: compiled chunks of steps, checked after each, with recovery.

:func:`run` runs chunks of ``chunk_steps`` leapfrog steps (:func:`jaxsph.integrate.make_chunk`,
compiled by :func:`jaxsph.integrate.compile_chunk`) and after each one reads the status bits
the chunk raised. What happens for each bit is one table, :data:`RECOVERY` (recoverable:
change something and run the same chunk again from its start) and :data:`FATAL` (stop with
a :class:`SimulationError` that names the step, the particle and the cause, and carries the
last good state and every frame saved so far):

=================  =========================================================================
bit                remedy
=================  =========================================================================
NEIGHBOR_OVERFLOW  re-allocate the list (and ghost buffers) larger, from the chunk start
H_BEYOND_LIST      widen the list's h margin and re-allocate
H_NOT_CONVERGED    two more Newton iterations of the h solve
NONFINITE          fatal: "nonfinite"
NEGATIVE_ENERGY    fatal: "negative_energy"
WALL_CROSSED       fatal: "penetration" (a particle went through a reflecting wall)
DT_COLLAPSE        fatal: "dt_collapse"
=================  =========================================================================

Recoverable trouble that persists past ``max_retries`` is fatal too: "unstable" where the
retries met it at different steps (round-off being amplified), "neighbors" or "h_solve"
where they met it at the same one.

The bootstrap (the first CALCFORCE) is the first chunk program's own pass of length zero
from a blank state; where it overflows a buffer, the list is grown and it runs again.

Inside a chunk the state freezes at the first step that raises a bit, so nothing computed
before it is lost. Recoverable trouble is handled first: a truncated list can itself cause
the other flags.
"""

from __future__ import annotations

import time as _time
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial

import jax
import numpy as np

from . import programs
from ._host import device_array
from .integrate import (
    DT_COLLAPSE,
    H_BEYOND_LIST,
    H_NOT_CONVERGED,
    NEGATIVE_ENERGY,
    NEIGHBOR_OVERFLOW,
    NONFINITE,
    WALL_CROSSED,
    SimState,
    blank_state,
    compile_chunk,
    observe,
)
from .neighbors import NeighborList, NeighborSearch, NeighborSettings, allocate, list_stats
from .pairs import make_pairs
from .physics import host_h
from .physics.density import solve_smoothing_length
from .shard import physics_for, placer
from .state import Params, Particles, Physics, validate_params, validate_particles


class SimulationError(RuntimeError):
    """A run that cannot go on. Carries ``last_good`` (a :class:`SimState`), ``frames``,
    ``step``, ``particle`` and ``cause``."""

    def __init__(self, message: str, *, cause: str, step: int, particle: int | None,
                 last_good: SimState, frames: list):
        super().__init__(message)
        self.cause = cause
        self.step = step
        self.particle = particle
        self.last_good = last_good
        self.frames = frames


@dataclass
class RunStats:
    """Counters and timings of a :func:`run` (seconds)."""

    steps: int = 0
    chunks: int = 0
    setup_s: float = 0.0  # validation, allocation, initial h solve, bootstrap (not compiling)
    compile_s: float = 0.0  # compiling the step chunks
    run_s: float = 0.0
    reallocations: int = 0
    resizes: int = 0  # re-allocations to shed waste (the list had outgrown its need)
    cutoff_rebuilds: int = 0  # margin widenings (h outgrew the list)
    h_iteration_raises: int = 0
    retried_chunks: int = 0
    compiled_chunks: int = 0
    neighbor_capacity: int = 0
    list_builds: int = 0  # lists built over the run (in kept chunks), allocations included
    programs_loaded: int = 0  # compiled programs loaded whole (jaxsph.programs)
    programs_compiled: int = 0  # programs compiled through jaxsph.programs
    list_info: dict = field(default_factory=dict)  # slots vs real pairs at the end
    recovered_at: list = field(default_factory=list)  # (step, status, detail) per recovery


@dataclass
class RunResult:
    """What :func:`run` returns: the final state, the saved frames and the stats."""

    final: SimState
    frames: list = field(default_factory=list)
    stats: RunStats = field(default_factory=RunStats)
    physics: Physics | None = None
    search: NeighborSearch | None = None
    nbrs: NeighborList | None = None


def frame_of(state: SimState, observed: dict | None = None) -> dict:
    """A host copy of the fields a user saves (numpy arrays, box frame).

    ``observed`` holds density, pressure and h evaluated at the state itself (see
    :func:`make_observer`); without it they come from the last CALCFORCE, which ran at the
    predicted mid-step state (exact only for the bootstrap state).
    """
    p, d = state.particles, state.derivs
    obs = observed or {"density": d.density, "pressure": d.pressure,
                       "smoothing_length": p.smoothing_length}
    return {
        "time": float(state.time),
        "step": int(state.step),
        "position": np.asarray(p.position),
        "velocity": np.asarray(p.velocity),
        "internal_energy": np.asarray(p.internal_energy),
        "mass": np.asarray(p.mass),
        "smoothing_length": np.asarray(obs["smoothing_length"]),
        "density": np.asarray(obs["density"]),
        "pressure": np.asarray(obs["pressure"]),
    } | ({} if p.alpha is None else {"alpha": np.asarray(p.alpha)})


def make_observer(physics: Physics, search: NeighborSearch) -> Callable:
    """``observe(state, nbrs, params) -> dict``: rho, P, c and h at the state's own time.

    Host function over :func:`jaxsph.integrate.observe`; where the list cannot hold the
    state it allocates a fresh one.
    """
    fn = jax.jit(observe, static_argnums=(3, 4))

    def run_observer(state: SimState, nbrs: NeighborList, params: Params) -> dict:
        out, bits = fn(state, nbrs, params, physics, search)
        if int(bits):
            p = state.particles
            s2, nb = allocate(physics, p.position, p.smoothing_length, search.settings)
            out, bits = fn(state, nb, params, physics, s2)
        return out

    return run_observer


def _converge_h(particles: Particles, nbrs: NeighborList, physics: Physics,
                search: NeighborSearch, iterations: int = 50):
    """Solve the initial h to tolerance (the scene's h is only a guess): ``(h, residual,
    overflow bits of the pair blocks)``."""
    blocks, bits = make_pairs(particles.position, nbrs, search)
    h, _, _, res = solve_smoothing_length(blocks, particles.mass, particles.smoothing_length,
                                          physics, iterations=iterations)
    return h, res, bits


def _check_initial_h(residual: float, physics: Physics | None) -> None:
    """ValueError for a non-finite initial h solve, or (given ``physics``) one short of
    ``h_tol``."""
    if not np.isfinite(residual):
        raise ValueError("the initial smoothing-length solve gave a non-finite value; "
                         "check masses and positions")
    if physics is not None and residual > physics.h_tolerance:
        raise ValueError(f"the initial smoothing-length solve did not reach h_tol = "
                         f"{physics.h_tolerance:g} (residual {residual:.3g})")


def prepare(particles: Particles, params: Params, physics: Physics,
            settings: NeighborSettings | None = None):
    """Validate, allocate the neighbour list and solve the initial h (host side).

    Returns ``(particles, search, nbrs)`` with h converged (adaptive h) and a list whose
    margins cover every particle's support.

    A small system (up to about :data:`jaxsph.physics.host_h.HOST_PAIRS` pairs) solves h on
    the host (:func:`jaxsph.physics.host_h.solve_h_host`: nothing to compile), and its list
    is allocated once, at the solved h. A larger one solves on the device, on a list
    allocated at the scene's h; that list is re-allocated after the solve only where h
    moved past its margin or by more than 10 % (which would oversize it).

    Where the device's solve moved h past the first list's margin, the list for the next solve
    keeps the first one's sizes where they suffice (``allocate(previous=...)``), so that
    solve reuses the program compiled for the first (a new size would trace and compile
    it again: about 0.3 s warm, 0.9 s cold for Sod); the run's own list is then allocated
    afresh at the converged h, sized as if h had been right from the start (unless a
    buffer filled during the solves: the sizes grown for it are kept).
    """
    validate_particles(particles, physics)
    validate_params(params)
    if physics.pair_kernels == "native":
        from . import native

        native.load()  # builds on first use; NativeUnavailable says why it cannot
    particles = particles.astype(physics.dtype)
    settings = settings or NeighborSettings()
    reach_over_h = NeighborSearch(physics=physics, settings=settings.for_dim(physics.dim),
                                  capacity=1, grid=None).radius(1.0, settings.cutoff_margin)
    if physics.adaptive_h and (host_h.expected_pairs(physics, particles.n, reach_over_h)
                               <= host_h.HOST_PAIRS):
        h, res = host_h.solve_h_host(physics, particles.position, particles.mass,
                                     particles.smoothing_length, reach_over_h)
        _check_initial_h(res, physics)
        particles = Particles(particles.position, particles.velocity,
                              particles.internal_energy, particles.mass,
                              device_array(h, physics.dtype), particles.alpha)
        search, nbrs = allocate(physics, particles.position, particles.smoothing_length,
                                settings)
        return particles, search, nbrs
    search, nbrs = allocate(physics, particles.position, particles.smoothing_length, settings)
    if not physics.adaptive_h:
        return particles, search, nbrs
    kept = False  # the list keeps sizes from an earlier h (re-allocate it for the run)
    grown = False  # a buffer filled and was grown: keep what that taught
    for _ in range(20):
        args = (particles, nbrs)
        h, res, bits = programs.compiled(
            "converge_h", partial(_converge_h, physics=physics, search=search), args,
            (physics, search))(*args)
        if int(bits):  # a pair block was full: its pairs were cut short, so h is not valid
            search, nbrs = allocate(physics, particles.position, particles.smoothing_length,
                                    settings, previous=search, grow=int(bits))
            grown = True
            continue
        _check_initial_h(float(res), None)
        particles = Particles(particles.position, particles.velocity,
                              particles.internal_energy, particles.mass, h, particles.alpha)
        ratio = np.asarray(h) / np.asarray(nbrs.h)
        if (ratio.max() <= settings.cutoff_margin and float(res) <= physics.h_tolerance):
            if ratio.min() < 0.9 or (kept and not grown):
                search, nbrs = allocate(physics, particles.position, h, settings)
            return particles, search, nbrs
        search, nbrs = allocate(physics, particles.position, h, settings, previous=search)
        kept = True
    raise ValueError(f"the initial smoothing-length solve did not reach h_tol = "
                     f"{physics.h_tolerance:g} within 20 list rebuilds (residual "
                     f"{float(res):.3g})")


# ----------------------------------------------------------------------------- recovery


def _grow_list(ctx, status, detail):
    """NEIGHBOR_OVERFLOW: the full buffers at least double."""
    ctx["grow"] |= detail
    ctx["stats"].reallocations += 1


def _widen_margin(ctx, status, detail):
    """H_BEYOND_LIST: twice the room for h to grow (a traced value: no recompiling)."""
    ctx["margin"] = 1.0 + 2.0 * (ctx["margin"] - 1.0)
    ctx["stats"].cutoff_rebuilds += 1


def _more_iterations(ctx, status, detail):
    """H_NOT_CONVERGED: two more Newton iterations per force evaluation."""
    physics = ctx["physics"]
    if ctx["stats"].h_iteration_raises >= ctx["max_h_raises"]:
        raise _Fatal("h_solve", f"the smoothing-length solve did not reach h_tol = "
                     f"{physics.h_tolerance:g} even with {physics.h_iterations} Newton "
                     f"iterations (the particles are disordered: a step past the stable "
                     f"limit, here cfl = {physics.cfl:g} and force_cfl = "
                     f"{physics.force_cfl:g}, or a growing instability; the README's "
                     f"stability map lists both)")
    ctx["physics"] = physics.replace(h_iterations=physics.h_iterations + 2)
    ctx["stats"].h_iteration_raises += 1


def _reallocate(ctx):
    """A list from the chunk start that also holds the state where the chunk stopped."""
    st, frozen = ctx["state"], ctx["frozen"]
    ctx["search"], ctx["nbrs"] = allocate(
        ctx["physics"], st.particles.position, st.particles.smoothing_length, ctx["settings"],
        previous=ctx["search"], grow=ctx["grow"], margin=ctx["margin"],
        also=((frozen.particles.position, frozen.particles.smoothing_length),))
    ctx["grow"] = 0
    ctx["stats"].list_builds += 1  # the allocation's own


def _worth_resizing(ctx, state: SimState, nbrs: NeighborList, stats: RunStats,
                    t_stop: float) -> bool:
    """After a good chunk: would a fresh sizing make the rest of the run clearly cheaper?

    Flows change their pairs as they go (a blast empties its centre, a shock piles
    particles up), and a list sized for a transient keeps its slots. If the slots (or the
    candidates its cells test) are 1.5x (2x) what the state now needs, and the steps left,
    at the time per step so far, outweigh two compilations, it is re-sized.
    """
    from .neighbors import _choose_grid, _grid_cost, _layout

    search = ctx["search"]
    steps, t = int(state.step), float(state.time)
    if steps < 20 or t <= 0 or stats.compiled_chunks == 0:
        return False
    remaining = steps * (t_stop - t) / t
    per_step = stats.run_s / max(steps, 1)
    compile_cost = stats.compile_s / stats.compiled_chunks
    n = int(nbrs.counts.shape[0])
    mult = search.settings.capacity_multiplier
    K, M, K2 = _layout(np.asarray(nbrs.counts), mult)
    current = search.capacity + search.extra_rows * search.extra_capacity / n
    saving = 1.0 - (K + M * K2 / n) / current
    if search.grid is not None and saving < 1 / 3:
        pos = np.asarray(state.particles.position, np.float64)
        reach = np.asarray(search.radius(np.asarray(state.particles.smoothing_length),
                                         ctx["margin"]))
        kept = _grid_cost(search.physics, pos, reach, search.grid.cell, mult)[0]
        best = _choose_grid(search.physics, pos, reach, search.settings)[0]
        if kept > 2.0 * best:
            saving = max(saving, 0.3)  # the rebuilds, roughly a third of a step's work
    return saving >= 1 / 3 and remaining * per_step * saving > 2.0 * compile_cost


class _Fatal(Exception):
    def __init__(self, cause: str, what: str):
        self.cause, self.what = cause, what


# Recoverable bits and their remedies; the raised bits are treated in one retry, which then
# re-allocates the list once. An overflow is treated alone: the pairs it dropped can cause
# the h flags, which are looked at again on the retry.
RECOVERY: tuple[tuple[int, Callable], ...] = (
    (NEIGHBOR_OVERFLOW, _grow_list),
    (H_BEYOND_LIST, _widen_margin),
    (H_NOT_CONVERGED, _more_iterations),
)

# Fatal bits: (bit, cause, message).
FATAL: tuple[tuple[int, str, str], ...] = (
    (NONFINITE, "nonfinite", "non-finite value"),
    (NEGATIVE_ENERGY, "negative_energy", "negative internal energy"),
    (WALL_CROSSED, "penetration", "a particle went through a reflecting wall"),
    (DT_COLLAPSE, "dt_collapse", "time step collapsed below dt_min"),
)


def check_run_args(t_end: float, fixed_dt: float | None, chunk_steps: int) -> None:
    """ValueError for an end time, fixed step or chunk length no run can take."""
    if not (np.isfinite(t_end) and t_end > 0):
        raise ValueError(f"t_end must be finite and > 0, got {t_end}")
    if fixed_dt is not None and not (np.isfinite(fixed_dt) and fixed_dt > 0):
        raise ValueError(f"fixed_dt must be finite and > 0, got {fixed_dt}")
    if chunk_steps < 1:
        raise ValueError(f"chunk_steps must be >= 1, got {chunk_steps}")


def run(particles: Particles, params: Params, physics: Physics, t_end: float, *,
        fixed_dt: float | None = None, chunk_steps: int = 100, max_steps: int = 10_000_000,
        dt_min: float | None = None, neighbor: NeighborSettings | None = None,
        save_frames: bool = True, progress: Callable[[SimState], None] | None = None,
        max_retries: int = 20, max_h_raises: int = 4, save_times=None,
        on_frame: Callable[[dict], None] | None = None, mesh=None) -> RunResult:
    """Run from ``particles`` to ``t_end`` with host checks after every chunk.

    Args:
        particles, params, physics: the problem (box frame positions).
        t_end: end time (> 0); the run lands on it exactly.
        fixed_dt: a fixed step instead of the Courant criterion.
        chunk_steps: steps per compiled chunk (and per saved frame).
        max_steps: stop with an error past this many steps.
        dt_min: smallest admissible step; default ``1e-6`` of the first step (0 with
            ``fixed_dt``).
        neighbor: neighbour-list sizing.
        save_frames: keep a frame at the start and after every chunk.
        progress: called with the state after every chunk.
        max_retries: re-runs of one chunk (recoverable trouble) before giving up.
        max_h_raises: times the Newton iterations of the h solve may grow by 2.
        save_times: if given, frames are taken at these times (the steps land on them
            exactly), at the start and at the end, instead of after every chunk.
        on_frame: called with every frame as it is taken; the frames are then not kept
            in memory (except the first and the last), so that a long run streams them
            to disk (:class:`jaxsph.io.hdf5.FrameWriter`).
        mesh: a one-axis ``jax.sharding.Mesh`` (:func:`jaxsph.shard.particle_mesh`) to
            split the particles over (:mod:`jaxsph.shard`; order them by cell first with
            :func:`jaxsph.shard.order_by_cell`); the particle count must divide evenly.
            Over more than one device the rows are taken at once (no row chunks).

    Raises:
        ValueError: bad input (before anything compiles).
        SimulationError: see :data:`FATAL`, or trouble that persists past ``max_retries``;
            carries the last good state and the frames so far.
    """
    check_run_args(t_end, fixed_dt, chunk_steps)
    fixed_dt = None if fixed_dt is None else float(fixed_dt)  # a number the programs key
    place = placer(mesh, None if mesh is None else particles.n)
    physics = physics_for(physics, mesh)
    settings = neighbor or NeighborSettings()
    stats = RunStats()
    counts = dict(programs.COUNTS)
    marks = None if save_times is None else sorted(float(t) for t in save_times)
    if marks and not (marks[0] > 0 and marks[-1] <= t_end):
        raise ValueError(f"save times must lie in (0, t_end = {t_end}], got {marks[0]:g} .. "
                         f"{marks[-1]:g}")
    t_setup = _time.perf_counter()
    particles, search, nbrs = prepare(particles, params, physics, settings)
    stats.list_builds = 1
    params = params.astype(physics.dtype)
    dtype = particles.position.dtype
    particles, nbrs = place(particles), place(nbrs)
    # The bootstrap is the chunk's own step of length zero from the blank state (one
    # program fewer to compile: integrate.make_chunk's ``boot``).
    state = place(blank_state(particles, params, physics))
    frames: list = []

    def take(frame):
        if on_frame is not None:
            on_frame(frame)
            frames[1:] = [frame] if frames else []
            if not frames:
                frames.append(frame)
        elif save_frames:
            frames.append(frame)

    t_end_arr = device_array(t_end, dtype)
    dt_min_arr = zero = device_array(0.0, dtype)  # dt_min follows from the first step
    compiled: dict = {}
    observers: dict = {}
    ctx = {"physics": physics, "settings": settings, "search": search, "nbrs": nbrs,
           "stats": stats, "max_h_raises": max_h_raises, "grow": 0,
           "margin": float(nbrs.base_margin), "place": place}

    def get_chunk(physics, search, nbrs):
        key = (physics, search)
        if key not in compiled:
            t0 = _time.perf_counter()
            # Over a mesh one compiled loop (each host call would gather the sharded carry's
            # placement anew); on one device, large lists dispatch step by step.
            compiled[key] = compile_chunk(physics, search, chunk_steps, place(state),
                                          place(nbrs), params, t_end_arr, dt_min_arr,
                                          fixed_dt, dispatch=False if mesh is not None else None,
                                          boot=True)
            stats.compile_s += _time.perf_counter() - t0
            stats.compiled_chunks += 1
        return compiled[key]

    def observe_at(state, nbrs, params):
        key = (ctx["physics"], ctx["search"])
        if key not in observers:
            observers[key] = make_observer(ctx["physics"], ctx["search"])
        return observers[key](state, nbrs, params)

    def fail(cause, message, step, particle, last_good):
        if physics.precision == "f32" and cause not in ("max_steps", "stalled"):
            message += ("; float32: its round-off seeds growing modes at 1e-7 rather "
                        "than 1e-16, and the stability map found long float32 runs stop "
                        "sooner than float64: rerun in f64 to tell the two apart")
        return SimulationError(message, cause=cause, step=step, particle=particle,
                               last_good=last_good, frames=frames)

    compile_s = stats.compile_s
    for _ in range(max_retries + 1):  # the bootstrap, with a larger list while one overflows
        fn = get_chunk(physics, search, nbrs)
        booted, booted_nbrs, status, _, _, detail, _ = fn(state, nbrs, params, zero, zero,
                                                          boot=True)
        if not int(status) & NEIGHBOR_OVERFLOW:
            break
        search, nbrs = allocate(physics, particles.position, particles.smoothing_length,
                                settings, previous=search, grow=int(detail))
        stats.list_builds += 1
        stats.reallocations += 1
        nbrs = place(nbrs)
    else:
        raise fail("neighbors", f"the first force evaluation overflowed its neighbour "
                   f"buffers (status {int(status)}) after {max_retries} larger lists", 0, None,
                   state)
    stats.list_builds += int(booted_nbrs.builds) - int(nbrs.builds)
    state, nbrs = booted, booted_nbrs
    jax.block_until_ready(state)
    stats.setup_s = _time.perf_counter() - t_setup - (stats.compile_s - compile_s)
    first_dt = fixed_dt if fixed_dt is not None else float(state.derivs.dt)
    if not np.isfinite(float(state.derivs.dt)) and fixed_dt is None:
        first_dt = t_end
    if dt_min is None:  # with a fixed step the criteria only advise; nothing collapses
        dt_min = 1e-6 * first_dt if fixed_dt is None else 0.0
    dt_min_arr = device_array(dt_min, dtype)
    take(frame_of(state))
    ctx["search"], ctx["nbrs"], ctx["margin"] = search, nbrs, float(nbrs.base_margin)

    retries = 0
    t_stop = float(t_end_arr)  # t_end as the run's dtype represents it (f32 rounds it)
    targets = [t_stop] if marks is None else [
        float(np.asarray(t, dtype)) for t in marks if t < t_end] + [t_stop]
    for target in targets:
        t_end_arr = device_array(target, dtype)
        seen = None
        while float(state.time) < target:
            state, seen, retries = _advance(state, params, ctx, stats, get_chunk, t_end_arr,
                                            dt_min_arr, max_steps, max_retries, fail,
                                            retries, t_stop, take if marks is None else None,
                                            observe_at, progress)
        if marks is not None and (not frames or frames[-1]["step"] != int(state.step)):
            fields, bits = seen if seen is not None else (None, 1)
            take(frame_of(state, fields if not int(bits) else
                          observe_at(state, ctx["nbrs"], params)))
    physics, search, nbrs = ctx["physics"], ctx["search"], ctx["nbrs"]
    stats.steps = int(state.step)
    stats.neighbor_capacity = int(nbrs.idx.shape[1])
    stats.list_info = list_stats(search, nbrs, nbrs.h)
    stats.programs_loaded = programs.COUNTS["loaded"] - counts["loaded"]
    stats.programs_compiled = programs.COUNTS["compiled"] - counts["compiled"]
    if not frames or frames[-1]["step"] != int(state.step):
        last = frame_of(state, observe_at(state, nbrs, params))
        if on_frame is not None:
            take(last)
        else:
            frames.append(last)  # the final frame, kept even without save_frames
    return RunResult(final=state, frames=frames, stats=stats, physics=physics, search=search,
                     nbrs=nbrs)


def _advance(state, params, ctx, stats, get_chunk, t_end_arr, dt_min_arr, max_steps,
             max_retries, fail, retries, t_stop, take, observe_at, progress):
    """One chunk towards ``t_end_arr`` and what follows from its status bits: ``(state,
    observed, retries)``; a recoverable chunk returns the state it started from."""
    if int(state.step) >= max_steps:
        raise fail("max_steps", f"stopped after max_steps = {max_steps} steps at t = "
                   f"{float(state.time):.6g} < t_end = {t_stop}", int(state.step), None,
                   state)
    physics, search, nbrs = ctx["physics"], ctx["search"], ctx["nbrs"]
    state, nbrs = ctx["place"](state), ctx["place"](nbrs)
    fn = get_chunk(physics, search, nbrs)
    t0 = _time.perf_counter()
    new_state, new_nbrs, status, bad_step, bad_particle, detail, seen = fn(
        state, nbrs, params, t_end_arr, dt_min_arr)
    status = int(status)
    stats.run_s += _time.perf_counter() - t0
    bad_step, bad_particle, detail = int(bad_step), int(bad_particle), int(detail)
    # An h solve that fails on non-finite values is not worth retrying.
    if status & NONFINITE and not status & (NEIGHBOR_OVERFLOW | H_BEYOND_LIST):
        status &= ~H_NOT_CONVERGED
    if status & NEIGHBOR_OVERFLOW:  # missing pairs can cause the h flags: grow first
        status &= ~(H_BEYOND_LIST | H_NOT_CONVERGED)
    recoverable = [(bit, fix) for bit, fix in RECOVERY if status & bit]
    if recoverable:
        retries += 1
        stats.retried_chunks += 1
        if retries > max_retries:
            steps = [s for s, _, _ in stats.recovered_at[-max_retries:]]
            if max(steps) != min(steps):
                # A deterministic run re-run from the same start meets its trouble at the
                # same step; here each retry (a differently sized list, so a different
                # summation order) met it elsewhere: round-off is being amplified.
                raise fail("unstable", f"the flow is unstable: {max_retries} retries of "
                           f"one chunk each met recoverable trouble (status {status}) at "
                           f"a different step, from {min(steps)} to {max(steps)}, so "
                           f"round-off differences grow (a time step past the stable "
                           f"limit or a growing mode; see the README's stability map)",
                           bad_step, bad_particle, new_state)
            raise fail("neighbors" if status & ~H_NOT_CONVERGED else "h_solve",
                       f"recoverable trouble (status {status}) persisted after "
                       f"{max_retries} retries at step {bad_step}", bad_step,
                       bad_particle, new_state)
        stats.recovered_at.append((bad_step, status, detail))
        ctx["state"], ctx["frozen"] = state, new_state
        try:
            for _, fix in recoverable:
                fix(ctx, status, detail)
            _reallocate(ctx)
        except _Fatal as err:
            raise fail(err.cause, f"{err.what} at step {bad_step}", bad_step,
                       bad_particle, new_state) from None
        except ValueError as err:  # the box cannot hold what the state now needs
            raise fail("h_too_large", f"h grew past what the box allows at step "
                       f"{bad_step} (particle {bad_particle}): {err}", bad_step,
                       bad_particle, new_state) from None
        return state, None, retries  # run the chunk again from its start
    for bit, cause, what in FATAL:
        if status & bit:
            raise fail(cause, f"{what} at step {bad_step}, particle {bad_particle}; the "
                       f"last good state is step {bad_step - 1} at t = "
                       f"{float(new_state.time):.6g}", bad_step, bad_particle, new_state)
    if int(new_state.step) == int(state.step):
        raise fail("stalled", f"a chunk made no progress at t = {float(state.time):.9g} "
                   f"< t_end = {t_stop}", int(state.step), None, state)
    retries = 0
    state = new_state
    stats.list_builds += int(new_nbrs.builds) - int(nbrs.builds)
    ctx["nbrs"] = nbrs = new_nbrs
    stats.chunks += 1
    if take is not None:
        fields, bits = seen
        take(frame_of(state, fields if not int(bits) else observe_at(state, nbrs, params)))
    if progress is not None:
        progress(state)
    if float(state.time) < t_stop and _worth_resizing(ctx, state, nbrs, stats, t_stop):
        search, nbrs = allocate(ctx["physics"], state.particles.position,
                                state.particles.smoothing_length, ctx["settings"],
                                previous=ctx["search"], margin=ctx["margin"])
        ctx["search"], ctx["nbrs"] = search, nbrs
        stats.resizes += 1
        stats.list_builds += 1
    return state, seen, retries

