"""Ensembles of a scene, mirroring the command line: ``jaxsph.ensemble("sod", members=64,
vary=["alpha=0.2:2"])`` is ``jaxsph ensemble sod --members 64 --vary alpha=0.2:2``.

Members are built one by one (:func:`member_scenes`), then run together in one compiled
program (:func:`jaxsph.batch.run_batch`). Across processes started with
``jax.distributed.initialize`` the members are split into equal blocks, one per process,
each run on its process's devices; the results are gathered to every process and process 0
writes the files.
"""

from __future__ import annotations

import json
import time as _time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import jax
import numpy as np

from .api import (
    RUN_OPTIONS,
    _split_options,
    _to_physical,
    neighbor_settings,
    run_numbers,
    summarize,
)
from .batch import MemberFailure, ensemble_neighbors, run_batch
from .driver import RunStats
from .io.hdf5 import write_ensemble
from .sampling import Vary, parse_vary, sample_members
from .scenes import SCENES, Scene, make_scene, scene_parameters
from .scenes.base import PHYSICS_OPTIONS
from .state import Particles

ENSEMBLE_JSON = "ensemble.json"
ENSEMBLE_H5 = "final.h5"


@dataclass
class EnsembleResult:
    """What :func:`ensemble` returns.

    Attributes:
        scenes: every member's scene (as built, before the run).
        values: every member's values of the varied keys (and its seed where the scene
            has one).
        frames: per member, the frames saved (physical positions): the start, each save
            time and the end (a failed member's at its last good state). Across several
            processes, only this process's members (the summaries and the files hold all).
        summaries: per member, the numbers of a run's ``summary.json`` (L1 against the
            reference, conservation) plus ``member``, ``values`` and ``status``.
        summary: the whole ensemble (``ensemble.json``).
        failures: the members that stopped for good, by index.
        stats: the batch's counters and timings (this process's).
    """

    scenes: list[Scene]
    values: list[dict]
    frames: list[list[dict]]
    summaries: list[dict]
    summary: dict
    failures: dict[int, MemberFailure]
    stats: RunStats


def _vary_list(vary) -> list[Vary]:
    if vary is None:
        return []
    if isinstance(vary, dict):
        return [parse_vary(spec, key) for key, spec in vary.items()]
    if isinstance(vary, str):
        vary = [vary]
    return [parse_vary(v) for v in vary]


def perturb_positions(particles: Particles, scene: Scene, amplitude: float,
                      rng: np.random.Generator) -> Particles:
    """Each position moved by ``amplitude`` times its particle's spacing (``h / eta_h``),
    uniformly at random in ``[-1, 1]`` per axis; periodic axes wrap, walled and open ones
    keep the particle inside the box."""
    if amplitude == 0:
        return particles
    physics = scene.physics
    pos = np.asarray(particles.position, np.float64)
    spacing = np.asarray(particles.smoothing_length, np.float64) / physics.eta_h
    moved = pos + amplitude * spacing[:, None] * rng.uniform(-1.0, 1.0, pos.shape)
    for k, side in enumerate(physics.boundary):
        L = physics.box[k]
        lo, hi = side
        if lo == "periodic":
            moved[:, k] = np.mod(moved[:, k], L)
            moved[:, k] = np.where(moved[:, k] >= L, 0.0, moved[:, k])  # -1e-18 mod L = L
        else:
            if lo == "wall":
                moved[:, k] = np.maximum(moved[:, k], 1e-9 * L)
            if hi == "wall":
                moved[:, k] = np.minimum(moved[:, k], L * (1.0 - 1e-9))
    dtype = np.asarray(particles.position).dtype
    return Particles(moved.astype(dtype), particles.velocity, particles.internal_energy,
                     particles.mass, particles.smoothing_length, particles.alpha)


