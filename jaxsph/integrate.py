"""The leapfrog of SPEC.md section 7, as a ``lax.scan`` run in chunks.

::

    bootstrap:  v_pred = v, e_pred = e; CALCFORCE -> a, de/dt
    each step:  DRIFT1(dt/2): r += v dt/2; v_pred = v + a dt/2; e_pred = e + (de/dt) dt/2
                CALCFORCE     (neighbours, rho, P, c from e_pred; a, de/dt from v_pred)
                KICK(dt):     v += a dt;  e += (de/dt) dt
                DRIFT2(dt/2): r += v dt/2

Two entry points:

- :func:`simulate`: pure and differentiable; a fixed number of steps with ``lax.scan``
  (optionally in checkpointed chunks so reverse-mode memory stays small). Use it inside
  ``jax.grad``/``jax.vmap``; it does no host checks.
- :func:`run`: the host driver. It runs compiled chunks of ``chunk_steps`` steps and,
  after each, checks the status flags that the chunk raised:

  - neighbour-buffer overflow: re-allocate larger and run the chunk again from its start;
  - h grown past the list cutoff: rebuild with a larger cutoff, run the chunk again;
  - h solve not converged: more Newton iterations, run the chunk again;
  - a non-finite value or a time step below ``dt_min``: stop with
    :class:`SimulationError`, which names the step and the particle and carries the last
    good state and every frame saved so far.

  Inside a chunk, the state freezes at the first step that raises a flag, so the chunk's
  output is always the last good state.

The run ends exactly at ``t_end``: the last step is shortened to land on it.
"""

from __future__ import annotations

import time as _time
from collections.abc import Callable
from dataclasses import dataclass, field

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from .neighbors import NeighborSearch, NeighborSettings, make_neighbor_search, make_space
from .physics.forces import Derivatives, calcforce
from .state import Params, Particles, Physics, validate_params, validate_particles

# Status bits raised inside a chunk.
NONFINITE = 1
NEIGHBOR_OVERFLOW = 2
H_BEYOND_CUTOFF = 4
DT_COLLAPSE = 8
H_NOT_CONVERGED = 16
NEGATIVE_ENERGY = 32


class SimState(eqx.Module):
    """Integrator state: the particles plus the derivatives of the last CALCFORCE.

    Attributes:
        particles: r, v, e, m, h at ``time``.
        derivs: a, de/dt, rho, P, c, ... from the last force evaluation, which ran at the
            predicted mid-step state (r + v dt/2, v_pred, e_pred); used by the next DRIFT1
            and for the next dt. For rho and P at ``time`` itself use
            :func:`make_observer` (the saved frames do).
        time: scalar.
        step: scalar int, steps taken.
    """

    particles: Particles
    derivs: Derivatives
    time: Array
    step: Array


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


def _force(physics: Physics, displacement, particles: Particles, position, velocity, energy,
           idx, params: Params) -> Derivatives:
    return calcforce(position, velocity, energy, particles.mass, particles.smoothing_length,
                     idx, params, physics, displacement)


def bootstrap(particles: Particles, nbrs, params: Params, physics: Physics,
              time: float | Array = 0.0) -> SimState:
    """DRIFT1(0) and the first CALCFORCE: ``v_pred = v, e_pred = e``."""
    displacement, _ = make_space(physics)
    d = _force(physics, displacement, particles, particles.position, particles.velocity,
               particles.internal_energy, nbrs.idx, params)
    p = Particles(particles.position, particles.velocity, particles.internal_energy,
                  particles.mass, d.smoothing_length)
    dtype = particles.position.dtype
    return SimState(p, d, jnp.asarray(time, dtype), jnp.asarray(0, jnp.int32))


