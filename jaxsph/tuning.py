"""Tuning the differentiable parameters by gradient: ``jaxsph tune SCENE``, ``jaxsph.tune(...)``.

A tuning run fits a subset of :class:`~jaxsph.state.Params` (alpha, beta, gamma; the
conductivity's alpha_u where the scene runs with ``conductivity``; the Morris & Monaghan
switch's alpha_min and sigma with ``viscosity_switch="mm97"``) to a target:

- the scene's exact reference (Sod and the other shock tubes, Noh, Sedov, ...), or
- a reference run: the ``final.h5`` of a finer run of the same scene, interpolated onto the
  particles with the SPH kernel (:class:`SnapshotTarget`).

The loss (:class:`LossSpec`) is the L1 (mean absolute) or L2 (root mean square) difference of
density, profile velocity, pressure or internal energy, or a weighted sum of them, over the
scene's region, at ``t_end`` or at several times. It is evaluated on the end-of-step state
(one density pass with the h solve at the end positions, :func:`jaxsph.integrate.observe`), not
on the mid-step density of the last force evaluation.

The target is evaluated at the particles' positions, so the loss's value is the L1 metric of a
run's summary (at the tuning run's step), and its derivative carries the target's slope where
the particles move (the exact reference's by central differences; a snapshot's through the
kernel).

The differentiable run is :func:`jaxsph.integrate.simulate`'s scan at a fixed step (the
default: 0.8 of the shortest mean step over the chunks of a checked run at the starting
values). Its gradient is taken in forward mode for up to :data:`FORWARD_UP_TO` fitted values
(:func:`forward_value_and_grad`: one tangent pass per value, the forward run's memory at any
length) and in reverse mode for more, through checkpointed chunks (``checkpoint_every``,
default about the square root of the step count); ``mode`` chooses. optax drives the
fit: Adam by default, L-BFGS (``optax.lbfgs``, with its zoom line search) on request.
alpha, beta and the options' constants are kept >= 0 by fitting ``u`` with ``alpha =
softplus(u)`` (gamma: ``1 + softplus(u)``), so the learning rate is in ``u``.

Inverse problems: ``fit`` may also name an initial quantity of the scene (``Scene.initial``:
Sod's ``p_left`` and ``p_right``, Sedov's blast ``energy``), started from ``guess``; the
target keeps the scene's own value, so against the exact reference the scene's value is the
truth that the fit should recover (``tune.json``'s ``initial`` section reports the recovered
value and its relative error).

Pure pieces, for composing one's own loss: :func:`norm_loss`, :func:`field_loss`,
:func:`observed_fields`, :func:`initial_state`, :func:`make_loss`.
"""

from __future__ import annotations

import json
import math
import time as _time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from . import api, driver
from .integrate import (
    H_BEYOND_LIST,
    H_NOT_CONVERGED,
    NEIGHBOR_OVERFLOW,
    _levels,
    _scan_steps,
    bootstrap,
    make_step,
    observe,
    simulation_status,
)
from .metrics import profile_of
from .neighbors import NeighborSettings, allocate, make_space
from .pairs import safe_norm
from .scenes import SCENES, Scene, make_scene
from .state import PARAM_NAMES, Params, Physics

FIELDS = ("rho", "v", "P", "e")
NORMS = ("l1", "l2")
PARAMETERS = PARAM_NAMES
OPTIMIZERS = ("adam", "lbfgs")
RECOVER = NEIGHBOR_OVERFLOW | H_BEYOND_LIST | H_NOT_CONVERGED  # re-allocate and run again


class TuneError(RuntimeError):
    """A tuning run that cannot go on (a forward run failed at some parameter values).
    ``history`` holds the iterations done; ``tune.json`` in the output holds them too."""

    def __init__(self, message: str, history: list[dict]):
        super().__init__(message)
        self.history = history


# ----------------------------------------------------------------------------- the loss


@dataclass(frozen=True)
class LossSpec:
    """``norm`` ("l1" or "l2"), ``weights`` ((field, weight), ...) and the ``times``."""

    norm: str
    weights: tuple[tuple[str, float], ...]
    times: tuple[float, ...]

    def describe(self) -> str:
        terms = ", ".join(f"{w:g} {k}" if w != 1 else k for k, w in self.weights)
        at = ", ".join(f"{t:g}" for t in self.times)
        return f"{self.norm.upper()} of {terms} at t = {at}"