def member_scenes(scene: str, members: int | None, vary=None, sampling: str = "grid",
                  seed: int = 0, perturb: float = 0.0,
                  **overrides: Any) -> tuple[list[Scene], list[dict]]:
    """Build every member's scene: ``(scenes, values)``.

    Member ``i`` takes its sampled values of the varied keys, the scene's ``seed``
    parameter ``seed + i`` (where the scene has one and it is not varied), and, with
    ``perturb > 0``, positions jittered by ``perturb`` spacings (seeded by ``seed + i``).
    Members must share the particle count and the static physics.
    """
    if isinstance(scene, Scene):
        raise ValueError("an ensemble is built from a scene name, so that each member can "
                         "be built with its own values")
    if not np.isfinite(perturb) or perturb < 0 or perturb >= 0.5:
        raise ValueError(f"perturb must be in [0, 0.5) particle spacings, got {perturb}")
    valid = scene_parameters(scene)  # also the unknown-scene error
    varied = _vary_list(vary)
    for v in varied:
        if v.key in RUN_OPTIONS:
            raise ValueError(f"--vary {v.key}: a run option is one for the whole ensemble; "
                             f"set it with --set")
        if v.key in PHYSICS_OPTIONS:
            raise ValueError(f"--vary {v.key}: a physics option changes the compiled program, "
                             f"which the members share; vary alpha, beta or the scene's "
                             f"parameters")
        if v.key not in valid:
            raise ValueError(f"--vary {v.key}: not a parameter of scene {scene!r}; valid: "
                             f"{', '.join(sorted(k for k in valid if k not in PHYSICS_OPTIONS))}")
        if v.key in overrides:
            raise ValueError(f"{v.key} is both varied and set")
    samples = sample_members(varied, members, sampling, seed)
    scenes, values = [], []
    for i, vals in enumerate(samples):
        kw = dict(overrides) | vals
        if "seed" in valid and "seed" not in vals:
            kw["seed"] = int(seed) + i
            vals = vals | {"seed": int(seed) + i}
        try:
            sc = make_scene(scene, **kw)
        except ValueError as err:
            raise ValueError(f"member {i} ({_describe(vals)}): {err}") from None
        if perturb:
            rng = np.random.default_rng(int(seed) + i)
            sc = replace(sc, particles=perturb_positions(sc.particles, sc, perturb, rng))
        scenes.append(sc)
        values.append(vals)
    first = scenes[0]
    for i, sc in enumerate(scenes[1:], 1):
        if sc.particles.position.shape != first.particles.position.shape:
            raise ValueError(f"member {i} ({_describe(values[i])}) has "
                             f"{sc.particles.position.shape[0]} particles, member 0 has "
                             f"{first.particles.position.shape[0]}: members must share the "
                             f"particle count (vary values that keep it)")
        if sc.physics != first.physics:
            raise ValueError(f"member {i} ({_describe(values[i])}) needs other static physics "
                             f"than member 0 (box or boundaries): members share one program")
    return scenes, values


def _describe(vals: dict) -> str:
    return ", ".join(f"{k}={v:.6g}" if isinstance(v, float) else f"{k}={v}"
                     for k, v in vals.items()) or "no varied values"


