"""The Python API that mirrors the command line: ``jaxsph.run("sod", n=720)``."""

from __future__ import annotations

import json
import time as _time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from . import driver, programs
from .driver import RunStats, SimulationError
from .integrate import SimState
from .io.hdf5 import FrameWriter, write_snapshot
from .metrics import conservation, l1_errors, physical_positions, totals
from .neighbors import NeighborSettings
from .scenes import SCENES, Scene, make_scene
from .scenes.base import _coerce

RUN_OPTIONS = ("fixed_dt", "chunk_steps", "max_steps", "dt_min", "capacity_multiplier",
               "cutoff_margin", "skin", "neighbor_method", "blast", "compact")


@dataclass
class Result:
    """What :func:`run` returns.

    Attributes:
        scene: the scene that ran.
        final: the final :class:`~jaxsph.integrate.SimState` (box-frame positions).
        frames: saved frames (dicts of numpy arrays; ``position`` in physical coordinates).
        summary: the numbers written to ``summary.json``.
        stats: counters and timings.
    """

    scene: Scene
    final: SimState
    frames: list[dict]
    summary: dict
    stats: RunStats
    final_frame: dict | None = None  # the last frame in the box frame (for the writers)


def _split_options(overrides: dict[str, Any]) -> tuple[dict, dict]:
    run_kw = {k: overrides.pop(k) for k in list(overrides) if k in RUN_OPTIONS}
    return run_kw, overrides


def _num(name, value, kind=float, default=None):
    if value is None:
        return default
    if isinstance(value, str):
        if value.lower() in ("none", "off"):
            return None
        try:
            value = kind(float(value)) if kind is int else kind(value)
        except ValueError:
            raise ValueError(f"{name} must be a number, got {value!r}") from None
    return kind(value)


def neighbor_settings(run_kw: dict, base: NeighborSettings) -> NeighborSettings:
    """The list settings of the run options in ``run_kw``, ``base`` for those not given."""
    return NeighborSettings(
        capacity_multiplier=_num("capacity_multiplier", run_kw.get("capacity_multiplier"),
                                 float, base.capacity_multiplier),
        cutoff_margin=_num("cutoff_margin", run_kw.get("cutoff_margin"), float,
                           base.cutoff_margin),
        skin=_num("skin", run_kw.get("skin"), float, base.skin),
        method=run_kw.get("neighbor_method", base.method),
        compact=run_kw.get("compact", base.compact),
        blast=bool(_coerce("blast", run_kw.get("blast", base.blast), base.blast)))


def run_numbers(run_kw: dict) -> tuple:
    """``(fixed_dt, chunk_steps, max_steps, dt_min)`` of the run options in ``run_kw``."""
    return (_num("fixed_dt", run_kw.get("fixed_dt"), float),
            _num("chunk_steps", run_kw.get("chunk_steps"), int, 100),
            _num("max_steps", run_kw.get("max_steps"), int, 10_000_000),
            _num("dt_min", run_kw.get("dt_min"), float))


def summarize(scene: Scene, frames: list[dict], stats: RunStats, precision: str,
              wall: dict | None = None, totals: list[dict] | None = None) -> dict:
    """The summary dictionary (JSON-ready) of a finished run."""
    last = frames[-1]
    gamma = float(scene.params.gamma)
    l1 = None
    note = None
    if scene.reference is not None:
        if scene.valid_until is not None and last["time"] > scene.valid_until + 1e-12:
            note = (f"no L1 errors: the reference holds only until t = "
                    f"{scene.valid_until:.4g} (waves from the boundaries or other interfaces "
                    f"reach the region after that)")
        else:
            l1 = l1_errors(last, scene.reference, scene.origin, scene.region, gamma,
                           scene.profile, scene.center)
    out = {
        "scene": scene.name,
        "parameters": scene.values,
        "physics": asdict(scene.physics),
        "alpha": float(scene.params.alpha),
        "beta": float(scene.params.beta),
        "alpha_u": float(scene.params.alpha_u),
        "alpha_min": float(scene.params.alpha_min),
        "sigma": float(scene.params.sigma),
        "gamma": gamma,
        "precision": precision,
        "n_particles": int(np.asarray(last["mass"]).shape[0]),
        "time": last["time"],
        "steps": stats.steps,
        "l1": l1,
        "l1_region": list(scene.region) if scene.region is not None else None,
        "profile": scene.profile,
        "conservation": conservation(frames, gamma, totals),
        "timings": {"setup_s": stats.setup_s, "compile_s": stats.compile_s,
                    "run_s": stats.run_s} | (wall or {}),
        "neighbors": {"capacity": stats.neighbor_capacity,
                      "reallocations": stats.reallocations,
                      "margin_widenings": stats.cutoff_rebuilds,
                      "retried_chunks": stats.retried_chunks,
                      "compiled_chunks": stats.compiled_chunks,
                      "list_builds": stats.list_builds} | stats.list_info,
        "programs": {"loaded": stats.programs_loaded, "compiled": stats.programs_compiled},
    }
    if note:
        out["note"] = note
    out["warnings"] = precision_warnings(out["conservation"], stats.steps, precision, frames)
    if scene.metrics is not None:
        out["metrics"] = scene.metrics([_to_physical(f, scene.origin) for f in frames])
    return out