def parse_loss(text: str, times=None, t_end: float = 1.0) -> LossSpec:
    """``"l1:rho"``, ``"l2:rho,v"`` or ``"l1:rho=1,v=0.5,P=0.1"`` (weights) and loss times
    (``None``: ``t_end``; a comma string or a sequence of times in (0, t_end])."""
    text = text.strip()
    if ":" not in text:
        raise ValueError(f"loss must look like 'l1:rho' or 'l2:rho=1,v=0.5', got {text!r}")
    norm, terms = text.split(":", 1)
    norm = norm.strip().lower()
    if norm not in NORMS:
        raise ValueError(f"loss norm must be one of {', '.join(NORMS)}, got {norm!r}")
    weights = []
    for item in terms.split(","):
        if not item.strip():
            continue
        name, _, w = item.partition("=")
        name = name.strip()
        if name not in FIELDS:
            raise ValueError(f"loss field must be one of {', '.join(FIELDS)}, got {name!r}")
        try:
            weight = float(w) if w.strip() else 1.0
        except ValueError:
            raise ValueError(f"loss weight of {name} must be a number, got {w!r}") from None
        if not (np.isfinite(weight) and weight > 0):
            raise ValueError(f"loss weight of {name} must be > 0, got {weight}")
        weights.append((name, weight))
    if not weights:
        raise ValueError(f"loss {text!r} names no field")
    if len({k for k, _ in weights}) != len(weights):
        raise ValueError(f"loss {text!r} names a field twice")
    if times is None:
        times = (t_end,)
    elif isinstance(times, str):
        try:
            times = tuple(float(t) for t in times.split(",") if t.strip())
        except ValueError:
            raise ValueError(f"loss times must be numbers, got {times!r}") from None
    times = tuple(sorted(float(t) for t in times))
    if not times:
        raise ValueError("give at least one loss time")
    for t in times:
        if not (np.isfinite(t) and 0 < t <= t_end * (1 + 1e-12)):
            raise ValueError(f"loss time {t} is outside (0, t_end = {t_end:g}]")
    if len(set(times)) != len(times):
        raise ValueError("loss times must differ")
    return LossSpec(norm, tuple(weights), times)


def norm_loss(ours, theirs, mask, norm: str = "l1"):
    """Mean absolute (``l1``) or root-mean-square (``l2``) difference over ``mask``."""
    d = jnp.where(mask, ours - theirs, 0.0)
    count = jnp.maximum(jnp.sum(mask), 1)
    if norm == "l1":
        return jnp.sum(jnp.abs(d)) / count
    ms = jnp.sum(d * d) / count
    safe = jnp.where(ms > 0, ms, 1.0)
    return jnp.where(ms > 0, jnp.sqrt(safe), 0.0)


def field_loss(ours: dict, theirs: dict, mask, spec: LossSpec):
    """The weighted sum of :func:`norm_loss` over the fields of ``spec``."""
    return sum(w * norm_loss(ours[k], theirs[k], mask & theirs["valid"], spec.norm)
               for k, w in spec.weights)


def profile_coordinate(x, velocity, profile: str, center):
    """``(coordinate [n], profile velocity [n])`` of physical positions ``x`` (as
    :func:`jaxsph.metrics.profile_of`, in jax)."""
    if profile == "x":
        return x[:, 0], velocity[:, 0]
    d = x - jnp.asarray(center, x.dtype)[None, :]
    r2 = jnp.sum(d * d, axis=1)
    ok = r2 > 0
    r = jnp.where(ok, jnp.sqrt(jnp.where(ok, r2, 1.0)), 0.0)
    safe = jnp.where(ok, r, 1.0)
    if profile == "r":
        return r, jnp.where(ok, jnp.sum(d * velocity, axis=1) / safe, 0.0)
    return r, jnp.where(ok, (d[:, 0] * velocity[:, 1] - d[:, 1] * velocity[:, 0]) / safe, 0.0)


def observed_fields(state, nbrs, params: Params, physics: Physics, search,
                    scene: Scene) -> tuple[dict, Any]:
    """``(fields, overflow bits)`` at the end-of-step state: the physical positions ``x``,
    the profile coordinate ``coord``, and rho, v (profile velocity), P, e."""
    obs, bits = observe(state, nbrs, params, physics, search)
    p = state.particles
    x = p.position + jnp.asarray(scene.origin, p.position.dtype)[None, :]
    coord, vel = profile_coordinate(x, p.velocity, scene.profile, scene.center)
    return {"x": x, "coord": coord, "rho": obs["density"], "v": vel, "P": obs["pressure"],
            "e": p.internal_energy}, bits


# ----------------------------------------------------------------------------- targets


