"""Scene container and registry.

A scene holds its initial conditions, the static physics it needs (so only that is
compiled), its differentiable parameters, its default end time and its reference
solution where one is known.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..state import Params, Particles, Physics

# Options every scene accepts through ``--set`` / keyword arguments.
PHYSICS_OPTIONS = ("kernel", "formulation", "adaptive_h", "eta_h", "h_iterations", "h_tol",
                   "viscosity", "viscosity_switch", "gradient", "conductivity", "eos",
                   "cfl", "force_cfl", "row_chunk", "pair_kernels")
PARAM_OPTIONS = ("alpha", "beta", "alpha_u", "alpha_min", "sigma")
# Options that accept "none" to switch a term off.
NULLABLE = ("viscosity", "viscosity_switch", "conductivity")


@dataclass(frozen=True)
class Scene:
    """One ready-to-run problem.

    Attributes:
        name: registry name.
        particles: initial state in the box frame ``[0, L)``.
        physics: static choices.
        params: differentiable alpha, beta, gamma.
        t_end: default end time.
        origin: physical coordinate of the box corner (output adds it to positions).
        reference: ``f(x_physical [n, dim], t) -> {"rho", "v", "p", "e"}`` or None; ``v`` is
            the profile velocity (see ``profile``).
        region: ``(lo, hi)`` of the profile coordinate where the reference is compared, or
            None (everywhere).
        valid_until: the reference holds in ``region`` up to this time (None: always).
        plot_range: ``(lo, hi)`` of the profile coordinate that the profile plot shows.
        values: the resolved scene parameters.
        profile: the coordinate of profiles and L1 errors: ``"x"`` (velocity along x),
            ``"r"`` (distance from ``center``, radial velocity) or ``"phi"`` (distance from
            ``center``, azimuthal velocity; 2-D).
        center: physical centre of radial profiles.
        metrics: ``f(frames) -> dict`` of the scene's own figures (the saved frames, in
            physical coordinates), added to the summary; None for none.
        plot_map: also draw a map of the density (2-D and 3-D scenes).
        plot_extra: ``f(ax, frames)`` draws one more panel of the scene's own (or None).
        initial: the initial quantities that can be fitted (inverse problems):
            ``{name: f(particles, value) -> particles}``, each the initial state at another
            value of the scene parameter ``name`` (pure jax, differentiable in ``value``;
            positions and masses unchanged).
    """

    name: str
    particles: Particles
    physics: Physics
    params: Params
    t_end: float
    origin: tuple[float, ...]
    reference: Callable[[np.ndarray, float], dict] | None = None
    region: tuple[float, float] | None = None
    valid_until: float | None = None
    plot_range: tuple[float, float] | None = None
    values: dict = field(default_factory=dict)
    profile: str = "x"
    center: tuple[float, ...] | None = None
    metrics: Callable[[list], dict] | None = None
    plot_map: bool = False
    plot_extra: Callable | None = None
    initial: dict[str, Callable] = field(default_factory=dict)


@dataclass(frozen=True)
class SceneSpec:
    """Registry entry: a builder and its documented parameters with defaults.

    ``builder(**scene_parameters, physics_options={...})`` builds the scene with the
    physics options applied (the initial h and the masses depend on them):
    ``physics_defaults`` of the scene, overridden by the user's. ``param_defaults`` are the
    scene's own alpha/beta where they differ from the engine's (1, 2). ``run_defaults`` are
    the scene's run options (``skin``, ``chunk_steps``, ...) where the engine's would waste
    time, overridden by the user's.
    """

    name: str
    description: str
    builder: Callable[..., Scene]
    defaults: dict[str, Any]
    docs: dict[str, str]
    physics_defaults: dict[str, Any] = field(default_factory=dict)
    param_defaults: dict[str, Any] = field(default_factory=dict)
    run_defaults: dict[str, Any] = field(default_factory=dict)


SCENES: dict[str, SceneSpec] = {}


def register(spec: SceneSpec) -> SceneSpec:
    SCENES[spec.name] = spec
    return spec


def _coerce(name: str, value: Any, default: Any) -> Any:
    """Convert ``value`` (often a string from the command line) to the type of ``default``."""
    if isinstance(value, str) and not isinstance(default, str):
        text = value.strip()
        low = text.lower()
        if isinstance(default, bool):
            if low in ("1", "true", "yes", "on"):
                return True
            if low in ("0", "false", "no", "off"):
                return False
            raise ValueError(f"{name} must be true or false, got {value!r}")
        if default is None and low in ("none", "null", "off"):
            return None
        try:
            if isinstance(default, int):
                as_float = float(text)
                if as_float != int(as_float):
                    raise ValueError
                return int(as_float)
            return float(text)
        except ValueError:
            if default is None:
                return text
            kind = "an integer" if isinstance(default, int) else "a number"
            raise ValueError(f"{name} must be {kind}, got {value!r}") from None
    if isinstance(default, bool):
        if not isinstance(value, bool | np.bool_):
            raise ValueError(f"{name} must be true or false, got {value!r}")
        return bool(value)
    if isinstance(default, int) and not isinstance(value, bool):
        if isinstance(value, float) and value == int(value):
            return int(value)
        if not isinstance(value, int | np.integer):
            raise ValueError(f"{name} must be an integer, got {value!r}")
        return int(value)
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, int | float | np.number):
            raise ValueError(f"{name} must be a number, got {value!r}")
        return float(value)
    return value


def _physics_defaults() -> dict[str, Any]:
    fields = {f.name: f.default for f in dataclasses.fields(Physics)
              if f.name in PHYSICS_OPTIONS}
    return fields


def scene_parameters(name: str) -> dict[str, Any]:
    """All parameters that scene ``name`` accepts, with defaults (scene, physics, params)."""
    spec = get_spec(name)
    out = dict(spec.defaults)
    defaults = Params.create()
    out.update({k: float(getattr(defaults, k)) for k in PARAM_OPTIONS} | spec.param_defaults)
    for k, v in (_physics_defaults() | spec.physics_defaults).items():
        out.setdefault(k, v)
    return out


def get_spec(name: str) -> SceneSpec:
    if name not in SCENES:
        raise ValueError(f"unknown scene {name!r}; available: {', '.join(sorted(SCENES))}")
    return SCENES[name]


def make_scene(name: str, **overrides: Any) -> Scene:
    """Build scene ``name`` with parameters overridden by keyword.

    Keys may be the scene's own parameters, any of ``PHYSICS_OPTIONS`` or ``alpha``/``beta``;
    anything else is a ValueError that lists the valid keys.
    """
    spec = get_spec(name)
    valid = scene_parameters(name)
    unknown = sorted(set(overrides) - set(valid))
    if unknown:
        raise ValueError(f"unknown parameter(s) {', '.join(unknown)} for scene {name!r}; "
                         f"valid: {', '.join(sorted(valid))}")
    scene_kw = {}
    physics_kw = {}
    params_kw = {}
    for key, default in valid.items():
        if key in overrides:
            raw = overrides[key]
            if key in NULLABLE and (raw is None or (
                    isinstance(raw, str) and raw.strip().lower() in ("none", "off", "null"))):
                value = None
            else:
                value = _coerce(key, raw, default)
        else:
            value = default
        if key in PHYSICS_OPTIONS:
            if key in overrides or key in spec.physics_defaults:
                physics_kw[key] = value
        elif key in PARAM_OPTIONS:
            params_kw[key] = value
        else:
            scene_kw[key] = value
    scene = spec.builder(**scene_kw, physics_options=physics_kw)
    physics = scene.physics
    params = Params.create(gamma=float(scene.params.gamma),
                           **{k: params_kw.get(k, float(getattr(scene.params, k)))
                              for k in PARAM_OPTIONS})
    values = dict(scene.values)
    values.update(physics_kw)
    values.update(params_kw)
    return dataclasses.replace(scene, physics=physics, params=params, values=values)


def lattice_density_factor(physics: Physics) -> float:
    """SPH density of an infinite regular lattice over its nominal value ``m / dx^dim``.

    With ``h = eta_h dx`` (solved self-consistently for adaptive h), the kernel sum over a
    lattice is not exactly ``1 / dx^dim`` (for M4 in 1-D at eta_h = 1.2 it is +0.18 %);
    scenes divide their masses by this factor so that the SPH density of the undisturbed
    lattice equals the requested density exactly. Computed by direct summation.
    """
    return _lattice_density_factor(physics.kernel_obj, physics.dim, float(physics.eta_h),
                                   bool(physics.adaptive_h))


@functools.lru_cache(maxsize=64)
def _lattice_density_factor(kernel, dim: int, eta_h: float, adaptive_h: bool) -> float:
    reach = int(np.ceil(kernel.support * eta_h * 1.5)) + 1
    axis = np.arange(-reach, reach + 1, dtype=np.float64)
    grid = np.stack(np.meshgrid(*([axis] * dim), indexing="ij"), axis=-1).reshape(-1, dim)
    r = np.sqrt(np.sum(grid**2, axis=1))
    # In numpy (the kernels take host values): no program to compile (the compiled sum
    # was 0.11-0.16 s of a cold Sod run's set-up).
    h = eta_h
    rho = 1.0
    for _ in range(200 if adaptive_h else 1):
        rho = float(np.sum(kernel.w(r, h, dim)))
        h_new = eta_h * rho ** (-1.0 / dim)
        if not adaptive_h or abs(h_new - h) < 1e-15 * h:
            break
        h = h_new
    return rho