EPS32 = float(np.finfo(np.float32).eps)
ENERGY_WARNING = 1e-3  # a total energy change beyond this is reported in any precision


def precision_warnings(cons: dict, steps: int, precision: str, frames: list[dict]) -> list:
    """What the run can tell about its own trustworthiness (the summary's ``warnings``):

    - the total energy changed by more than :data:`ENERGY_WARNING` (any precision);
    - float32: the energy error is at float32's round-off floor, ``sqrt(steps) * eps32``,
      so that a smaller step would not lower it (the figure is no longer the scheme's);
    - float32: the thermal energy is below ``eps32`` of the total somewhere in the run,
      so heat changes smaller than float32 resolves in the total cannot be checked;
    - float32: a time step below 1e3 ulps of the time (the clock loses digits).
    """
    out = []
    de = cons["energy"]["max_relative_change"]
    if de > ENERGY_WARNING:
        out.append(f"the total energy changed by {de:.2e} of its initial value, more than "
                   f"{ENERGY_WARNING:g}: the run is not trustworthy past that point")
    if precision != "f32":
        return out
    floor = np.sqrt(max(steps, 1)) * EPS32
    if 0 < steps and de <= floor:
        out.append(f"float32: the energy error {de:.2e} is at float32's round-off floor "
                   f"(sqrt({steps} steps) * {EPS32:.1e} = {floor:.1e}); a smaller step "
                   f"will not lower it; run in f64 for the scheme's own figure")
    shares = [t["thermal"] / max(t["energy"], 1e-300) for t in map(totals, frames)]
    if shares and min(shares) < EPS32:
        out.append(f"float32: the thermal energy falls to {min(shares):.1e} of the total, "
                   f"below float32's resolution of it ({EPS32:.1e}): heating and cooling "
                   f"cannot be checked against the total energy; run in f64")
    times = [f["time"] for f in frames]
    if len(times) > 1 and steps > 0:
        dt = (times[-1] - times[0]) / steps
        ulp = float(np.spacing(np.float32(max(abs(times[-1]), 1e-30))))
        if dt < 1e3 * ulp:
            out.append(f"float32: the mean time step {dt:.2e} is below 1e3 ulps of the time "
                       f"({ulp:.1e}): the clock loses digits; run in f64")
    return out


def _to_physical(frame: dict, origin) -> dict:
    out = dict(frame)
    out["position"] = physical_positions(frame, origin)
    return out