class ExactTarget:
    """The scene's exact reference at the particles' (physical) positions, through a host
    callback. Its derivative with respect to the positions is the reference's slope, by
    central differences on the host (step ``1e-6`` of the box): the slope of a smooth part
    (a rarefaction fan), zero beside a jump."""

    def __init__(self, scene: Scene, times: tuple[float, ...]):
        if scene.reference is None:
            raise ValueError(f"scene {scene.name!r} has no exact reference: give a reference "
                             f"run as the target (--target FILE, a final.h5 of a finer run)")
        if scene.valid_until is not None and max(times) > scene.valid_until + 1e-12:
            raise ValueError(f"scene {scene.name!r}'s reference holds only until t = "
                             f"{scene.valid_until:g}; the loss asks for t = {max(times):g}")
        self.scene = scene
        self.label = f"the exact solution of {scene.name}"
        self.delta = 1e-6 * float(max(scene.physics.box))

    def _host(self, xs, t):
        """The reference at ``xs``; NaN at non-finite positions (a run that blew up at
        these parameters: the loss is then NaN, which the tuning loop reports), so the
        callback itself never raises."""
        xs = np.asarray(xs, np.float64)
        ok = np.all(np.isfinite(xs), axis=1)
        vals = np.full((4, xs.shape[0]), np.nan)
        if ok.any():
            out = self.scene.reference(xs[ok], t)
            vals[:, ok] = np.stack([np.asarray(out[k], np.float64)
                                    for k in ("rho", "v", "p", "e")])
        return vals

    def _slopes(self, xs, t):
        xs = np.asarray(xs, np.float64)
        cols = []
        for axis in range(xs.shape[1]):
            step = np.zeros_like(xs)
            step[:, axis] = self.delta
            cols.append((self._host(xs + step, t) - self._host(xs - step, t))
                        / (2 * self.delta))
        return np.stack(cols, axis=-1)  # [4, n, dim]

    def __call__(self, x, t: float) -> dict:
        dtype = x.dtype
        vals_shape = jax.ShapeDtypeStruct((4, x.shape[0]), dtype)
        slope_shape = jax.ShapeDtypeStruct((4,) + x.shape, dtype)

        def values(xs):
            return jax.pure_callback(lambda a: self._host(a, t).astype(dtype), vals_shape, xs,
                                     vmap_method="sequential")

        @jax.custom_jvp
        def at(xs):
            return values(xs)

        @at.defjvp
        def at_jvp(primals, tangents):
            (xs,), (xd,) = primals, tangents
            slopes = jax.pure_callback(lambda a: self._slopes(a, t).astype(dtype), slope_shape,
                                       xs, vmap_method="sequential")
            return values(xs), jnp.sum(slopes * xd[None], axis=-1)

        q = at(x)
        return {"rho": q[0], "v": q[1], "P": q[2], "e": q[3],
                "valid": jnp.ones(x.shape[:1], bool)}


class SnapshotTarget:
    """A reference run's snapshot (``final.h5``), interpolated onto the particles with the
    SPH kernel: ``q(x_a) = sum_b V_b q_b W(x_a - x_b, h_b) / sum_b V_b W(x_a - x_b, h_b)``,
    ``V_b = m_b / rho_b``, over every snapshot particle (minimum image in periodic boxes),
    ``O(n n_target)`` in chunks of 64 rows. Particles that no snapshot particle reaches are
    left out of the loss. Differentiable in the particles' positions."""

    def __init__(self, path: str | Path, scene: Scene, physics: Physics,
                 times: tuple[float, ...]):
        from .io.hdf5 import read_snapshot

        path = Path(path)
        if not path.exists():
            raise ValueError(f"target file {path} does not exist")
        try:
            snap = read_snapshot(path)
        except OSError as err:
            raise ValueError(f"target file {path} is not a jaxsph snapshot: {err}") from None
        if "members" in snap or np.asarray(snap.get("position", np.zeros((0, 0)))).ndim != 2:
            raise ValueError(f"target file {path} is not a single run's snapshot (final.h5)")
        dim = int(snap["position"].shape[1])
        if dim != physics.dim:
            raise ValueError(f"target file {path} is {dim}-D; scene {scene.name!r} is "
                             f"{physics.dim}-D")
        box = np.atleast_1d(np.asarray(snap["box"], np.float64))
        if box.shape != (physics.dim,) or not np.allclose(box, physics.box, rtol=1e-9):
            raise ValueError(f"target file {path} has box {tuple(box)}; scene {scene.name!r} "
                             f"has {tuple(physics.box)}")
        t_snap = float(snap["time"])
        if any(abs(t - t_snap) > 1e-9 * max(1.0, abs(t_snap)) for t in times):
            raise ValueError(f"target file {path} holds t = {t_snap:g}; the loss asks for t = "
                             + ", ".join(f"{t:g}" for t in times))
        x = np.asarray(snap["position"], np.float64)
        v = np.asarray(snap["velocity"], np.float64).reshape(x.shape)
        _, vel = profile_of(x, v, scene.profile, scene.center)
        dtype = physics.dtype
        self.box_position = jnp.asarray(x - np.asarray(scene.origin)[None, :], dtype)
        self.volume = jnp.asarray(np.asarray(snap["mass"]) / np.asarray(snap["density"]), dtype)
        self.h = jnp.asarray(snap["smoothing_length"], dtype)
        self.values = jnp.asarray(np.stack([snap["density"], vel, snap["pressure"],
                                            snap["internal_energy"]], 1), dtype)
        self.origin = jnp.asarray(scene.origin, dtype)
        self.physics = physics
        self.label = f"{path} (t = {t_snap:g}, {x.shape[0]} particles)"

    def __call__(self, x, t: float) -> dict:
        disp, _ = make_space(self.physics)
        kernel, dim = self.physics.kernel_obj, self.physics.dim
        pos = x - self.origin[None, :]

        def row(xa):
            d = disp(jnp.broadcast_to(xa, self.box_position.shape), self.box_position)
            r = safe_norm(d)
            w = self.volume * kernel.w(r, self.h, dim)
            total = jnp.sum(w)
            q = jnp.sum(w[:, None] * self.values, axis=0) / jnp.where(total > 0, total, 1.0)
            return q, total > 0

        q, ok = jax.lax.map(row, pos, batch_size=64)
        return {"rho": q[:, 0], "v": q[:, 1], "P": q[:, 2], "e": q[:, 3], "valid": ok}