def make_step(physics: Physics, search: NeighborSearch,
              fixed_dt: float | None = None) -> Callable:
    """``step(state, nbrs, params, t_end) -> (state, nbrs)``: one leapfrog step.

    ``dt`` is ``fixed_dt`` if given, else the criteria of the last CALCFORCE; it is
    shortened so that the step lands exactly on ``t_end`` and is 0 once there.
    """
    displacement, shift = make_space(physics)

    def step(state: SimState, nbrs, params: Params, t_end: Array):
        p, d = state.particles, state.derivs
        dt = jnp.asarray(fixed_dt, d.dt.dtype) if fixed_dt is not None else d.dt
        remaining = jnp.maximum(t_end - state.time, 0.0)
        last = dt >= remaining
        dt = jnp.where(last, remaining, dt)
        half = 0.5 * dt
        r = shift(p.position, p.velocity * half)                       # DRIFT1
        v_pred = p.velocity + d.accel * half
        e_pred = p.internal_energy + d.dedt * half
        nbrs = search.update(r, nbrs)
        new = _force(physics, displacement, p, r, v_pred, e_pred, nbrs.idx, params)  # CALCFORCE
        v = p.velocity + new.accel * dt                                 # KICK
        e = p.internal_energy + new.dedt * dt
        r = shift(r, v * half)                                         # DRIFT2
        particles = Particles(r, v, e, p.mass, new.smoothing_length)
        t = jnp.where(last, t_end, state.time + dt)
        return SimState(particles, new, t, state.step + 1), nbrs

    return step


def simulate(particles: Particles, params: Params, physics: Physics, search: NeighborSearch,
             nbrs, n_steps: int, *, fixed_dt: float | None = None, t_end: float = np.inf,
             checkpoint_every: int | None = None, save_every: int | None = None):
    """Differentiable run of ``n_steps`` leapfrog steps from ``particles``.

    Pure: jit it with ``physics``, ``search``, ``n_steps``, ``fixed_dt``,
    ``checkpoint_every`` and ``save_every`` static, or differentiate it directly. ``nbrs``
    comes from ``search.allocate`` on the host; size it generously, since nothing here
    re-allocates (check ``nbrs.did_buffer_overflow`` on the result).

    Args:
        checkpoint_every: if set, the scan runs in chunks of this many steps, each under
            ``jax.checkpoint``, so reverse mode stores one state per chunk.
        save_every: if set, also return the states every ``save_every`` steps (stacked).

    Returns:
        ``(final_state, nbrs)`` or ``(final_state, nbrs, saved)``.
    """
    step = make_step(physics, search, fixed_dt)
    t_end = jnp.asarray(t_end, particles.position.dtype)
    state = bootstrap(particles, nbrs, params, physics)

    def body(carry, _):
        s, nb = carry
        return step(s, nb, params, t_end), None

    def run_steps(carry, k):
        return jax.lax.scan(body, carry, None, length=k)[0]

    def block(carry, k):
        if checkpoint_every is None:
            return run_steps(carry, k)
        outer, rest = divmod(k, checkpoint_every)
        inner = jax.checkpoint(lambda c: run_steps(c, checkpoint_every))
        carry = jax.lax.scan(lambda c, _: (inner(c), None), carry, None, length=outer)[0]
        return run_steps(carry, rest) if rest else carry

    carry = (state, nbrs)
    if save_every is None:
        state, nbrs = block(carry, n_steps)
        return state, nbrs
    n_saves, rest = divmod(n_steps, save_every)

    def save_body(c, _):
        c = block(c, save_every)
        return c, c[0]

    carry, saved = jax.lax.scan(save_body, carry, None, length=n_saves)
    if rest:
        carry = block(carry, rest)
    return carry[0], carry[1], saved


def simulation_status(state: SimState, nbrs, search: NeighborSearch, physics: Physics) -> int:
    """Status bits of a :func:`simulate` result (host side); 0 means clean.

    :func:`simulate` does no host checks, so call this on its output: it reports a
    neighbour overflow (sticky in ``nbrs``), h grown past the list's cutoff, a non-finite
    or negative-energy state and an unconverged h solve, as the bits of this module.
    """
    code, _ = _status_of(state, nbrs, search, physics, jnp.asarray(0.0, state.time.dtype))
    return int(code)


# ----------------------------------------------------------------------------- host driver


@dataclass
class RunStats:
    """Counters and timings of a :func:`run` (seconds)."""

    steps: int = 0
    chunks: int = 0
    setup_s: float = 0.0  # validation, allocation, initial h solve, bootstrap (with compiling)
    compile_s: float = 0.0  # compiling the step chunks
    run_s: float = 0.0
    reallocations: int = 0
    cutoff_rebuilds: int = 0
    h_iteration_raises: int = 0
    retried_chunks: int = 0
    neighbor_capacity: int = 0
    r_cutoff: float = 0.0
    recovered_at: list = field(default_factory=list)  # (step, cause) of each recovery