def _block(members: int) -> range:
    """This process's members when the run spans several processes."""
    count, index = jax.process_count(), jax.process_index()
    size = -(-members // count)
    return range(min(index * size, members), min((index + 1) * size, members))


def _allgather_json(obj) -> list:
    """Every process's ``obj`` (JSON-ready), in process order."""
    from jax.experimental import multihost_utils

    data = np.frombuffer(json.dumps(obj, default=float).encode(), np.uint8)
    sizes = np.asarray(multihost_utils.process_allgather(np.array([data.size], np.int64)))
    buf = np.zeros(int(sizes.max()), np.uint8)
    buf[: data.size] = data
    every = np.asarray(multihost_utils.process_allgather(buf))
    return [json.loads(bytes(every[k, : int(sizes[k, 0])]).decode())
            for k in range(every.shape[0])]


def _allgather_frames(frames: list[dict], block: int) -> list[dict]:
    """The last frames of every process's members (each process holds ``<= block``)."""
    from jax.experimental import multihost_utils

    names = ("position", "velocity", "internal_energy", "mass", "smoothing_length",
             "density", "pressure")
    count = len(frames)
    local = {k: np.stack([f[k] for f in frames] + [frames[0][k]] * (block - count))
             for k in names}
    local["time"] = np.array([f["time"] for f in frames] + [0.0] * (block - count))
    local["step"] = np.array([f["step"] for f in frames] + [0] * (block - count))
    local["count"] = np.array([count])
    every = {k: np.asarray(multihost_utils.process_allgather(v)) for k, v in local.items()}
    out = []
    for p in range(every["count"].shape[0]):
        for i in range(int(every["count"][p, 0])):
            out.append({k: every[k][p, i] for k in names}
                       | {"time": float(every["time"][p, i]), "step": int(every["step"][p, i])})
    return out


def ensemble(scene: str = "sod", *, members: int | None = None, vary=None,
             sampling: str = "grid", seed: int = 0, perturb: float = 0.0,
             n: int | None = None, t_end: float | None = None, precision: str = "f64",
             out: str | Path | None = None, progress: bool = False, devices=None,
             save_times=(), timings: dict | None = None,
             **overrides: Any) -> EnsembleResult:
    """Run ``members`` members of a scene in one compiled program, like ``jaxsph ensemble``.

    Args:
        scene: a registered scene name.
        members: the member count (for ``grid`` sampling it may follow from the keys).
        vary: the varied keys: strings ``"KEY=LO:HI"``, ``"KEY=LO:HI:N"``, ``"KEY=V1,V2"``,
            or a dict ``{key: (lo, hi) | (lo, hi, n) | [values]}`` (see
            :mod:`jaxsph.sampling`). alpha, beta and any scene parameter that keeps the
            particle count (Riemann states, gamma, blast energy, amplitudes, seeds).
        sampling: "grid", "uniform" or "lhs" (Latin hypercube).
        seed: seeds the sampling, each member's scene seed (``seed + i``) and the
            perturbations.
        perturb: jitter every initial position by up to this many particle spacings.
        n, t_end, precision, overrides: as in :func:`jaxsph.run`, the same for every member.
        out: directory for ``ensemble.json`` (everything), ``members/NNNNN.json`` (each
            member's summary) and ``final.h5`` (the final states with a member axis).
        progress: show a progress bar.
        devices: the devices the member axis is sharded over (default: this process's).
        save_times: times where every member keeps a frame (the steps land on them).

    A member that fails for good is reported (``failures``, ``status`` in its summary, its
    last good state in ``final.h5``) while the others finish.
    """
    t_start = _time.perf_counter()
    if precision not in ("f64", "f32"):
        raise ValueError(f"precision must be 'f64' or 'f32', got {precision!r}")
    run_kw, overrides = _split_options(dict(overrides))
    if n is not None:
        overrides["n"] = n
    if t_end is not None:
        overrides["t_end"] = t_end
    scenes, values = member_scenes(scene, members, vary, sampling, seed, perturb, **overrides)
    run_kw = SCENES[scene].run_defaults | run_kw
    m = len(scenes)
    physics = replace(scenes[0].physics, precision=precision)
    t_final = float(scenes[0].t_end)
    for i, sc in enumerate(scenes):
        if float(sc.t_end) != t_final:
            raise ValueError(f"member {i} has t_end {sc.t_end} and member 0 {t_final}: "
                             f"members share the end time")
    neighbor = neighbor_settings(run_kw, ensemble_neighbors(physics.dim))
    fixed_dt, chunk_steps, max_steps, dt_min = run_numbers(run_kw)
    multi = jax.process_count() > 1
    mine = _block(m) if multi else range(m)
    if multi and m < jax.process_count():
        raise ValueError(f"{m} members cannot be split over {jax.process_count()} processes")

    bar = None
    callback = None
    if progress and jax.process_index() == 0:
        from tqdm import tqdm

        bar = tqdm(total=t_final, unit="t", desc=f"{scene} x{m}",
                   bar_format="{l_bar}{bar}| t={n:.4g}/{total:.4g} [{elapsed}<{remaining}]")

        def callback(states, alive):
            times = np.asarray(states.time)[: len(mine)][alive[: len(mine)]]
            bar.n = min(float(times.min()) if times.size else t_final, t_final)
            bar.set_postfix(failed=int((~alive[: len(mine)]).sum()), refresh=False)
            bar.refresh()

    try:
        result = run_batch([scenes[i].particles for i in mine],
                           [scenes[i].params for i in mine], physics, t_final,
                           fixed_dt=fixed_dt, chunk_steps=chunk_steps, max_steps=max_steps,
                           dt_min=dt_min, neighbor=neighbor, save_times=save_times,
                           progress=callback, devices=devices)
    finally:
        if bar is not None:
            bar.close()
    stats = result.stats
    run_physics = result.physics
    wall = {"total_s": _time.perf_counter() - t_start} | (timings or {})
    summaries = []
    for k, i in enumerate(mine):
        sc = replace(scenes[i], physics=run_physics)
        s = summarize(sc, result.frames[k], stats, precision)
        s.pop("timings")
        s.pop("neighbors")
        s = {"member": i, "values": values[i]} | s
        fail = result.failures.get(k)
        if fail is None:
            s["status"] = "ok"
        else:
            s.update(status="failed", cause=fail.cause, message=_renumber(fail.message, k, i),
                     failed_step=fail.step, failed_particle=fail.particle)
            s["l1"] = None  # its last good state is not at t_end
        summaries.append(s)
    finals = [f[-1] for f in result.frames]
    if multi:
        summaries = [s for part in _allgather_json(summaries) for s in part]
        finals = _allgather_frames(finals, -(-m // jax.process_count()))
    failures = {s["member"]: MemberFailure(s["member"], s["cause"], s["message"],
                                           s["failed_step"], s["failed_particle"], s["time"])
                for s in summaries if s["status"] == "failed"}
    summary = _ensemble_summary(scene, scenes, values, summaries, stats, precision, sampling,
                                seed, perturb, _vary_list(vary), wall, physics)
    frames = [[_to_physical(f, scenes[0].origin) for f in fr] for fr in result.frames]
    res = EnsembleResult(scenes=scenes, values=values, frames=frames, summaries=summaries,
                         summary=summary, failures=failures, stats=stats)
    if out is not None and jax.process_index() == 0:
        write_ensemble_outputs(res, finals, Path(out))
    return res


def _renumber(message: str, local: int, member: int) -> str:
    return message.replace(f"member {local}:", f"member {member}:", 1)


def _ensemble_summary(scene, scenes, values, summaries, stats, precision, sampling, seed,
                      perturb, varied, wall, physics) -> dict:
    ok = [s for s in summaries if s["status"] == "ok"]
    l1 = {}
    with_l1 = [s["l1"] for s in ok if s.get("l1")]
    if with_l1:
        for k in ("rho", "v", "P", "e"):
            xs = np.array([d[k] for d in with_l1])
            l1[k] = {"min": float(xs.min()), "median": float(np.median(xs)),
                     "max": float(xs.max()), "best_member": int(
                         [s["member"] for s in ok if s.get("l1")][int(np.argmin(xs))])}
    energy = [s["conservation"]["energy"]["relative_change"] for s in ok]
    return {
        "scene": scene,
        "members": len(scenes),
        "ok": len(ok),
        "failed": [{"member": s["member"], "cause": s["cause"], "message": s["message"]}
                   for s in summaries if s["status"] == "failed"],
        "sampling": sampling,
        "seed": int(seed),
        "perturb": float(perturb),
        "vary": [{"key": v.key, "lo": v.lo, "hi": v.hi, "points": v.points,
                  "values": list(v.values) if v.values is not None else None} for v in varied],
        "parameters": {k: v for k, v in scenes[0].values.items()
                       if k not in {key for vals in values for key in vals}},
        "precision": precision,
        "physics": {k: v for k, v in summaries[0]["physics"].items()},
        "n_particles": summaries[0]["n_particles"],
        "processes": jax.process_count(),
        "devices": len(jax.devices()),
        "l1": l1 or None,
        "energy_relative_change_max": float(max(energy)) if energy else None,
        "timings": {"setup_s": stats.setup_s, "compile_s": stats.compile_s,
                    "run_s": stats.run_s} | wall,
        "neighbors": {"capacity": stats.neighbor_capacity,
                      "reallocations": stats.reallocations,
                      "margin_widenings": stats.cutoff_rebuilds,
                      "retried_chunks": stats.retried_chunks,
                      "compiled_chunks": stats.compiled_chunks,
                      "list_builds": stats.list_builds},
        "member_summaries": summaries,
    }


def write_ensemble_outputs(res: EnsembleResult, finals: list[dict], out_dir: Path) -> None:
    """``ensemble.json``, ``members/NNNNN.json`` and ``final.h5`` (member axis)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    first = res.scenes[0]
    keys = sorted({k for v in res.values for k in v})
    per_member = {k: np.array([v.get(k, np.nan) for v in res.values], np.float64)
                  for k in keys}
    per_member["ok"] = np.array([s["status"] == "ok" for s in res.summaries])
    per_member["alpha"] = np.array([float(sc.params.alpha) for sc in res.scenes])
    per_member["beta"] = np.array([float(sc.params.beta) for sc in res.scenes])
    per_member["gamma"] = np.array([float(sc.params.gamma) for sc in res.scenes])
    write_ensemble(out_dir / ENSEMBLE_H5, finals, box=first.physics.box, origin=first.origin,
                   members=per_member, attrs={"scene": first.name})
    members_dir = out_dir / "members"
    members_dir.mkdir(exist_ok=True)
    for s in res.summaries:
        path = members_dir / f"{s['member']:05d}.json"
        path.write_text(json.dumps(s, indent=2, default=float))
    (out_dir / ENSEMBLE_JSON).write_text(json.dumps(res.summary, indent=2, default=float))