# ----------------------------------------------------------------------------- the program


def _softplus_inverse(y: float) -> float:
    y = max(float(y), 1e-8)
    return y + math.log(-math.expm1(-y))


def to_params(u: dict, base: Params) -> Params:
    """Params from the unconstrained ``u`` (``alpha = softplus(u)``, ``gamma = 1 +
    softplus(u)``); parameters not in ``u`` keep ``base``'s values (other keys of ``u``,
    the initial quantities, are ignored here)."""
    vals = {k: getattr(base, k) for k in PARAMETERS}
    for k, x in u.items():
        if k in PARAMETERS:
            vals[k] = (1.0 + jax.nn.softplus(x)) if k == "gamma" else jax.nn.softplus(x)
    return Params(*(vals[k] for k in PARAMETERS))


def initial_state(u: dict, particles, initial: dict):
    """The initial state at the unconstrained ``u``'s initial quantities (``value =
    softplus(u)``, through the scene's ``initial`` maps); ``particles`` where there are
    none."""
    for k, x in u.items():
        if k not in PARAMETERS:
            particles = initial[k](particles, jax.nn.softplus(x))
    return particles


def unconstrained(value: float, dtype=jnp.float64):
    """The ``u`` of a positive initial quantity's ``value`` (inverse of softplus)."""
    return jnp.asarray(_softplus_inverse(value), dtype)


def from_params(params: Params, fit: tuple[str, ...]) -> dict:
    """The unconstrained values of the fitted ``params`` (inverse of :func:`to_params`)."""
    out = {}
    for k in fit:
        y = float(getattr(params, k))
        out[k] = unconstrained(y - 1.0 if k == "gamma" else y, getattr(params, k).dtype)
    return out


MODES = ("auto", "forward", "reverse")
FORWARD_UP_TO = 3  # "auto" differentiates in forward mode up to this many fitted values


def forward_value_and_grad(fn: Callable, has_aux: bool = False) -> Callable:
    """``jax.value_and_grad(fn, has_aux)`` for a loss of a dict of scalars, in forward mode.

    One ``jax.jvp`` per fitted value, batched with ``vmap`` over the unit tangents, so the
    run is not stored for a reverse pass: memory stays that of the forward run whatever the
    step count, and the time is the run's plus one tangent pass per value (measured on Sod
    720 over 1000 steps, 2.3 times the forward run for two values, against 4.3 for the
    checkpointed reverse pass; on a 2-D lattice 4.4 against 8.3;
    ``benchmarks/bench_gradients.py --modes``). Worth it for a few values (alpha and beta,
    an initial pressure); for many, reverse mode (``jax.value_and_grad``) costs less.
    Returns ``fn``'s value (and aux) and the gradient as a dict like ``u``, equal to reverse
    mode's to round-off.
    """

    def vg(u: dict):
        keys = list(u)
        flat = jnp.stack([jnp.asarray(u[k]) for k in keys])

        def of_flat(x):
            return fn({k: x[i].astype(jnp.asarray(u[k]).dtype) for i, k in enumerate(keys)})

        def one(t):
            if has_aux:
                val, tan, aux = jax.jvp(of_flat, (flat,), (t,), has_aux=True)
                return val, tan, aux
            val, tan = jax.jvp(of_flat, (flat,), (t,))
            return val, tan, None

        basis = jnp.eye(len(keys), dtype=flat.dtype)
        val, tans, aux = jax.vmap(one, out_axes=(None, 0, None))(basis)
        grad = {k: tans[i].astype(jnp.asarray(u[k]).dtype) for i, k in enumerate(keys)}
        return ((val, aux), grad) if has_aux else (val, grad)

    return vg