@dataclass
class RunResult:
    """What :func:`run` returns: the final state, the saved frames and the stats."""

    final: SimState
    frames: list = field(default_factory=list)
    stats: RunStats = field(default_factory=RunStats)
    physics: Physics | None = None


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
    }


def make_observer(physics: Physics, search: NeighborSearch) -> Callable:
    """``observe(state, nbrs, params) -> dict``: rho, P, c and h at the state's own time.

    The integrator's density comes from the mid-step CALCFORCE; output frames need the
    density and pressure of the end-of-step positions and energies, so this runs one
    density pass (with the h solve) there. Host function; compiles once per list shape.
    """
    from .neighbors import pair_geometry
    from .physics.density import compute_density
    from .physics.eos import pressure_and_sound_speed

    displacement, _ = make_space(physics)

    def evaluate(p: Particles, idx, params):
        pairs = pair_geometry(p.position, idx, displacement)
        dens = compute_density(pairs, p.mass, p.smoothing_length, physics)
        P, c = pressure_and_sound_speed(dens.density, p.internal_energy, params, physics)
        return {"density": dens.density, "pressure": P, "sound_speed": c,
                "smoothing_length": dens.smoothing_length}

    @jax.jit
    def with_update(state, nbrs, params):
        nb = search.update(state.particles.position, nbrs)
        return evaluate(state.particles, nb.idx, params), nb.did_buffer_overflow

    fresh = jax.jit(evaluate)

    def observe(state: SimState, nbrs, params: Params) -> dict:
        out, overflow = with_update(state, nbrs, params)
        if bool(overflow):
            nb = search.allocate(state.particles.position)
            out = fresh(state.particles, nb.idx, params)
        return out

    return observe


def _tree_where(keep, new, old):
    return jax.tree.map(lambda a, b: jnp.where(keep, a, b), new, old)


def _status_of(state: SimState, nbrs, search: NeighborSearch, physics: Physics, dt_min):
    """Status bits and the particle to blame, for a state just produced by a step."""
    p, d = state.particles, state.derivs
    per_particle = (
        jnp.all(jnp.isfinite(p.position), axis=1) & jnp.all(jnp.isfinite(p.velocity), axis=1)
        & jnp.isfinite(p.internal_energy) & jnp.isfinite(p.smoothing_length)
        & jnp.isfinite(d.density) & jnp.isfinite(d.pressure)
        & jnp.all(jnp.isfinite(d.accel), axis=1) & jnp.isfinite(d.dedt)
        & jnp.isfinite(d.sound_speed))
    nonfinite = ~jnp.all(per_particle) | ~jnp.isfinite(state.time)
    code = jnp.where(nonfinite, NONFINITE, 0)
    particle = jnp.where(nonfinite, jnp.argmin(per_particle), -1)
    negative = p.internal_energy < 0
    code = code | jnp.where(jnp.any(negative), NEGATIVE_ENERGY, 0)
    particle = jnp.where((particle < 0) & jnp.any(negative), jnp.argmax(negative), particle)
    code = code | jnp.where(nbrs.did_buffer_overflow, NEIGHBOR_OVERFLOW, 0)
    support = physics.kernel_obj.support
    beyond = support * jnp.max(p.smoothing_length) > search.r_cutoff
    code = code | jnp.where(beyond, H_BEYOND_CUTOFF, 0)
    particle = jnp.where((particle < 0) & beyond, jnp.argmax(p.smoothing_length), particle)
    if physics.adaptive_h:
        code = code | jnp.where(d.h_residual > physics.h_tolerance, H_NOT_CONVERGED, 0)
    collapse = d.dt < dt_min
    code = code | jnp.where(collapse, DT_COLLAPSE, 0)
    particle = jnp.where((particle < 0) & collapse, d.dt_limiter, particle)
    return code.astype(jnp.int32), particle.astype(jnp.int32)


