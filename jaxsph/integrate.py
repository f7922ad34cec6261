"""The leapfrog of SPEC.md section 7, as a ``lax.scan``: the pure, differentiable part.

::

    bootstrap:  v_pred = v, e_pred = e; CALCFORCE -> a, de/dt
    each step:  DRIFT1(dt/2): r += v dt/2; v_pred = v + a dt/2; e_pred = e + (de/dt) dt/2
                CALCFORCE     (neighbours, rho, P, c from e_pred; a, de/dt from v_pred)
                KICK(dt):     v += a dt;  e += (de/dt) dt
                DRIFT2(dt/2): r += v dt/2

- :func:`simulate`: a fixed number of steps with ``lax.scan`` (optionally in checkpointed
  chunks so that reverse-mode memory stays small). Use it inside ``jax.grad``/``jax.vmap``;
  it does no host checks (see :func:`simulation_status`).
- :func:`make_chunk`: the compiled unit of the host driver (:mod:`jaxsph.driver`): up to k
  steps that freeze at the first step raising a status bit, so its output is always the
  last good state. :func:`compile_chunk` compiles it as the driver runs it: one loop, or
  for large smooth lists one step (:func:`make_chunk_body`) called k times from the host
  (:func:`make_dispatched_chunk`), which XLA's CPU runtime runs faster. The driver takes
  the bootstrap from the same program (its ``boot`` pass from a :func:`blank_state`), so a
  run compiles no program for it.

The run ends exactly at ``t_end``: the last step is shortened to land on it.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from . import programs
from ._host import device_array
from .boundary import outside_walls
from .neighbors import NeighborList, NeighborSearch, make_space
from .pairs import make_pairs
from .physics.density import compute_density
from .physics.eos import pressure_and_sound_speed
from .physics.forces import Derivatives, calcforce
from .state import Params, Particles, Physics

# CALCFORCE as one jitted function that the bootstrap and the step both call: JAX keeps the
# trace of a jitted function for its argument types, so a run traces CALCFORCE once instead
# of once for the bootstrap and again inside the chunk (XLA inlines the call: the compiled
# step is the same). The step passes the last accelerations only where the cd10 switch
# reads them, so that its call has the bootstrap's signature otherwise.
_calcforce = jax.jit(calcforce, static_argnums=(7, 8))

# Status bits raised inside a chunk.
NONFINITE = 1
NEIGHBOR_OVERFLOW = 2  # a list, cell, large-set or ghost buffer is full
H_BEYOND_LIST = 4  # an h grew past the list's margin (its pairs may be missing)
DT_COLLAPSE = 8
H_NOT_CONVERGED = 16
NEGATIVE_ENERGY = 32
WALL_CROSSED = 64  # a particle went through a reflecting wall
H_BEYOND_CUTOFF = H_BEYOND_LIST  # the name before per-particle lists


class SimState(eqx.Module):
    """Integrator state: the particles plus the derivatives of the last CALCFORCE.

    Attributes:
        particles: r, v, e, m, h at ``time``.
        derivs: a, de/dt, rho, P, c, ... from the last force evaluation, which ran at the
            predicted mid-step state (r + v dt/2, v_pred, e_pred); used by the next DRIFT1
            and for the next dt. For rho and P at ``time`` itself use
            :func:`jaxsph.driver.make_observer` (the saved frames do).
        time: scalar.
        step: scalar int, steps taken.
    """

    particles: Particles
    derivs: Derivatives
    time: Array
    step: Array


def _start_alpha(particles: Particles, params: Params, physics: Physics) -> Array | None:
    """The particles' alpha before the first evaluation: their own, or the switch's start
    value where they have none (None without a per-particle switch)."""
    if not physics.alpha_switch:
        return None
    if particles.alpha is not None:
        return particles.alpha
    return jnp.full_like(particles.internal_energy, 1.0) * _switch_start(params, physics)


def _switch_start(params: Params, physics: Physics):
    """The alpha a per-particle switch starts from: cd10 at its floor, mm97 at its ceiling."""
    return params.alpha_min if physics.viscosity_switch == "cd10" else params.alpha


def bootstrap(particles: Particles, nbrs: NeighborList, params: Params, physics: Physics,
              search: NeighborSearch, time: float | Array = 0.0) -> SimState:
    """DRIFT1(0) and the first CALCFORCE: ``v_pred = v, e_pred = e``. With the mm97 switch,
    particles without an alpha start at the switch's ceiling ``params.alpha``; with cd10 at
    its floor ``params.alpha_min`` (raised at once where the first evaluation sees a
    converging flow)."""
    alpha = _start_alpha(particles, params, physics)
    d = _calcforce(particles.position, particles.velocity, particles.internal_energy,
                   particles.mass, particles.smoothing_length, nbrs, params, physics, search,
                   alpha, None)
    if d.alpha_loc is not None:
        alpha = jnp.maximum(alpha, d.alpha_loc)
    p = Particles(particles.position, particles.velocity, particles.internal_energy,
                  particles.mass, d.smoothing_length, alpha)
    dtype = particles.position.dtype
    return SimState(p, d, jnp.asarray(time, dtype), jnp.asarray(0, jnp.int32))


def blank_state(particles: Particles, params: Params, physics: Physics) -> SimState:
    """The state before the first CALCFORCE: :func:`bootstrap`'s particles (alpha set as
    there) with zero derivatives, at time 0 and step 0. A chunk run with ``boot``
    (:func:`make_chunk`) turns it into :func:`bootstrap`'s state with the chunk's own step
    of length zero, so the driver compiles no bootstrap program of its own. The leaves have
    the shapes and dtypes of :func:`bootstrap`'s (a test holds them to it), so the chunk
    compiled for this state runs the states it returns.

    Batched particles and params (a leading member axis: :func:`make_ensemble_chunk`'s)
    give the batch of blank states, one scalar a member."""
    p = particles
    dtype = p.position.dtype
    lead = p.internal_energy.shape[:-1]  # () for one state, (m,) for a batch of members
    if lead and physics.alpha_switch and p.alpha is None:  # each member's own start value
        alpha = device_array(np.asarray(_switch_start(params, physics), dtype)[:, None]
                             * np.ones(p.internal_energy.shape, dtype))
    else:
        alpha = _start_alpha(p, params, physics)
    zeros = device_array(np.zeros(p.internal_energy.shape, dtype))  # no program compiled
    scalar = device_array(np.zeros(lead, dtype))
    count = device_array(np.zeros(lead, np.int32))
    mm97 = physics.viscosity_switch in ("mm97", "mm97_balsara")
    d = Derivatives(accel=device_array(np.zeros(p.position.shape, dtype)), dedt=zeros,
                    density=zeros, pressure=zeros, sound_speed=zeros,
                    smoothing_length=p.smoothing_length, omega=zeros, dt=scalar,
                    dt_limiter=device_array(np.zeros(lead, jax.dtypes.canonicalize_dtype(int))),
                    h_residual=scalar,
                    overflow=count, dalpha_dt=zeros if mm97 else None,
                    alpha_loc=zeros if physics.viscosity_switch == "cd10" else None)
    p = Particles(p.position, p.velocity, p.internal_energy, p.mass, p.smoothing_length, alpha)
    return SimState(p, d, scalar, count)


def _bounded_alpha(alpha: Array) -> Array:
    """A switch's alpha after an explicit update, kept >= 0 (a step longer than the decay
    time would overshoot the floor)."""
    return jnp.maximum(alpha, 0.0)


def _decayed_alpha(alpha: Array, d: Derivatives, params: Params, dt: Array) -> Array:
    """The cd10 switch's alpha after a step: up to ``alpha_loc`` at once where it is higher,
    then an exact exponential decay towards it on ``tau = h / (sigma c)``."""
    loc = d.alpha_loc
    rate = params.sigma * d.sound_speed / d.smoothing_length
    return loc + (jnp.maximum(alpha, loc) - loc) * jnp.exp(-rate * dt)


def _halves(physics: Physics, search: NeighborSearch, fixed_dt: float | None):
    """The two halves of a step around its neighbour update: ``predict(state, t_end,
    scale) -> mid`` (the step length and DRIFT1) and ``correct(state, mid, nbrs, params,
    t_end) -> state`` (CALCFORCE, KICK, DRIFT2)."""
    _, shift = make_space(physics)

    def predict(state: SimState, t_end: Array, scale):
        p, d = state.particles, state.derivs
        dt = jnp.asarray(fixed_dt, d.dt.dtype) if fixed_dt is not None else d.dt
        dt = dt * scale
        remaining = jnp.maximum(t_end - state.time, 0.0)
        last = dt >= remaining
        dt = jnp.where(last, remaining, dt)
        half = 0.5 * dt
        r = shift(p.position, p.velocity * half)                       # DRIFT1
        v_pred = p.velocity + d.accel * half
        e_pred = p.internal_energy + d.dedt * half
        if p.alpha is None or d.dalpha_dt is None:  # cd10: alpha moves only in correct
            a_pred = p.alpha
        else:
            a_pred = _bounded_alpha(p.alpha + d.dalpha_dt * half)
        return r, v_pred, e_pred, dt, last, a_pred

    def correct(state: SimState, mid, nbrs: NeighborList, params: Params, t_end: Array):
        p = state.particles
        r, v_pred, e_pred, dt, last, a_pred = mid
        a_prev = state.derivs.accel if physics.viscosity_switch == "cd10" else None
        new = _calcforce(r, v_pred, e_pred, p.mass, p.smoothing_length, nbrs, params,
                         physics, search, a_pred, a_prev)               # CALCFORCE
        v = p.velocity + new.accel * dt                                 # KICK
        e = p.internal_energy + new.dedt * dt
        if p.alpha is None:
            alpha = None
        elif new.alpha_loc is not None:
            alpha = _decayed_alpha(p.alpha, new, params, dt)
        else:
            alpha = _bounded_alpha(p.alpha + new.dalpha_dt * dt)
        r = shift(r, v * 0.5 * dt)                                     # DRIFT2
        particles = Particles(r, v, e, p.mass, new.smoothing_length, alpha)
        t = jnp.where(last, t_end, state.time + dt)
        return SimState(particles, new, t, state.step + 1)

    return predict, correct


def make_step(physics: Physics, search: NeighborSearch,
              fixed_dt: float | None = None) -> Callable:
    """``step(state, nbrs, params, t_end, scale=1) -> (state, nbrs)``: one leapfrog step.

    ``dt`` is ``fixed_dt`` if given, else the criteria of the last CALCFORCE, times
    ``scale``; it is shortened so that the step lands exactly on ``t_end`` and is 0 once
    there.
    """
    predict, correct = _halves(physics, search, fixed_dt)

    def step(state: SimState, nbrs: NeighborList, params: Params, t_end: Array,
             scale: Array | float = 1.0):
        mid = predict(state, t_end, scale)
        nbrs = search.update(mid[0], state.particles.smoothing_length, nbrs)
        return correct(state, mid, nbrs, params, t_end), nbrs

    return step


def shared_update(search: NeighborSearch, position: Array, h: Array,
                  nbrs: NeighborList) -> NeighborList:
    """:meth:`NeighborSearch.update` of a batch (leading member axis on every argument),
    with one rebuild decision for the whole batch: every member's list is rebuilt when any
    member needs it. Under ``vmap`` a per-member ``lax.cond`` becomes a ``select`` that
    builds every list at every step; here the predicate is a scalar, so the builds run
    only on the steps that need them, for every member, one after the other (``lax.map``:
    a vmapped cell-list build measured 1.6-1.8 us per particle against 1.0 for one member
    alone). Any list built at or after a member's own need holds its pairs, so the results
    are those of the members run one by one, up to the summation order of rebuilt lists."""
    need = jnp.any(jax.vmap(search.needs_rebuild)(position, h, nbrs))
    kept = eqx.tree_at(lambda nb: nb.h_last, nbrs, jax.lax.stop_gradient(h))

    def build_all():
        return jax.lax.map(lambda a: search.build(*a), (position, h, nbrs))

    return jax.lax.cond(need, build_all, lambda: kept)


def make_ensemble_step(physics: Physics, search: NeighborSearch,
                       fixed_dt: float | None = None) -> Callable:
    """:func:`make_step` over a batch of members (a leading axis on the state, the lists
    and ``params``), the neighbour update shared (:func:`shared_update`)."""
    predict, correct = _halves(physics, search, fixed_dt)

    def step(states: SimState, nbrs: NeighborList, params: Params, t_end: Array,
             scale: Array | float = 1.0):
        mid = jax.vmap(predict, in_axes=(0, None, None))(states, t_end, scale)
        nbrs = shared_update(search, mid[0], states.particles.smoothing_length, nbrs)
        new = jax.vmap(correct, in_axes=(0, 0, 0, 0, None))(states, mid, nbrs, params, t_end)
        return new, nbrs

    return step


def simulate(particles: Particles, params: Params, physics: Physics, search: NeighborSearch,
             nbrs: NeighborList, n_steps: int, *, fixed_dt: float | None = None,
             t_end: float = np.inf, checkpoint_every: int | None = None,
             save_every: int | None = None):
    """Differentiable run of ``n_steps`` leapfrog steps from ``particles``.

    Pure: jit it with ``physics``, ``search``, ``n_steps``, ``fixed_dt``,
    ``checkpoint_every`` and ``save_every`` static, or differentiate it directly. ``search``
    and ``nbrs`` come from :func:`jaxsph.prepare` (or :func:`jaxsph.neighbors.allocate`);
    size them generously, since nothing here re-allocates, and check the result with
    :func:`simulation_status`.

    Args:
        checkpoint_every: if set, the scan runs in chunks of this many steps, each under
            ``jax.checkpoint``, so reverse mode stores one state per chunk. A tuple
            ``(k1, k2, ...)`` nests them: chunks of k1 steps made of checkpointed chunks of
            k2, ... (``(100, 10, 1)``: one state per 100 steps, per 10 within the chunk being
            differentiated, and one step's intermediates at a time).
        save_every: if set, also return the states every ``save_every`` steps (stacked).

    Returns:
        ``(final_state, nbrs)`` or ``(final_state, nbrs, saved)``.
    """
    step = make_step(physics, search, fixed_dt)
    t_end = jnp.asarray(t_end, particles.position.dtype)
    state = bootstrap(particles, nbrs, params, physics, search)
    return _scan_steps(step, state, nbrs, params, t_end, n_steps, checkpoint_every,
                       save_every)


def simulate_ensemble(particles: Particles, params: Params, physics: Physics,
                      search: NeighborSearch, nbrs: NeighborList, n_steps: int, *,
                      fixed_dt: float | None = None, t_end: float = np.inf,
                      checkpoint_every: int | None = None, save_every: int | None = None):
    """:func:`simulate` of a batch of members in one program.

    ``particles``, ``params`` and ``nbrs`` carry a leading member axis (members share one
    particle count and one ``search``: see :func:`jaxsph.batch.batch_lists`). Equivalent
    to ``jax.vmap`` of :func:`simulate`, except that the neighbour lists are rebuilt on one
    decision for the whole batch (:func:`shared_update`) instead of on every step for every
    member, which is what a vmapped ``lax.cond`` costs. Pure and differentiable; the
    returned states and lists keep the member axis.
    """
    step = make_ensemble_step(physics, search, fixed_dt)
    t_end = jnp.asarray(t_end, particles.position.dtype)
    state = jax.vmap(bootstrap, in_axes=(0, 0, 0, None, None))(particles, nbrs, params,
                                                               physics, search)
    return _scan_steps(step, state, nbrs, params, t_end, n_steps, checkpoint_every,
                       save_every)


def _levels(checkpoint_every) -> tuple[int, ...]:
    """``checkpoint_every`` as a tuple of chunk lengths, outermost first."""
    if checkpoint_every is None:
        return ()
    levels = (checkpoint_every,) if np.ndim(checkpoint_every) == 0 else tuple(checkpoint_every)
    levels = tuple(int(k) for k in levels)
    nested = zip(levels[:-1], levels[1:], strict=True)
    if any(k < 1 for k in levels) or any(a < b for a, b in nested):
        raise ValueError(f"checkpoint_every must be chunk lengths >= 1, outermost first, "
                         f"got {checkpoint_every}")
    return levels


def _scan_steps(step, state, nbrs, params, t_end, n_steps, checkpoint_every, save_every):
    levels = _levels(checkpoint_every)

    def body(carry, _):
        s, nb = carry
        return step(s, nb, params, t_end), None

    def run_steps(carry, k):
        return jax.lax.scan(body, carry, None, length=k)[0]

    def block(carry, k, levels=levels):
        """``k`` steps in checkpointed chunks of ``levels[0]`` steps, each of which runs
        its steps the same way with ``levels[1:]`` (nested checkpoints)."""
        if not levels:
            return run_steps(carry, k)
        size, inner_levels = levels[0], levels[1:]
        outer, rest = divmod(k, size)
        inner = jax.checkpoint(lambda c: block(c, size, inner_levels))
        if outer:
            carry = jax.lax.scan(lambda c, _: (inner(c), None), carry, None, length=outer)[0]
        return block(carry, rest, inner_levels) if rest else carry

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


def status_of(state: SimState, nbrs: NeighborList, search: NeighborSearch, physics: Physics,
              dt_min) -> tuple[Array, Array, Array]:
    """``(status bits, particle to blame, overflow detail)`` for a state a step produced.

    The detail holds the list's and the ghost buffers' own overflow bits
    (:mod:`jaxsph.neighbors`, :mod:`jaxsph.pairs`), so the host knows which buffer to grow.
    """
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

    def blame(code, particle, cond, bit, who):
        code = code | jnp.where(jnp.any(cond), bit, 0)
        particle = jnp.where((particle < 0) & jnp.any(cond), who, particle)
        return code, particle

    negative = p.internal_energy < 0
    code, particle = blame(code, particle, negative, NEGATIVE_ENERGY, jnp.argmax(negative))
    crossed = outside_walls(p.position, physics.box, physics.boundary)
    code, particle = blame(code, particle, crossed, WALL_CROSSED, jnp.argmax(crossed))
    detail = (nbrs.overflow | d.overflow).astype(jnp.int32)
    code = code | jnp.where(detail != 0, NEIGHBOR_OVERFLOW, 0)
    ratio = p.smoothing_length / nbrs.h
    beyond = ratio > nbrs.margin
    code, particle = blame(code, particle, beyond, H_BEYOND_LIST, jnp.argmax(ratio))
    if physics.adaptive_h:
        code = code | jnp.where(d.h_residual > physics.h_tolerance, H_NOT_CONVERGED, 0)
    collapse = d.dt < dt_min
    code, particle = blame(code, particle, collapse, DT_COLLAPSE, d.dt_limiter)
    return code.astype(jnp.int32), particle.astype(jnp.int32), detail


def simulation_status(state: SimState, nbrs: NeighborList, search: NeighborSearch,
                      physics: Physics) -> int:
    """Status bits of a :func:`simulate` result (host side); 0 means clean.

    :func:`simulate` does no host checks, so call this on its output: it reports a
    neighbour or ghost overflow (sticky in ``nbrs``), h grown past the list's margin, a
    non-finite or negative-energy state, a particle through a wall and an unconverged h
    solve, as the bits of this module.
    """
    code, _, _ = status_of(state, nbrs, search, physics,
                           jnp.asarray(0.0, state.time.dtype))
    return int(code)


def _tree_where(keep, new, old):
    return jax.tree.map(lambda a, b: jnp.where(keep, a, b), new, old)


OBSERVED = ("density", "pressure", "sound_speed", "smoothing_length")  # a chunk's saved fields


def _observed(observing, state: SimState, nbrs: NeighborList, seen: tuple) -> tuple:
    """A chunk's ``(fields, overflow bits)`` carry, taken from ``state`` (its derivatives'
    :data:`OBSERVED` fields) where ``observing``, else kept."""
    d = state.derivs
    fields = {k: getattr(d, k) for k in OBSERVED}
    return (_tree_where(observing, fields, seen[0]),
            jnp.where(observing, (nbrs.overflow | d.overflow).astype(jnp.int32), seen[1]))


def observe(state: SimState, nbrs: NeighborList, params: Params, physics: Physics,
            search: NeighborSearch) -> tuple[dict, Array]:
    """``(fields, overflow bits)``: rho, P, c and h at the state's own time.

    The integrator's density comes from the mid-step CALCFORCE; output frames need the
    density and pressure of the end-of-step positions and energies, so this runs one
    density pass (with the h solve) there, on the list updated to those positions. The
    fields are only valid if the overflow bits are 0.
    """
    p = state.particles
    nb = search.update(p.position, p.smoothing_length, nbrs)
    blocks, ghost_bits = make_pairs(p.position, nb, search)
    dens = compute_density(blocks, p.mass, p.smoothing_length, physics)
    P, c = pressure_and_sound_speed(dens.density, p.internal_energy, params, physics)
    fields = {"density": dens.density, "pressure": P, "sound_speed": c,
              "smoothing_length": dens.smoothing_length}
    return fields, (nb.overflow | ghost_bits).astype(jnp.int32)


SNAP = 1e-6  # a step shorter than this fraction of the step is not taken


def snap_time(state: SimState, t_end: Array, fixed_dt: float | None) -> SimState:
    """``state`` with its time set to ``t_end`` where it falls short by less than
    :data:`SNAP` of a step: rounding in the sum of the steps (100 steps of 2e-4 end at
    0.019999999999999997) would otherwise take one more step, about 1e-18 long, whose
    force evaluation at the end state replaces the mid-step derivatives the next step
    starts from (a change of order dt in the trajectory, for nothing)."""
    dt = state.derivs.dt if fixed_dt is None else jnp.asarray(fixed_dt, state.time.dtype)
    gap = t_end - state.time
    near = (gap > 0) & (gap <= SNAP * dt)
    return eqx.tree_at(lambda s: s.time, state, jnp.where(near, t_end, state.time))


def make_chunk(physics: Physics, search: NeighborSearch, n_steps: int,
               fixed_dt: float | None = None, with_observe: bool = True) -> Callable:
    """``chunk(state, nbrs, params, t_end, dt_min)``: up to ``n_steps`` checked steps.

    Returns ``(state, nbrs, status, bad_step, particle, detail, observed)``. Steps are no-ops
    once ``t_end`` is reached. At the first step that raises a status bit the state freezes
    (that step is discarded), so the returned state is the last good one; ``bad_step`` is the
    number of the discarded step and ``detail`` its overflow bits. The list does not freeze:
    with a status bit set it is the discarded step's, for no further use (the driver then
    re-allocates from the chunk's start, or stops). ``observed`` is
    ``(fields, overflow bits)`` of :func:`observe` at the returned state (``None`` without
    ``with_observe``), so that saving a frame needs no program of its own. It comes from one
    more pass of the scan body, a step of length zero whose result is kept aside: the list
    update and CALCFORCE at the state itself give the same density, pressure and h as
    :func:`observe`, and the program holds one copy of the list build instead of two (the
    build is the largest part of its compile time).

    ``boot`` (a traced flag; leave it out to compile without it) makes the chunk's first
    pass the step of length zero from a :func:`blank_state`, which gives
    :func:`bootstrap`'s state (time and step stay, the status bits are those of that first
    force evaluation, and the state is kept whatever they say). Call it with ``t_end`` at
    the state's time, so that no step follows; the observing pass is skipped (``observed``
    is then blank, its bits 0).
    """
    body = make_chunk_body(physics, search, fixed_dt)

    def chunk(state, nbrs, params, t_end, dt_min, boot=False):
        flags = _pass_flags(n_steps + (1 if with_observe else 0), n_steps, boot)
        if boot is False:  # compiled without the boot flag: no trace of it in the program
            out, _ = jax.lax.scan(lambda c, f: (body(c, f, params, t_end, dt_min), None),
                                  chunk_start(state, nbrs), flags)
        else:
            out, _ = jax.lax.scan(
                lambda c, f: (body(c, f[0], params, t_end, dt_min, f[1]), None),
                chunk_start(state, nbrs), flags)
        return out[:6] + ((out[6] if with_observe else None),)

    return chunk


def _pass_flags(length: int, n_steps: int, boot):
    """A chunk's scan flags over its ``length`` passes: ``observing`` (the pass after the
    ``n_steps`` steps), or with a traced ``boot`` flag ``(observing, booting)``, where
    booting marks the first pass and leaves no pass observing."""
    observing = jnp.arange(length) == n_steps
    if boot is False:
        return observing
    return observing & ~boot, (jnp.arange(length) == 0) & boot


def make_chunk_body(physics: Physics, search: NeighborSearch,
                    fixed_dt: float | None = None) -> Callable:
    """``body(carry, observing, params, t_end, dt_min, booting=False) -> carry``: one
    checked step of :func:`make_chunk` (``observing``: the step of length zero at its end;
    ``booting``: the step of length zero that turns a :func:`blank_state` into
    :func:`bootstrap`'s state), from the carry of :func:`chunk_start`."""
    step = make_step(physics, search, fixed_dt)

    def body(carry, observing, params, t_end, dt_min, booting=False):
        s, nb, status, bad_step, bad_particle, detail, seen = carry
        s = snap_time(s, t_end, fixed_dt)
        still = observing if booting is False else observing | booting  # length zero
        active = (s.time < t_end) & (status == 0) & ~still
        s_new, nb_new = jax.lax.cond(
            active | still,
            lambda: step(s, nb, params, t_end, jnp.where(still, 0.0, 1.0)),
            lambda: (s, nb))
        if booting is not False:
            s_new = _booted(s, s_new, booting, physics)
            active = active | booting
        code, particle, bits = status_of(s_new, nb_new, search, physics, dt_min)
        code = jnp.where(active, code, 0)
        keep = ((code == 0) if booting is False else (code == 0) | booting) & ~observing
        first = (code != 0) & (status == 0)
        seen = _observed(observing, s_new, nb_new, seen)
        # The list is not frozen with the state: after a status bit the driver re-allocates
        # or stops, and never reads it. Left out of any select, the old list is dead once
        # the step has updated it, so XLA updates it in place (with the carry donated, as
        # the dispatched chunk does) instead of copying it at every step (117 MB at 64^3).
        # The observing pass leaves the list as it was, but for a rebuild there: its
        # update's h_last (the rate h grows at) is put back.
        same = observing & (nb_new.builds == nb.builds)
        nb_new = eqx.tree_at(lambda b: b.h_last, nb_new,
                             jnp.where(same, nb.h_last, nb_new.h_last))
        return (_tree_where(keep, s_new, s), nb_new, status | code,
                jnp.where(first, s_new.step, bad_step), jnp.where(first, particle, bad_particle),
                jnp.where(first, bits, detail), seen)

    return body


def _booted(s: SimState, s_new: SimState, booting, physics: Physics) -> SimState:
    """The booting pass's result as :func:`bootstrap` gives it: the bootstrap is no step,
    so the count stays, and it moves nothing: r, v and e (and an mm97 alpha) stay the
    blank state's, where the step of length zero would add ``0 * force`` (NaN where the
    first force is infinite). h and the derivatives are the evaluation's, and cd10's alpha
    its jump up (the step's exact decay over a zero step)."""
    p, q = s.particles, s_new.particles
    hold = partial(jnp.where, booting)
    alpha = q.alpha if p.alpha is None or physics.viscosity_switch == "cd10" else hold(
        p.alpha, q.alpha)
    particles = Particles(hold(p.position, q.position), hold(p.velocity, q.velocity),
                          hold(p.internal_energy, q.internal_energy), q.mass,
                          q.smoothing_length, alpha)
    return SimState(particles, s_new.derivs, s_new.time, hold(s.step, s_new.step))


def chunk_start(state: SimState, nbrs: NeighborList) -> tuple:
    """The carry of :func:`make_chunk_body` at the start of a chunk: nothing flagged yet."""
    minus = jnp.asarray(-1, jnp.int32)
    zero = jnp.zeros((), jnp.int32)
    blank = {k: jnp.zeros_like(state.particles.smoothing_length) for k in OBSERVED}
    return (state, nbrs, zero, minus, minus, zero, (blank, zero))


# The driver dispatches a chunk's steps one compiled step at a time from the host, instead
# of one compiled loop, where a list holds at least this many slots. XLA's CPU runtime runs
# a loop's body slower than the same operations outside a loop: the 32^3 box's step took
# 0.213 s inside ``lax.scan`` or ``fori_loop`` (0.232) against 0.155 s for five steps
# written out in one program, or called one by one (both threads less busy inside the
# loop: 0.92 of a thread against 1.17, from the profiler's trace). The calls are
# asynchronous, so the host waits only at the chunk's end. Smaller and blast-like lists keep
# the loop, measured (``jaxsph.run``, medians of 2, ms a step, loop against dispatched): Sod
# 0.68 / 0.94, the 22^3 box (1.2 M slots) 131 / 126, Gresho 96^2 (1.5 M) 446 / 447, Sedov
# at n = 160 (1.6 M slots, a large-reach set and compacted pairs) 136 / 158-177. The
# dispatched step's carry is donated (:func:`compile_chunk`): with the list kept out of the
# freeze that leaves no copy of it in the step (the native passes at rest, the same
# process: 64^3 479 -> 366 ms a step, 32^3 41 -> 37; with the freeze, donating had been
# slower).
DISPATCH_SLOTS = 1 << 20


def dispatch_steps(search: NeighborSearch, n: int) -> bool:
    """Whether the driver runs a chunk as host-dispatched steps (:func:`make_dispatched_chunk`):
    lists of at least :data:`DISPATCH_SLOTS` slots, with no large-reach set and no
    compacted pairs (a blast's list keeps the loop, where it measured faster)."""
    slots = n * search.capacity + search.extra_rows * search.extra_capacity
    return slots >= DISPATCH_SLOTS and not search.large and not search.compact


def make_dispatched_chunk(compiled_body: Callable, n_steps: int,
                          with_observe: bool = True) -> Callable:
    """:func:`make_chunk`'s chunk (the same returns) as ``n_steps`` calls of a compiled
    :func:`make_chunk_body` from the host (plus the observing step), the carry staying on
    the device: the calls queue asynchronously and nothing waits until the results are
    read. The carry is the chunk's own (:func:`chunk_start`'s copies), so the body may be
    compiled with it donated (as :func:`compile_chunk` does: the list is then updated in
    place). ``compiled_body(carry, observing, params, t_end, dt_min)``, or with a booting
    flag after these where the chunk is called with ``boot`` (``True`` or ``False``): the
    call with ``boot=True`` is the one booting step of :func:`make_chunk`."""
    start = jax.jit(chunk_start)
    no, yes = device_array(False), device_array(True)

    def chunk(state, nbrs, params, t_end, dt_min, boot=None):
        carry = start(state, nbrs)
        if boot:
            carry = compiled_body(carry, no, params, t_end, dt_min, yes)
            return carry[:6] + ((carry[6] if with_observe else None),)
        flag = () if boot is None else (no,)
        for _ in range(n_steps):
            carry = compiled_body(carry, no, params, t_end, dt_min, *flag)
        if with_observe:
            carry = compiled_body(carry, yes, params, t_end, dt_min, *flag)
        return carry[:6] + ((carry[6] if with_observe else None),)

    chunk.body = compiled_body  # the compiled step, for a look at its program
    return chunk


def compile_chunk(physics: Physics, search: NeighborSearch, n_steps: int, state: SimState,
                  nbrs: NeighborList, params: Params, t_end: Array, dt_min: Array,
                  fixed_dt: float | None = None, with_observe: bool = True,
                  dispatch: bool | None = None, boot: bool = False) -> Callable:
    """The chunk of :func:`make_chunk` compiled for these arguments' shapes, as the driver
    runs it: one compiled loop, or with ``dispatch`` (default :func:`dispatch_steps`) one
    compiled step called ``n_steps`` times from the host (:func:`make_dispatched_chunk`;
    the same results, bit for bit on the 32^3 box). Call it as ``chunk(state, nbrs,
    params, t_end, dt_min)``; compiled with ``boot``, also as ``chunk(blank, nbrs, params,
    t0, dt_min, boot=True)`` from a :func:`blank_state` at time ``t0``, which returns
    :func:`bootstrap`'s state (:func:`make_chunk`) with no program of its own."""
    if dispatch is None:
        dispatch = dispatch_steps(search, int(nbrs.idx.shape[0]))
    no = device_array(False)
    flag = (no,) if boot else ()
    if dispatch:
        body = programs.compiled(
            "chunk_body", make_chunk_body(physics, search, fixed_dt),
            (jax.eval_shape(chunk_start, state, nbrs), no, params, t_end, dt_min) + flag,
            (physics, search, fixed_dt, boot), donate=(0,))
        chunk = make_dispatched_chunk(body, n_steps, with_observe)
        return partial(chunk, boot=False) if boot else chunk
    program = programs.compiled(
        "chunk", make_chunk(physics, search, n_steps, fixed_dt, with_observe),
        (state, nbrs, params, t_end, dt_min) + flag,
        (physics, search, n_steps, fixed_dt, with_observe, boot))
    return with_boot_flag(program) if boot else program


def with_boot_flag(program: Callable) -> Callable:
    """A program compiled with a trailing booting flag, called as one without it, or with
    ``boot=True`` for its booting pass (the flags are device arrays made once)."""
    no, yes = device_array(False), device_array(True)

    def call(*args, boot=False):
        return program(*args, yes if boot else no)

    return call


RECOVERABLE = NEIGHBOR_OVERFLOW | H_BEYOND_LIST | H_NOT_CONVERGED


def make_ensemble_chunk(physics: Physics, search: NeighborSearch, n_steps: int,
                        fixed_dt: float | None = None) -> Callable:
    """:func:`make_chunk` over a batch of members (leading axis on states, lists, params).

    ``chunk(states, nbrs, params, t_end, dt_min, alive)`` returns ``(states, nbrs, status,
    bad_step, particle, detail, observed)`` with one entry per member (``observed``: the
    fields and overflow bits of :func:`observe` at every member's returned state). A member
    freezes at its first step that raises a status bit, as in :func:`make_chunk`, while the
    others go on; members with ``alive`` false (failed for good earlier) never move. A
    recoverable bit (:data:`RECOVERABLE`) in any member stops the whole batch, since the
    host then re-runs the chunk from its start for every member with a larger list.

    ``boot`` (a traced flag; leave it out to compile without it) makes the first pass the
    step of length zero from a batch of :func:`blank_state`, as in :func:`make_chunk`: every
    member gets :func:`bootstrap`'s state (call it with ``t_end`` at the states' time, so
    that no step follows); ``status`` and ``detail`` are then those of the first force
    evaluation, every member's.
    """
    step = make_ensemble_step(physics, search, fixed_dt)
    member_status = jax.vmap(lambda s, nb, dt_min: status_of(s, nb, search, physics, dt_min))

    def chunk(states, nbrs, params, t_end, dt_min, alive, boot=False):
        def body(carry, flags):
            observing, booting = flags if boot is not False else (flags, False)
            s, nb, status, bad_step, bad_particle, detail, seen = carry
            s = jax.vmap(snap_time, in_axes=(0, None, None))(s, t_end, fixed_dt)
            still = observing if booting is False else observing | booting  # length zero
            active = (s.time < t_end) & (status == 0) & alive & ~still
            halted = jnp.any((status & RECOVERABLE) != 0)
            go = (jnp.any(active) & ~halted) | still
            s_new, nb_new = jax.lax.cond(
                go, lambda: step(s, nb, params, t_end, jnp.where(still, 0.0, 1.0)),
                lambda: (s, nb))
            if booting is not False:
                s_new = jax.vmap(lambda a, b: _booted(a, b, booting, physics))(s, s_new)
                active = active | booting
            code, particle, bits = member_status(s_new, nb_new, dt_min)
            code = jnp.where(active & go, code, 0)
            keep = (code == 0) & active & go
            if booting is not False:
                keep = keep | booting
            first = (code != 0) & (status == 0)
            seen = _observed(observing, s_new, nb_new, seen)
            return (_member_where(keep, s_new, s), _member_where(keep, nb_new, nb),
                    status | code, jnp.where(first, s_new.step, bad_step),
                    jnp.where(first, particle, bad_particle),
                    jnp.where(first, bits, detail), seen), None

        m = alive.shape[0]
        minus = jnp.full((m,), -1, jnp.int32)
        zero = jnp.zeros((m,), jnp.int32)
        blank = {k: jnp.zeros_like(states.particles.smoothing_length) for k in OBSERVED}
        init = (states, nbrs, zero, minus, minus, zero, (blank, zero))
        out, _ = jax.lax.scan(body, init, _pass_flags(n_steps + 1, n_steps, boot))
        return out

    return chunk


def _member_where(keep, new, old):
    """Per member (``keep`` [M]): ``new`` where kept, else ``old``, leaf by leaf."""
    def pick(a, b):
        k = keep.reshape(keep.shape + (1,) * (a.ndim - 1))
        return jnp.where(k, a, b)
    return jax.tree.map(pick, new, old)