def resolve_mode(mode: str, n_values: int) -> str:
    """``"forward"`` or ``"reverse"`` for ``mode`` (``"auto"``: forward up to
    :data:`FORWARD_UP_TO` fitted values)."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    if mode == "auto":
        return "forward" if n_values <= FORWARD_UP_TO else "reverse"
    return mode


def segments(times: tuple[float, ...], dt: float) -> list[tuple[float, int]]:
    """``[(t_k, steps to t_k from t_{k-1}), ...]`` at a step of at most ``dt``."""
    out, prev = [], 0.0
    for t in times:
        out.append((t, max(1, math.ceil((t - prev) / dt - 1e-9))))
        prev = t
    return out


def make_loss(scene: Scene, particles, search, nbrs, base: Params, spec: LossSpec,
              target: Callable, dt: float, checkpoint_every: int | None = None,
              horizon: int | None = None) -> Callable:
    """``loss(u) -> (value, aux)``: the run from ``particles`` at ``to_params(u, base)``
    with a fixed step of at most ``dt``, and :func:`field_loss` against ``target`` at each
    of ``spec.times`` (their mean). Keys of ``u`` that are initial quantities of the scene
    (``scene.initial``: Sod's ``p_left``, Sedov's ``energy``, ...) set the initial state
    (:func:`initial_state`). ``horizon`` truncates the gradient: the state ``horizon`` steps
    before each loss time is held fixed (``stop_gradient``), so each time's term is
    differentiated through its last ``horizon`` steps (more where the times are closer than
    that), for long runs whose gradient grows; the value is unchanged. ``aux`` holds the
    per-time losses, the final state and list, and the observation's overflow bits. Pure:
    jit it, differentiate it."""
    physics = scene.physics
    plan = segments(spec.times, dt)
    region = scene.region

    def loss(u):
        params = to_params(u, base)
        start = initial_state(u, particles, scene.initial)
        state = bootstrap(start, nbrs, params, physics, search)
        nb = nbrs
        prev = 0.0
        per_time, bits = [], jnp.zeros((), jnp.int32)
        for t_k, n_k in plan:
            step = make_step(physics, search, (t_k - prev) / n_k)
            ck = checkpoint_every or max(1, round(math.sqrt(n_k)))
            t_stop = jnp.asarray(t_k, particles.position.dtype)
            held = n_k - horizon if horizon is not None and n_k > horizon else 0
            if held:  # the steps before the horizon: run, then hold fixed
                state, nb = _scan_steps(step, state, nb, params, t_stop, held, ck, None)
                state = jax.lax.stop_gradient(state)
            state, nb = _scan_steps(step, state, nb, params, t_stop, n_k - held, ck, None)
            fields, b = observed_fields(state, nb, params, physics, search, scene)
            bits = bits | b
            theirs = target(fields["x"], t_k)
            mask = jnp.ones(fields["coord"].shape, bool)
            if region is not None:
                c = jax.lax.stop_gradient(fields["coord"])
                mask = (c >= region[0]) & (c <= region[1])
            per_time.append(field_loss(fields, theirs, mask, spec))
            prev = t_k
        per_time = jnp.stack(per_time)
        return jnp.mean(per_time), {"per_time": per_time, "state": state, "nbrs": nb,
                                    "observe_bits": bits}

    return loss


# ----------------------------------------------------------------------------- the driver


@dataclass
class TuneResult:
    """What :func:`tune` returns.

    Attributes:
        params: the tuned :class:`Params` (the iterate of lowest loss).
        history: one dict per iteration (loss, parameters, gradient norm, wall time).
        before, after: the checked runs (:class:`jaxsph.api.Result`) at the starting and
            the tuned values; ``after`` wrote ``summary.json``, ``final.h5`` and
            ``profiles.png`` to ``out``.
        summary: the contents of ``tune.json``.
        values: the fitted values by name (parameters and initial quantities).
    """

    params: Params
    history: list[dict]
    before: Any
    after: Any
    summary: dict = field(default_factory=dict)
    values: dict = field(default_factory=dict)


def _values(params: Params) -> dict:
    return {k: float(getattr(params, k)) for k in PARAMETERS}


def _write_json(path: Path, data: dict) -> None:
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(data, indent=2, default=float))
    tmp.replace(path)


def _failure(bits: int) -> str | None:
    """The driver's message for the first fatal status bit (:data:`jaxsph.driver.FATAL`)."""
    return next((text for bit, _, text in driver.FATAL if bits & bit), None)