def make_chunk(physics: Physics, search: NeighborSearch, n_steps: int,
               fixed_dt: float | None = None) -> Callable:
    """``chunk(state, nbrs, params, t_end, dt_min) -> (state, nbrs, status, bad_step, particle)``.

    Runs up to ``n_steps`` steps (no-ops once ``t_end`` is reached). At the first step that
    raises a status bit the state freezes (that step is discarded), so the returned state
    is the last good one; ``bad_step`` is the number of the discarded step.
    """
    step = make_step(physics, search, fixed_dt)

    def chunk(state, nbrs, params, t_end, dt_min):
        def body(carry, _):
            s, nb, status, bad_step, bad_particle = carry
            active = (s.time < t_end) & (status == 0)
            s_new, nb_new = jax.lax.cond(active, lambda: step(s, nb, params, t_end),
                                         lambda: (s, nb))
            code, particle = _status_of(s_new, nb_new, search, physics, dt_min)
            code = jnp.where(active, code, 0)
            keep = code == 0
            s = _tree_where(keep, s_new, s)
            nb = _tree_where(keep, nb_new, nb)
            first = (code != 0) & (status == 0)
            bad_step = jnp.where(first, s_new.step, bad_step)
            bad_particle = jnp.where(first, particle, bad_particle)
            return (s, nb, status | code, bad_step, bad_particle), None

        init = (state, nbrs, jnp.zeros((), jnp.int32), jnp.asarray(-1, jnp.int32),
                jnp.asarray(-1, jnp.int32))
        out, _ = jax.lax.scan(body, init, None, length=n_steps)
        return out

    return chunk


def _converge_h(particles: Particles, physics: Physics, search: NeighborSearch, nbrs,
                iterations: int = 50):
    """Solve the initial h to tolerance on the host (the scene's h is only a guess)."""
    from .neighbors import pair_geometry
    from .physics.density import solve_smoothing_length

    displacement, _ = make_space(physics)

    @jax.jit
    def solve(pos, idx, mass, h):
        pairs = pair_geometry(pos, idx, displacement)
        h, _, _, res = solve_smoothing_length(pairs, mass, h, physics, iterations=iterations)
        return h, res

    return solve(particles.position, nbrs.idx, particles.mass, particles.smoothing_length)


def prepare(particles: Particles, params: Params, physics: Physics,
            settings: NeighborSettings | None = None):
    """Validate, allocate the neighbour list and solve the initial h (host side).

    Returns ``(particles, search, nbrs)`` with h converged (adaptive h) and a list whose
    cutoff covers every support.
    """
    validate_particles(particles, physics)
    validate_params(params)
    particles = particles.astype(physics.dtype)
    settings = settings or NeighborSettings()
    search = make_neighbor_search(physics, float(jnp.max(particles.smoothing_length)), settings)
    nbrs = search.allocate(particles.position)
    if physics.adaptive_h:
        for _ in range(10):
            h, res = _converge_h(particles, physics, search, nbrs)
            if not np.isfinite(float(res)):
                raise ValueError("the initial smoothing-length solve gave a non-finite value; "
                                 "check masses and positions")
            particles = Particles(particles.position, particles.velocity,
                                  particles.internal_energy, particles.mass, h)
            support_h = physics.kernel_obj.support * float(jnp.max(h))
            if support_h <= search.r_cutoff and not bool(nbrs.did_buffer_overflow):
                if float(res) > physics.h_tolerance:
                    raise ValueError(f"the initial smoothing-length solve did not reach "
                                     f"h_tol = {physics.h_tolerance:g} "
                                     f"(residual {float(res):.3g})")
                break
            search = make_neighbor_search(physics, float(jnp.max(h)), settings)
            nbrs = search.allocate(particles.position)
        else:
            raise ValueError("the initial smoothing lengths did not settle within 10 rebuilds")
    return particles, search, nbrs


