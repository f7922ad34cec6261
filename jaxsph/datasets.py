"""Training data for learned simulators, in LagrangeBench's layout.

``jaxsph dataset SCENE --members M --out DIR`` (and :func:`dataset`) writes::

    DIR/metadata.json
    DIR/train.h5, DIR/valid.h5, DIR/test.h5   one group per trajectory: 00000, 00001, ...
        position       (T, N, dim) float32, in [0, L) on every axis (box frame)
        particle_type  (N,) int32: 0 fluid (no scene here has wall particles)
        and, ignored by LagrangeBench's loader: velocity (T, N, dim), density, pressure,
        internal_energy, smoothing_length (T, N), mass (N,), time (T,), all float32
        except time (float64), and the member's values as attributes.

Member ``i`` is the ensemble member ``i`` of :func:`jaxsph.ensemble_api.member_scenes`: the
scene's seed is ``seed + i`` (where the scene has one), the ``vary`` keys take their sampled
values and ``perturb`` jitters its positions. The first ``train`` members form the train
split, the next ``valid`` the validation split, the rest the test split. Every trajectory
holds ``frames`` frames, saved every ``t_end / (frames - 1)`` in time (the steps land on each
save time).

metadata.json holds what LagrangeBench 0.2.0 reads (``dim``, ``dt``, ``write_every``,
``dx``, ``bounds`` (from 0), ``periodic_boundary_conditions`` (3 entries),
``default_connectivity_radius``, ``num_particles_max``, ``vel_mean``/``vel_std``/
``acc_mean``/``acc_std``) plus ``sequence_length_train``/``_test`` (T - 1),
``num_trajs_train``/``_test`` and our own description of the run. The statistics follow
LagrangeBench's definitions, over the train split's fluid particles: the velocity of a
frame is the displacement to the next frame (periodic minimum image, not divided by dt),
the acceleration the change of that velocity, both from the stored float32 positions; the
mean is the mean over trajectories of each trajectory's mean, the std the root of the mean
over trajectories of each one's mean squared deviation from that mean (a std below 1e-7
reads 1). ``dt`` is the time between saved frames over ``write_every``, the mean number of
steps between frames (rounded).

Generation is deterministic from the seed and resumable: members run in fixed batches
(``batch`` members each, always the same ones), each finished trajectory is written to
``DIR/.parts/NNNNN.h5`` atomically (a temporary file, flushed, then renamed), and the split
files and metadata.json are assembled the same way once every part is there. Killed at any
moment, the same command finds the parts of the finished batches, checks that they were made
with the same settings, and runs only the batches that are missing.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time as _time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from .api import RUN_OPTIONS, _split_options, neighbor_settings, run_numbers
from .batch import ensemble_neighbors, run_batch
from .ensemble_api import member_scenes
from .io.hdf5 import check_finite
from .scenes import SCENES

PARTS = ".parts"
SPLITS = ("train", "valid", "test")
RICH = ("velocity", "density", "pressure", "internal_energy", "smoothing_length")
FORMAT_VERSION = 1


class DatasetError(RuntimeError):
    """A member failed during generation (the finished trajectories are kept)."""


def _atomic_h5(path: Path, write) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with h5py.File(tmp, "w") as f:
        write(f)
        f.flush()
    with open(tmp, "rb+") as fh:
        os.fsync(fh.fileno())
    tmp.replace(path)


def _atomic_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())
    tmp.replace(path)


def box_positions(position: np.ndarray, box, periodic) -> np.ndarray:
    """float32 positions in ``[0, L)``: rounding to float32 can land a periodic particle
    on ``L`` itself, which is the same point as 0."""
    x = np.asarray(position, np.float32).copy()
    for k, L in enumerate(box):
        L32 = np.float32(L)
        if periodic[k]:
            x[..., k] = np.where(x[..., k] >= L32, x[..., k] - L32, x[..., k])
            x[..., k] = np.where(x[..., k] < 0, x[..., k] + L32, x[..., k])
    return x


def displacement(a: np.ndarray, b: np.ndarray, box, periodic) -> np.ndarray:
    """``a - b`` with the minimum image on periodic axes (float32 stays float32)."""
    d = a - b
    for k, L in enumerate(box):
        if periodic[k]:
            L32 = d.dtype.type(L)
            d[..., k] = d[..., k] - L32 * np.round(d[..., k] / L32)
    return d


def statistics(positions: list[np.ndarray], types: list[np.ndarray], box,
               periodic) -> dict:
    """``vel_mean``, ``vel_std``, ``acc_mean``, ``acc_std`` of trajectories ``(T, N, dim)``
    as LagrangeBench defines them (see the module docstring)."""
    vels, accs = [], []
    for pos, typ in zip(positions, types, strict=True):
        fluid = np.asarray(typ) == 0
        p = np.asarray(pos)[:, fluid]
        v = displacement(p[1:].copy(), p[:-1], box, periodic)
        vels.append(v)
        accs.append(v[1:] - v[:-1])

    def mean_std(series):
        means = np.stack([s.reshape(-1, s.shape[-1]).mean(axis=0) for s in series])
        mean = means.mean(axis=0)
        sq = np.stack([((s.reshape(-1, s.shape[-1]) - mean) ** 2).mean(axis=0)
                       for s in series])
        std = np.sqrt(sq.mean(axis=0))
        std = np.where(std < 1e-7, 1.0, std)
        return mean.astype(np.float64).tolist(), std.astype(np.float64).tolist()

    vel_mean, vel_std = mean_std(vels)
    acc_mean, acc_std = mean_std(accs)
    return {"vel_mean": vel_mean, "vel_std": vel_std, "acc_mean": acc_mean,
            "acc_std": acc_std}


def _config_hash(config: dict) -> str:
    return hashlib.sha256(json.dumps(config, sort_keys=True, default=str).encode()).hexdigest()


def dataset(scene: str, *, members: int | None = None, out: str | Path, vary=None,
            sampling: str = "grid", seed: int = 0, perturb: float = 0.05,
            train: int | None = None, valid: int | None = None, test: int | None = None,
            frames: int = 51, t_end: float | None = None, n: int | None = None,
            batch: int = 8, precision: str = "f64", connectivity: float = 1.45,
            progress: bool = False, **overrides: Any) -> dict:
    """Write a LagrangeBench dataset of ``members`` trajectories of a scene to ``out``.

    Args:
        scene, members, vary, sampling, seed, perturb: the members, as in
            :func:`jaxsph.ensemble`: member ``i``'s scene seed (where the scene has one)
            and the random jitter of its positions (``perturb`` spacings, 0.05 by
            default, so that the members differ) are seeded with ``seed + i``.
        train, valid, test: the split sizes (default: 80 / 10 / 10 %, each split at least
            one trajectory).
        frames: frames per trajectory T (>= 26 for LagrangeBench's default evaluation
            window of 6 + 20 frames; its training window is 10).
        t_end: the last frame's time (default: the scene's).
        batch: members per compiled batch (a batch is the unit of resuming).
        connectivity: ``default_connectivity_radius`` in units of the mean spacing ``dx``.
        overrides: scene parameters, physics and run options, as in :func:`jaxsph.run`.

    Returns the metadata written. Raises ValueError on bad input (before anything runs),
    and :class:`DatasetError` when a member fails (its cause named; the finished batches are kept).
    """
    out = Path(out)
    if precision not in ("f64", "f32"):
        raise ValueError(f"precision must be 'f64' or 'f32', got {precision!r}")
    if int(frames) != frames or frames < 3:
        raise ValueError(f"frames must be an integer >= 3, got {frames}")
    if int(batch) != batch or batch < 1:
        raise ValueError(f"batch must be an integer >= 1, got {batch}")
    if not (np.isfinite(connectivity) and connectivity > 0):
        raise ValueError(f"connectivity must be > 0 (in units of dx), got {connectivity}")
    run_kw, overrides = _split_options(dict(overrides))
    if n is not None:
        overrides["n"] = n
    if t_end is not None:
        overrides["t_end"] = t_end
    scenes, values = member_scenes(scene, members, vary, sampling, seed, perturb, **overrides)
    m = len(scenes)
    sizes = _split_sizes(m, train, valid, test)
    first = scenes[0]
    physics = replace(first.physics, precision=precision)
    if physics.dim not in (2, 3):
        raise ValueError(f"LagrangeBench datasets are 2-D or 3-D; scene {scene!r} is "
                         f"{physics.dim}-D here")
    if not varied_members(scenes):
        raise ValueError(f"the {m} members of {scene!r} would be identical: give --vary keys "
                         f"or a --perturb above 0")
    periodic = [tuple(side) == ("periodic", "periodic") for side in physics.boundary]
    if not all(periodic) and any(periodic):
        raise ValueError("LagrangeBench treats a box as periodic on every axis or on none; "
                         f"this scene's boundaries are {physics.boundary}")
    if any("open" in side for side in physics.boundary):
        raise ValueError("an open boundary lets particles leave the box, and LagrangeBench "
                         "needs every position in [0, L): use walls or periodic axes")
    t_final = float(first.t_end)
    save_dt = t_final / (frames - 1)
    run_kw = SCENES[scene].run_defaults | run_kw
    neighbor = neighbor_settings(run_kw, ensemble_neighbors(physics.dim))
    fixed_dt, chunk_steps, _, _ = run_numbers(run_kw)
    config = {"format": FORMAT_VERSION, "scene": scene, "members": m, "values": values,
              "overrides": {k: str(v) for k, v in overrides.items()},
              "run": {k: str(v) for k, v in run_kw.items() if k in RUN_OPTIONS},
              "sampling": sampling, "seed": int(seed), "perturb": float(perturb),
              "splits": sizes, "frames": int(frames), "t_end": t_final, "batch": int(batch),
              "precision": precision, "connectivity": float(connectivity)}
    key = _config_hash(config)
    out.mkdir(parents=True, exist_ok=True)
    meta_path = out / "metadata.json"
    if meta_path.exists():
        meta = json.loads(meta_path.read_text())
        if meta.get("jaxsph", {}).get("config_hash") != key:
            raise ValueError(f"{out} holds a dataset made with other settings than this "
                             f"command's; use another --out directory or remove it")
        if all((out / f"{s}.h5").exists() for s in SPLITS):
            return meta  # already complete
    parts = out / PARTS
    parts.mkdir(exist_ok=True)
    for stale in parts.glob("*.tmp"):
        stale.unlink()  # a write that a kill interrupted
    done = {i for i in range(m) if _part_ok(parts / f"{i:05d}.h5", key)}
    batches = [list(range(b, min(b + batch, m))) for b in range(0, m, batch)]
    todo = [b for b in batches if not all(i in done for i in b)]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=m, initial=m - sum(len(b) for b in todo), unit="traj",
                   desc=f"{scene} dataset")
    box = tuple(float(L) for L in physics.box)
    try:
        for members_b in todo:
            t0 = _time.perf_counter()
            res = run_batch([scenes[i].particles for i in members_b],
                            [scenes[i].params for i in members_b], physics, t_final,
                            fixed_dt=fixed_dt, chunk_steps=chunk_steps, neighbor=neighbor,
                            save_times=[k * save_dt for k in range(1, frames - 1)])
            if res.failures:
                k, fail = next(iter(sorted(res.failures.items())))
                raise DatasetError(f"dataset member {members_b[k]} failed: {fail.message} "
                                   f"({fail.cause}); the {len(done)} trajectories finished "
                                   f"so far are kept in {parts}")
            for k, i in enumerate(members_b):
                fr = res.frames[k]
                if len(fr) != frames:
                    raise DatasetError(f"dataset member {i}: {len(fr)} frames instead of "
                                       f"{frames}")
                _write_part(parts / f"{i:05d}.h5", fr, values[i], key, box, periodic)
                done.add(i)
            if bar is not None:
                bar.update(len(members_b))
                bar.set_postfix(batch_s=f"{_time.perf_counter() - t0:.1f}", refresh=True)
    finally:
        if bar is not None:
            bar.close()
    meta = _assemble(out, parts, m, sizes, key, config, box, periodic, physics, scenes,
                     save_dt, connectivity)
    shutil.rmtree(parts)
    return meta


def varied_members(scenes) -> bool:
    """Whether the members' initial states or parameters differ at all."""
    if len(scenes) == 1:
        return True
    a = scenes[0]
    for b in scenes[1:]:
        if not (np.array_equal(np.asarray(a.particles.position), np.asarray(b.particles.position))
                and np.array_equal(np.asarray(a.particles.velocity),
                                   np.asarray(b.particles.velocity))
                and np.array_equal(np.asarray(a.particles.internal_energy),
                                   np.asarray(b.particles.internal_energy))
                and float(a.params.alpha) == float(b.params.alpha)
                and float(a.params.beta) == float(b.params.beta)
                and float(a.params.gamma) == float(b.params.gamma)):
            return True
    return False