def tune(scene: str = "sod", *, fit=("alpha", "beta"), target: str | Path | None = None,
         loss: str = "l1:rho", times=None, optimizer: str = "adam",
         learning_rate: float = 0.05, iterations: int = 40, tol: float = 1e-4,
         n: int | None = None, t_end: float | None = None, fixed_dt: float | None = None,
         checkpoint_every: int | None = None, precision: str = "f64",
         out: str | Path | None = None, progress: bool = False,
         guess: dict | None = None, horizon: int | None = None, mode: str = "auto",
         **overrides: Any) -> TuneResult:
    """Fit ``fit`` (a subset of alpha, beta, gamma and the scene's initial quantities) of a
    scene to a target by gradient.

    Args:
        scene: a registered scene name.
        fit: the parameters to fit (a sequence or a comma string): alpha, beta, gamma, and
            the scene's initial quantities (``Scene.initial``: Sod's ``p_left`` and
            ``p_right``, Sedov's ``energy``), which makes it an inverse problem.
        guess: starting values of fitted alpha, beta or initial quantities (default: the
            scene's). The scene itself, and so its exact reference, keeps its own values:
            ``tune("sod", fit="p_left", guess={"p_left": 0.4}, loss="l2:rho")`` recovers
            Sod's left pressure from the exact final density.
        target: None for the scene's exact reference, or the path of a ``final.h5`` of a
            finer run of the same scene (same dimension and box).
        loss: ``"NORM:FIELD[=W],..."``, NORM ``l1``/``l2``, FIELD ``rho``/``v``/``P``/``e``.
        times: loss times (default ``t_end``); the loss is their mean.
        optimizer: ``"adam"`` or ``"lbfgs"``. learning_rate: Adam's step in the
            unconstrained variables (ignored by L-BFGS, which searches its own).
        iterations: the step budget. tol: stop when the loss changes by less than this
            fraction of itself for three iterations in a row.
        fixed_dt: the tuning run's step (default: 0.8 of the shortest mean step over the
            chunks of the checked run at the starting values).
        checkpoint_every: steps per checkpointed chunk (default about sqrt(steps)).
        horizon: truncate the gradient to the last ``horizon`` steps before each loss time
            (:func:`make_loss`); default: through the whole run.
        mode: how the gradient is taken: ``"forward"`` (one tangent pass per fitted value,
            :func:`forward_value_and_grad`; memory of the forward run), ``"reverse"``
            (``jax.value_and_grad`` through the checkpointed run), or ``"auto"`` (forward
            up to :data:`FORWARD_UP_TO` values).
        out: directory for ``tune.json``, ``tune.png`` and the tuned run's
            ``summary.json``, ``final.h5`` and ``profiles.png``.
        **overrides: scene parameters and options, as for :func:`jaxsph.run` (``alpha``
            and ``beta`` set the starting values).

    Raises:
        ValueError: bad input, before anything compiles. TuneError: a tuning run failed.
    """
    import optax

    t0 = _time.perf_counter()
    if scene not in SCENES:
        raise ValueError(f"unknown scene {scene!r}; see 'jaxsph scenes'")
    if isinstance(fit, str):
        fit = tuple(k.strip() for k in fit.split(",") if k.strip())
    fit = tuple(fit)
    if not fit:
        raise ValueError("fit names no parameter; choose from " + ", ".join(PARAMETERS))
    if len(set(fit)) != len(fit):
        raise ValueError("fit names a parameter twice")
    if optimizer not in OPTIMIZERS:
        raise ValueError(f"optimizer must be one of {', '.join(OPTIMIZERS)}, got {optimizer!r}")
    if not (np.isfinite(learning_rate) and learning_rate > 0):
        raise ValueError(f"learning_rate must be > 0, got {learning_rate}")
    if int(iterations) < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    if not (np.isfinite(tol) and tol >= 0):
        raise ValueError(f"tol must be >= 0, got {tol}")
    _levels(checkpoint_every)  # chunk lengths >= 1, outermost first
    if horizon is not None and (int(horizon) != horizon or horizon < 1):
        raise ValueError(f"horizon must be an integer >= 1 steps, got {horizon}")
    if fixed_dt is not None and not (np.isfinite(fixed_dt) and fixed_dt > 0):
        raise ValueError(f"fixed_dt must be > 0, got {fixed_dt}")
    mode = resolve_mode(mode, len(fit))
    if precision not in ("f64", "f32"):
        raise ValueError(f"precision must be 'f64' or 'f32', got {precision!r}")
    guess = dict(guess or {})
    for k, v in guess.items():
        if k not in fit:
            raise ValueError(f"guess gives {k!r}, which fit does not name")
        if k == "gamma":
            raise ValueError("guess cannot set gamma (the scene's energies are built with "
                             "its gamma): set the scene's gamma instead")
        if not (isinstance(v, int | float) and np.isfinite(v) and v > 0):
            raise ValueError(f"guess {k} must be a number > 0, got {v!r}")
    overrides = dict(overrides) | {k: v for k, v in guess.items() if k in PARAMETERS}
    run_kw, scene_kw = api._split_options(overrides)
    if n is not None:
        scene_kw["n"] = n
    if t_end is not None:
        scene_kw["t_end"] = t_end
    sc = make_scene(scene, **scene_kw)
    known = PARAMETERS + tuple(sc.initial)
    for k in fit:
        if k not in known:
            raise ValueError(f"unknown parameter {k!r} to fit; choose from "
                             + ", ".join(known))
    if "alpha_u" in fit and sc.physics.conductivity is None:
        raise ValueError("alpha_u acts only with a conductivity: set conductivity=price2008 "
                         "(or velocity) to fit it")
    for k in ("alpha_min", "sigma"):
        if k in fit and not sc.physics.alpha_switch:
            raise ValueError(f"{k} acts only with a per-particle alpha switch: set "
                             f"viscosity_switch=mm97 (or cd10) to fit it")
    initial_fit = tuple(k for k in fit if k not in PARAMETERS)
    start = {k: float(guess.get(k, sc.values[k])) for k in initial_fit}
    physics = replace(sc.physics, precision=precision)
    sc = replace(sc, physics=physics)
    spec = parse_loss(loss, times, float(sc.t_end))
    if target is None:
        tgt = ExactTarget(sc, spec.times)
    else:
        tgt = SnapshotTarget(target, sc, physics, spec.times)
    run_kw = SCENES[scene].run_defaults | run_kw
    settings = api.neighbor_settings(run_kw, NeighborSettings())
    out_dir = Path(out) if out is not None else None
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)

    # The checked run at the starting values: the figures before, and the step.
    before = api.run(scene, precision=precision, **(scene_kw | start), **run_kw)
    dt = fixed_dt if fixed_dt is not None else 0.8 * _shortest_mean_step(before.frames)
    base = sc.params.astype(physics.dtype)
    u = from_params(base, tuple(k for k in fit if k in PARAMETERS))
    u |= {k: unconstrained(v, physics.dtype) for k, v in start.items()}
    template = initial_state(u, sc.particles.astype(physics.dtype), sc.initial)
    particles, search, nbrs = driver.prepare(template, base, physics, settings)
    u = {k: u[k] for k in fit}

    history: list[dict] = []
    summary = {"scene": scene, "parameters": sc.values, "fit": list(fit),
               "loss": spec.describe(), "loss_spec": {"norm": spec.norm,
                                                      "weights": dict(spec.weights),
                                                      "times": list(spec.times)},
               "target": tgt.label, "optimizer": optimizer, "learning_rate": learning_rate,
               "iterations_budget": int(iterations), "tol": tol, "precision": precision,
               "fixed_dt": dt, "steps_per_run": sum(k for _, k in segments(spec.times, dt)),
               "checkpoint_every": checkpoint_every, "horizon": horizon, "mode": mode,
               "before": {"params": _values(base), "l1": before.summary.get("l1")},
               "iterations": history}
    if initial_fit:
        summary["before"]["initial"] = dict(start)

    def save():
        if out_dir is not None:
            _write_json(out_dir / "tune.json", summary)

    opt = optax.adam(learning_rate) if optimizer == "adam" else optax.lbfgs()

    def compile_loss(search, nbrs):
        """The jitted ``value_and_grad``, the value alone, and the L-BFGS update (whose
        line search calls the value) for one list."""
        fn = make_loss(sc, particles, search, nbrs, base, spec, tgt, dt, checkpoint_every,
                       horizon)
        value = jax.jit(lambda x: fn(x)[0])

        def lbfgs_update(grad, opt_state, u, val):
            return opt.update(grad, opt_state, u, value=val, grad=grad, value_fn=value)

        grad_of = (forward_value_and_grad if mode == "forward" else jax.value_and_grad)
        return jax.jit(grad_of(fn, has_aux=True)), jax.jit(lbfgs_update)

    vg, lbfgs_step = compile_loss(search, nbrs)
    opt_state = opt.init(u)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=int(iterations), desc=f"tune {scene}", unit="it")
    best = (np.inf, u)
    margin = settings.cutoff_margin
    recoveries = summary["recoveries"] = []
    quiet_steps = 0
    stopped = "iteration budget"
    try:
        for it in range(int(iterations)):
            t_it = _time.perf_counter()
            for attempt in range(6):
                (val, aux), grad = vg(u)
                bits = simulation_status(aux["state"], aux["nbrs"], search, sc.physics) | int(
                    aux["observe_bits"])
                # a run that failed for good (non-finite values, ...) is not recovered: its
                # end state would size the list absurdly
                if (bits & RECOVER and attempt < 5 and _failure(bits) is None
                        and np.isfinite(float(val))):  # as the driver does, then run again
                    if bits & H_BEYOND_LIST:
                        margin = 1.0 + 2.0 * (margin - 1.0)
                    if bits & H_NOT_CONVERGED:
                        sc = replace(sc, physics=sc.physics.replace(
                            h_iterations=sc.physics.h_iterations + 2))
                    end = aux["state"].particles
                    try:
                        search, nbrs = allocate(
                            sc.physics, particles.position, particles.smoothing_length,
                            settings, previous=search, grow=int(aux["nbrs"].overflow) | int(
                                aux["observe_bits"]), margin=margin,
                            also=((end.position, end.smoothing_length),))
                    except ValueError as err:  # the run's end state cannot be listed
                        summary["stopped"] = "failed"
                        save()
                        at = _fmt_params(to_params(u, base), u, fit)
                        raise TuneError(f"the tuning run at {at} (iteration {it}) failed: "
                                        f"its neighbour list could "
                                        f"not be re-allocated ({err}); give a shorter "
                                        f"fixed_dt", history) from err
                    recoveries.append({"iteration": it, "status": bits,
                                       "capacity": search.capacity, "margin": margin,
                                       "h_iterations": sc.physics.h_iterations})
                    vg, lbfgs_step = compile_loss(search, nbrs)
                    continue
                break
            params_now = to_params(u, base)
            cause = _failure(bits) or ("the neighbour list kept overflowing" if bits & RECOVER
                                       else None)
            val = float(val)
            if cause is not None or not np.isfinite(val):
                summary["stopped"] = "failed"
                save()
                where = "; the iterations so far are in tune.json" if out_dir else ""
                hint = (f" (the fixed step {dt:.4g} may be too long for these values: give a "
                        f"shorter fixed_dt)" if cause else "")
                raise TuneError(f"the tuning run at {_fmt_params(params_now, u, fit)} (iteration "
                                f"{it}) failed: {cause or 'a non-finite loss'}{hint}{where}",
                                history)
            gnorm = float(jnp.sqrt(sum(jnp.sum(g * g) for g in grad.values())))
            history.append({"iteration": it, "loss": val,
                            "loss_per_time": [float(x) for x in aux["per_time"]],
                            "params": _values(params_now) | _initial_values(u),
                            "grad_norm": gnorm,
                            "wall_s": _time.perf_counter() - t_it})
            if val < best[0]:
                best = (val, u)
            if bar is not None:
                bar.update(1)
                now = history[-1]["params"]
                bar.set_postfix(loss=f"{val:.4g}", **{k: f"{now[k]:.4g}" for k in fit})
            save()
            if len(history) > 1:
                prev = history[-2]["loss"]
                quiet_steps = quiet_steps + 1 if abs(val - prev) <= tol * abs(prev) else 0
                if quiet_steps >= 3:
                    stopped = f"loss changed by less than tol = {tol:g} for three iterations"
                    break
            if not np.isfinite(gnorm) or gnorm == 0:
                stopped = "zero gradient" if gnorm == 0 else "non-finite gradient"
                break
            if optimizer == "adam":
                updates, opt_state = opt.update(grad, opt_state, u)
            else:
                updates, opt_state = lbfgs_step(grad, opt_state, u, jnp.asarray(val))
            u = optax.apply_updates(u, updates)
    finally:
        if bar is not None:
            bar.close()

    tuned = to_params(best[1], base)
    values = (_values(tuned) | _initial_values(best[1]))
    values = {k: values[k] for k in fit}
    after = _checked_run(scene, scene_kw, run_kw, values, precision, out_dir)
    summary.update({"stopped": stopped, "best_iteration": int(np.argmin(
        [h["loss"] for h in history])), "best_loss": best[0], "tuned": _values(tuned),
        "after": {"params": _values(tuned), "l1": after.summary.get("l1")},
        "wall_s": _time.perf_counter() - t0})
    if initial_fit:
        found = _initial_values(best[1])
        summary["after"]["initial"] = found
        summary["initial"] = {
            k: {"start": start[k], "recovered": found[k], "scene_value": float(sc.values[k]),
                # with the scene's exact reference as the target, the scene's value is the
                # truth; a snapshot target's truth is whatever run made it
                **({"relative_error": found[k] / float(sc.values[k]) - 1.0}
                   if target is None else {})} for k in initial_fit}
    if out_dir is not None:
        save()
        plot_tuning(out_dir / "tune.png", summary)
    return TuneResult(tuned, history, before, after, summary, values)