def run(scene: str | Scene = "sod", *, n: int | None = None, t_end: float | None = None,
        precision: str = "f64", out: str | Path | None = None, progress: bool = False,
        save_frames: bool = True, neighbor: NeighborSettings | None = None,
        timings: dict | None = None, save_every: float | None = None,
        on_running: Callable[[], None] | None = None, **overrides: Any) -> Result:
    """Run a scene, like ``jaxsph run SCENE`` on the command line.

    Args:
        scene: a registered scene name (see ``jaxsph scenes``) or a :class:`Scene`.
        n: resolution (the scene's ``n``).
        t_end: end time (default: the scene's).
        precision: "f64" (default) or "f32".
        out: directory for ``summary.json``, ``final.h5`` and ``profiles.png`` (None: no files).
        progress: show a progress bar.
        save_frames: keep a frame after every chunk.
        neighbor: neighbour-list sizing (or the options below).
        timings: extra entries for the summary's timings (the CLI adds ``import_s``).
        save_every: take a frame every ``save_every`` in time (the steps land on each),
            instead of after every chunk; with ``out``, the frames are streamed to
            ``out/frames.h5`` as the run goes and not kept in memory (``frames`` then holds
            the first and the last; the summary's conservation covers them all, the
            scene's own figures only those two).
        on_running: called once, when the first chunk of steps has run: the programs
            are compiled or loaded by then, so work it hands to another thread overlaps the
            steps (which release the GIL) instead of the set-up (the CLI imports
            matplotlib so).
        **overrides: scene parameters, physics options (kernel, formulation, eta_h, ...),
            ``alpha``/``beta``, and run options ``fixed_dt``, ``chunk_steps``, ``max_steps``,
            ``dt_min``, ``capacity_multiplier``, ``cutoff_margin``, ``skin``,
            ``neighbor_method``, ``blast``, ``compact`` (see
            :class:`~jaxsph.neighbors.NeighborSettings`).

    Raises:
        ValueError: bad input, before anything compiles.
        SimulationError: the run could not go on; ``last_good.h5`` is written to ``out``.
    """
    t_start = _time.perf_counter()
    counts = dict(programs.COUNTS)  # the scene's programs (its lattice sum) count too
    if precision not in ("f64", "f32"):
        raise ValueError(f"precision must be 'f64' or 'f32', got {precision!r}")
    run_kw, overrides = _split_options(dict(overrides))
    if isinstance(scene, str):
        if n is not None:
            overrides["n"] = n
        if t_end is not None:
            overrides["t_end"] = t_end
        scene_name = scene
        scene = make_scene(scene_name, **overrides)
        run_kw = SCENES[scene_name].run_defaults | run_kw
    elif overrides or n is not None:
        raise ValueError("parameters can only be overridden when the scene is given by name")
    elif t_end is not None:
        scene = replace(scene, t_end=float(t_end))
    t_final = float(scene.t_end)
    physics = replace(scene.physics, precision=precision)
    scene = replace(scene, physics=physics)
    if neighbor is None:
        neighbor = neighbor_settings(run_kw, NeighborSettings())
    fixed_dt, chunk_steps, max_steps, dt_min = run_numbers(run_kw)
    out_dir = Path(out) if out is not None else None
    gamma = float(scene.params.gamma)

    bar = None
    callback = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=t_final, unit="t", desc=scene.name,
                   bar_format="{l_bar}{bar}| t={n:.4g}/{total:.4g} [{elapsed}<{remaining}]")

        def callback(state):
            bar.n = min(float(state.time), t_final)
            bar.set_postfix(step=int(state.step), refresh=False)
            bar.refresh()

    if on_running is not None:
        shown, once = callback, [on_running]

        def callback(state):
            if once:
                once.pop()()
            if shown is not None:
                shown(state)

    save_times = writer = None
    streamed: list[dict] = []
    if save_every is not None:
        save_every = float(save_every)
        if not (np.isfinite(save_every) and save_every > 0):
            raise ValueError(f"save_every must be a time > 0, got {save_every}")
        count = int(np.floor(t_final / save_every + 1e-9))
        save_times = [k * save_every for k in range(1, count + 1)
                      if k * save_every < t_final * (1 - 1e-12)]
        if out_dir is not None:
            frames_h5 = FrameWriter(out_dir / "frames.h5", box=physics.box,
                                    origin=scene.origin, gamma=gamma)

            def writer(frame):
                frames_h5(frame)
                streamed.append(totals(frame))
    try:
        result = driver.run(scene.particles, scene.params, physics, t_final,
                            fixed_dt=fixed_dt, chunk_steps=chunk_steps, max_steps=max_steps,
                            dt_min=dt_min, neighbor=neighbor, save_frames=True,
                            progress=callback, save_times=save_times, on_frame=writer)
    except SimulationError as err:
        if out_dir is not None:
            frame = driver.frame_of(err.last_good)
            write_snapshot(out_dir / "last_good.h5", frame, box=physics.box,
                           origin=scene.origin, gamma=gamma)
            err.args = (err.args[0] + f"; last good state written to {out_dir / 'last_good.h5'}",)
        raise
    finally:
        if bar is not None:
            bar.close()
        if writer is not None:
            frames_h5.close()
    wall = {"total_s": _time.perf_counter() - t_start} | (timings or {})
    result.stats.programs_loaded = programs.COUNTS["loaded"] - counts["loaded"]
    result.stats.programs_compiled = programs.COUNTS["compiled"] - counts["compiled"]
    scene = replace(scene, physics=result.physics)  # as run (h_iterations may have grown)
    summary = summarize(scene, result.frames, result.stats, precision, wall,
                        streamed if writer is not None else None)
    if writer is not None:
        summary["frames_h5"] = {"frames": len(streamed), "save_every": save_every}
    frames = [_to_physical(f, scene.origin) for f in result.frames] if save_frames else [
        _to_physical(result.frames[-1], scene.origin)]
    res = Result(scene=scene, final=result.final, frames=frames, summary=summary,
                 stats=result.stats, final_frame=result.frames[-1])
    if out_dir is not None:
        write_outputs(res, out_dir)
    return res


def write_outputs(res: Result, out_dir: str | Path) -> None:
    """``summary.json``, ``final.h5`` and ``profiles.png`` in ``out_dir``."""
    from .plot import plot_profiles

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    scene = res.scene
    last_box = res.final_frame
    write_snapshot(out_dir / "final.h5", last_box, box=scene.physics.box, origin=scene.origin,
                   gamma=float(scene.params.gamma))
    plot_profiles(out_dir / "profiles.png", last_box, scene,
                  reference=scene.reference if res.summary.get("l1") else None,
                  title=f"{scene.name}: t = {res.summary['time']:.4g}, "
                  f"{res.summary['n_particles']} particles in the box",
                  extra=(None if scene.plot_extra is None
                         else lambda ax: scene.plot_extra(ax, res.frames)))
    (out_dir / "summary.json").write_text(json.dumps(res.summary, indent=2, default=float))