def _split_sizes(m: int, train, valid, test) -> dict:
    if m < 3 and (train is None or valid is None or test is None):
        raise ValueError(f"a dataset needs at least 3 members (one per split), got {m}")
    if valid is None:
        valid = max(1, round(0.1 * m)) if train is None or test is None else m - train - test
    if test is None:
        test = max(1, round(0.1 * m)) if train is None else m - train - valid
    if train is None:
        train = m - valid - test
    sizes = {"train": int(train), "valid": int(valid), "test": int(test)}
    if any(v < 1 for v in sizes.values()) or sum(sizes.values()) != m:
        raise ValueError(f"the split sizes {sizes} must each be >= 1 and add up to the "
                         f"{m} members")
    return sizes


def _part_ok(path: Path, key: str) -> bool:
    if not path.exists():
        return False
    try:
        with h5py.File(path, "r") as f:
            if f.attrs.get("config_hash") != key:
                raise ValueError(f"{path} was made with other settings than this command's; "
                                 f"use another --out directory or remove it")
            return bool(f.attrs.get("complete", False))
    except OSError:
        return False  # unreadable: made again


def _write_part(path: Path, frames: list[dict], values: dict, key: str, box, periodic):
    for fr in frames:
        check_finite(fr, path)

    def write(f):
        pos = np.stack([fr["position"] for fr in frames])
        f.create_dataset("position", data=box_positions(pos, box, periodic))
        f.create_dataset("particle_type", data=np.zeros(pos.shape[1], np.int32))
        for name in RICH:
            f.create_dataset(name, data=np.stack([fr[name] for fr in frames]).astype(
                np.float32))
        f.create_dataset("mass", data=np.asarray(frames[0]["mass"], np.float32))
        f.create_dataset("time", data=np.array([fr["time"] for fr in frames], np.float64))
        f.create_dataset("step", data=np.array([fr["step"] for fr in frames], np.int64))
        for k, v in values.items():
            f.attrs[f"value_{k}"] = v
        f.attrs["config_hash"] = key
        f.attrs["complete"] = True

    _atomic_h5(path, write)