def _shortest_mean_step(frames: list[dict]) -> float:
    """The shortest mean step over the chunks between saved frames (the first chunk of a
    shock problem, whose steps are the shortest, usually)."""
    times = np.array([f["time"] for f in frames], np.float64)
    steps = np.array([f["step"] for f in frames], np.float64)
    keep = np.diff(steps) > 0
    return float(np.min(np.diff(times)[keep] / np.diff(steps)[keep]))


def _checked_run(scene, scene_kw, run_kw, values, precision, out_dir):
    """The checked run (:func:`jaxsph.run`) at the tuned values."""
    kw = scene_kw | {k: v for k, v in values.items() if k != "gamma"}
    if "gamma" not in values:
        return api.run(scene, precision=precision, out=out_dir, **kw, **run_kw)
    sc = make_scene(scene, **kw)
    if "gamma" in sc.values:  # the scene builds with its gamma (energies from pressures)
        return api.run(scene, precision=precision, out=out_dir, **kw,
                       gamma=values["gamma"], **run_kw)
    params = replace(sc.params, gamma=jnp.asarray(values["gamma"], sc.params.gamma.dtype))
    return api.run(replace(sc, params=params), precision=precision, out=out_dir, **run_kw)


def _initial_values(u: dict) -> dict:
    """The initial quantities of ``u`` (softplus of the unconstrained values)."""
    return {k: float(jax.nn.softplus(x)) for k, x in u.items() if k not in PARAMETERS}


def _fmt_params(params: Params, u: dict, fit) -> str:
    vals = _values(params) | _initial_values(u)
    return ", ".join(f"{k} = {vals[k]:.6g}" for k in fit)


def plot_tuning(path: str | Path, summary: dict) -> Path:
    """``tune.png``: the loss and the fitted parameters against the iteration."""
    from .plot import new_figure

    hist = summary["iterations"]
    its = [h["iteration"] for h in hist]
    fig = new_figure(figsize=(10, 3.8))
    a, b = fig.subplots(1, 2)
    a.semilogy(its, [h["loss"] for h in hist], "o-", ms=3)
    a.set_xlabel("iteration")
    a.set_ylabel("loss")
    a.set_title(summary["loss"], fontsize=9)
    for k in summary["fit"]:
        b.plot(its, [h["params"][k] for h in hist], "o-", ms=3, label=k)
    b.set_xlabel("iteration")
    b.set_ylabel("value")
    b.legend()
    b.set_title(f"{summary['scene']}: {summary['optimizer']}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return Path(path)