def run(particles: Particles, params: Params, physics: Physics, t_end: float, *,
        fixed_dt: float | None = None, chunk_steps: int = 100, max_steps: int = 10_000_000,
        dt_min: float | None = None, neighbor: NeighborSettings | None = None,
        save_frames: bool = True, progress: Callable[[SimState], None] | None = None,
        max_retries: int = 20, max_h_raises: int = 4) -> RunResult:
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
        max_retries: re-runs of one chunk (neighbour trouble) before giving up.
        max_h_raises: times the Newton iterations of the h solve may grow by 2.

    Raises:
        ValueError: bad input (before anything compiles).
        SimulationError: non-finite values, collapsing time step, or unrecoverable
            neighbour trouble; carries the last good state and the frames so far.
    """
    if not (np.isfinite(t_end) and t_end > 0):
        raise ValueError(f"t_end must be finite and > 0, got {t_end}")
    if fixed_dt is not None and not (np.isfinite(fixed_dt) and fixed_dt > 0):
        raise ValueError(f"fixed_dt must be finite and > 0, got {fixed_dt}")
    if chunk_steps < 1:
        raise ValueError(f"chunk_steps must be >= 1, got {chunk_steps}")
    settings = neighbor or NeighborSettings()
    stats = RunStats()
    t_setup = _time.perf_counter()
    particles, search, nbrs = prepare(particles, params, physics, settings)
    params = params.astype(physics.dtype)
    dtype = particles.position.dtype
    state = jax.jit(bootstrap, static_argnames=("physics",))(particles, nbrs, params,
                                                             physics=physics)
    jax.block_until_ready(state)
    stats.setup_s = _time.perf_counter() - t_setup
    first_dt = fixed_dt if fixed_dt is not None else float(state.derivs.dt)
    if not np.isfinite(float(state.derivs.dt)) and fixed_dt is None:
        first_dt = t_end
    if dt_min is None:  # with a fixed step the criteria only advise; nothing collapses
        dt_min = 1e-6 * first_dt if fixed_dt is None else 0.0
    frames = [frame_of(state)] if save_frames else []
    t_end_arr = jnp.asarray(t_end, dtype)
    dt_min_arr = jnp.asarray(dt_min, dtype)
    compiled = {}
    observers = {}

    def get_chunk(search, physics, nbrs):
        # The dict values hold ``search`` alive, so its id cannot be reused meanwhile.
        key = (id(search), physics, nbrs.idx.shape, nbrs.cell_list_capacity)
        if key not in compiled:
            fn = jax.jit(make_chunk(physics, search, chunk_steps, fixed_dt))
            t0 = _time.perf_counter()
            compiled[key] = (search, fn.lower(state, nbrs, params, t_end_arr,
                                              dt_min_arr).compile())
            stats.compile_s += _time.perf_counter() - t0
        return compiled[key][1]

    def observe(state, nbrs, params):
        key = (id(search), physics)
        if key not in observers:
            observers[key] = (search, make_observer(physics, search))
        return observers[key][1](state, nbrs, params)

    retries = 0
    recoverable = NEIGHBOR_OVERFLOW | H_BEYOND_CUTOFF | H_NOT_CONVERGED
    t_stop = float(t_end_arr)  # t_end as the run's dtype represents it (f32 rounds it)
    while float(state.time) < t_stop:
        if int(state.step) >= max_steps:
            raise SimulationError(f"stopped after max_steps = {max_steps} steps at t = "
                                  f"{float(state.time):.6g} < t_end = {t_end}",
                                  cause="max_steps", step=int(state.step), particle=None,
                                  last_good=state, frames=frames)
        fn = get_chunk(search, physics, nbrs)
        t0 = _time.perf_counter()
        new_state, new_nbrs, status, bad_step, bad_particle = fn(
            state, nbrs, params, t_end_arr, dt_min_arr)
        status = int(status)
        stats.run_s += _time.perf_counter() - t0
        bad_step, bad_particle = int(bad_step), int(bad_particle)
        # Recoverable list trouble first: a truncated list can itself cause the other
        # flags. An h solve that fails on non-finite values is not worth retrying.
        if status & NONFINITE and not status & (NEIGHBOR_OVERFLOW | H_BEYOND_CUTOFF):
            status &= ~H_NOT_CONVERGED
        if status & H_NOT_CONVERGED and stats.h_iteration_raises >= max_h_raises:
            raise SimulationError(
                f"the smoothing-length solve did not reach h_tol = {physics.h_tolerance:g} at "
                f"step {bad_step} even with {physics.h_iterations} Newton iterations",
                cause="h_solve", step=bad_step, particle=bad_particle, last_good=new_state,
                frames=frames)
        if status & recoverable:
            retries += 1
            stats.retried_chunks += 1
            if retries > max_retries:
                what = ("the smoothing-length solve did not converge"
                        if status & H_NOT_CONVERGED else "neighbour-list trouble persisted")
                raise SimulationError(
                    f"{what} (status {status}) after {max_retries} retries at step {bad_step}",
                    cause="h_solve" if status & H_NOT_CONVERGED else "neighbors",
                    step=bad_step, particle=bad_particle, last_good=new_state, frames=frames)
            stats.recovered_at.append((bad_step, status))
            if status & H_NOT_CONVERGED:
                physics = physics.replace(h_iterations=physics.h_iterations + 2)
                stats.h_iteration_raises += 1
            if status & H_BEYOND_CUTOFF:
                # Size the new cutoff from the h that broke the old one (the frozen state
                # is the step before; grow from the larger of the two).
                h_max = max(float(jnp.max(new_state.particles.smoothing_length)),
                            search.r_cutoff / physics.kernel_obj.support) * 1.1
                try:
                    search = make_neighbor_search(physics, h_max, settings)
                except ValueError as err:
                    raise SimulationError(
                        f"h grew past what the box allows at step {bad_step} (particle "
                        f"{bad_particle}): {err}", cause="h_too_large", step=bad_step,
                        particle=bad_particle, last_good=new_state, frames=frames) from None
                nbrs = search.allocate(state.particles.position)
                stats.cutoff_rebuilds += 1
            elif status & NEIGHBOR_OVERFLOW:
                nbrs = _grow(search, state, new_state, nbrs)
                stats.reallocations += 1
            continue  # run the chunk again from its start
        if status & NONFINITE:
            msg = (f"non-finite value at step {bad_step}, particle {bad_particle}; the last "
                   f"good state is step {bad_step - 1} at t = {float(new_state.time):.6g}")
            raise SimulationError(msg, cause="nonfinite", step=bad_step, particle=bad_particle,
                                  last_good=new_state, frames=frames)
        if status & NEGATIVE_ENERGY:
            msg = (f"negative internal energy at step {bad_step}, particle {bad_particle}; the "
                   f"last good state is step {bad_step - 1} at t = {float(new_state.time):.6g}")
            raise SimulationError(msg, cause="negative_energy", step=bad_step,
                                  particle=bad_particle, last_good=new_state, frames=frames)
        if status & DT_COLLAPSE:
            msg = (f"time step collapsed below dt_min = {dt_min:.3g} at step {bad_step} "
                   f"(after t = {float(new_state.time):.6g}), set by particle {bad_particle}")
            raise SimulationError(msg, cause="dt_collapse", step=bad_step,
                                  particle=bad_particle, last_good=new_state, frames=frames)
        if int(new_state.step) == int(state.step):
            raise SimulationError(  # a guard: a clean chunk must advance
                f"a chunk made no progress at t = {float(state.time):.9g} < t_end = {t_stop}",
                cause="stalled", step=int(state.step), particle=None, last_good=state,
                frames=frames)
        retries = 0
        state, nbrs = new_state, new_nbrs
        stats.chunks += 1
        if save_frames:
            frames.append(frame_of(state, observe(state, nbrs, params)))
        if progress is not None:
            progress(state)
    stats.steps = int(state.step)
    stats.neighbor_capacity = int(nbrs.idx.shape[1])
    stats.r_cutoff = search.r_cutoff
    if not frames or frames[-1]["step"] != int(state.step):
        frames.append(frame_of(state, observe(state, nbrs, params)))
    return RunResult(final=state, frames=frames, stats=stats, physics=physics)


def _grow(search: NeighborSearch, start: SimState, frozen: SimState, old):
    """A list allocated at the chunk start, larger than the one that overflowed.

    The target capacity is the larger of what the last good (frozen) state needs, with the
    usual headroom, and 1.5 times the old capacity, so each retry grows the list.
    """
    at_overflow = search.allocate(frozen.particles.position)
    need = max(at_overflow.idx.shape[1], int(np.ceil(1.5 * old.idx.shape[1])))
    base = search.allocate(start.particles.position)
    extra = max(0, need - base.idx.shape[1])
    grown = search.allocate(start.particles.position, extra_capacity=extra)
    return grown