def _assemble(out: Path, parts: Path, m: int, sizes: dict, key: str, config: dict, box,
              periodic, physics, scenes, save_dt: float, connectivity: float) -> dict:
    order = {}
    start = 0
    for split in SPLITS:
        order[split] = list(range(start, start + sizes[split]))
        start += sizes[split]
    train_pos, train_types, steps = [], [], []
    for i in order["train"]:
        with h5py.File(parts / f"{i:05d}.h5", "r") as f:
            train_pos.append(f["position"][...])
            train_types.append(f["particle_type"][...])
    for i in range(m):
        with h5py.File(parts / f"{i:05d}.h5", "r") as f:
            st = f["step"][...]
            steps.append(np.diff(st))
    for split in SPLITS:
        def write(f, members=order[split]):
            for j, i in enumerate(members):
                with h5py.File(parts / f"{i:05d}.h5", "r") as src:
                    src.copy(src, f, name=f"{j:05d}")
                    g = f[f"{j:05d}"]
                    g.attrs["member"] = i
                    for a in ("config_hash", "complete"):
                        del g.attrs[a]

        _atomic_h5(out / f"{split}.h5", write)
    n_particles = int(train_pos[0].shape[1])
    volume = float(np.prod(box))
    dx = (volume / n_particles) ** (1.0 / physics.dim)
    write_every = max(1, int(round(float(np.mean(np.concatenate(steps))))))
    pbc = list(periodic) + [all(periodic)] * (3 - len(periodic))  # as LagrangeBench's own
    frames = int(train_pos[0].shape[0])
    meta = {
        "case": scenes[0].name,
        "solver": "jaxsph",
        "dim": physics.dim,
        "dt": save_dt / write_every,
        "write_every": write_every,
        "dx": dx,
        "bounds": [[0.0, float(L)] for L in box],
        "periodic_boundary_conditions": [bool(p) for p in pbc],
        "default_connectivity_radius": float(f"{connectivity * dx:.2g}"),
        "num_particles_max": n_particles,
        "sequence_length_train": frames - 1,
        "sequence_length_test": frames - 1,
        "num_trajs_train": sizes["train"],
        "num_trajs_test": sizes["test"],
        "num_trajs_valid": sizes["valid"],
        "t_end": config["t_end"],
        "frame_dt": save_dt,
    } | statistics(train_pos, train_types, box, periodic) | {
        "jaxsph": {"config_hash": key, "config": config,
                   "physics": asdict(physics),
                   "statistics_from": "train split, fluid particles, float32 positions"}}
    _atomic_text(out / "metadata.json", json.dumps(meta, indent=2, default=str))
    return meta
