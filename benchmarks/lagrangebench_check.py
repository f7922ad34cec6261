#!/usr/bin/env python3
"""Check a dataset in the LagrangeBench 0.2.0 layout with LagrangeBench itself.

LagrangeBench 0.2.0 pins jax/jaxlib 0.4.29 and torch, which clash with this
project's own environment, so the check runs in a separate virtual environment
that this script builds on first use (``--venv``, default
``~/.cache/jaxsph/lagrangebench-venv``).  The host side uses only the standard
library; everything that needs numpy/h5py/jax runs inside that venv (this same
file is executed there with a hidden ``--_inner-*`` flag).

Usage::

    # check a dataset directory (train.h5, valid.h5, test.h5, metadata.json)
    python benchmarks/lagrangebench_check.py --data DIR

    # write the small synthetic dataset (2-D random walk, periodic unit box)
    python benchmarks/lagrangebench_check.py --make-synthetic DIR

    # self-test: synthetic dataset must pass, one with wrong statistics must fail
    python benchmarks/lagrangebench_check.py --self-test

The last line printed is a JSON object with the results; the exit status is 0
only if every check passed.  See benchmarks/LAGRANGEBENCH_NOTES.md for the
format facts the checks are based on.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time

LB_VERSION = "0.2.0"
DEFAULT_VENV = "~/.cache/jaxsph/lagrangebench-venv"
RESULT_MARK = "LB_CHECK_RESULT "

# Installed with --no-deps (both declare Requires-Python <=3.11, which pip reads as
# excluding 3.11.x patch releases, and both require pyvista, which the check does
# not need: LagrangeBench imports it lazily, only to write VTK files).
NO_DEPS_PINS = [f"lagrangebench=={LB_VERSION}", "jax-sph==0.0.3"]

# LagrangeBench 0.2.0 dependencies. Exact pins from its pyproject/poetry constraints
# where it has them (jax, jaxlib, e3nn-jax, optax, jraph); the rest are mid-2024
# releases satisfying its lower bounds and compatible with jax 0.4.29 / numpy 1.x.
# (The 0.2.0 poetry.lock itself was not available to read; see the notes.)
PINS = [
    "jax[cpu]==0.4.29",
    "jaxlib==0.4.29",
    "numpy==1.26.4",
    "scipy==1.13.1",
    "ml-dtypes==0.4.0",
    "opt-einsum==3.3.0",
    "dm-haiku==0.0.12",
    "jmp==0.0.4",
    "jraph==0.0.6.dev0",
    "optax==0.1.7",
    "chex==0.1.86",
    "e3nn-jax==0.20.3",
    "ott-jax==0.4.6",
    "jaxopt==0.8.3",
    "lineax==0.0.5",
    "equinox==0.11.4",
    "jaxtyping==0.2.28",
    "matscipy==1.0.0",
    "pandas==2.2.2",
    "absl-py==2.1.0",
    "omegaconf==2.3.0",
    "PyYAML==6.0.1",
    "h5py==3.11.0",
    "cloudpickle==3.0.0",
    "wget==3.2",
    "wandb==0.17.4",
]
TORCH_PIN = "2.3.1"  # lock: torch==2.3.1+cpu from the PyTorch CPU index
TORCH_PURE_DEPS = ["filelock", "typing-extensions", "sympy", "networkx", "jinja2", "fsspec"]
TORCH_TEST = (
    "import torch, numpy as np; from torch.utils.data import DataLoader; "
    "torch.manual_seed(0); torch.Generator().manual_seed(0); "
    "list(DataLoader([np.zeros(2)] * 2, batch_size=1)); print(torch.__version__)"
)


def log(msg: str) -> None:
    print(f"[lb-check] {msg}", flush=True)


# ----------------------------------------------------------------------------------
# host side: venv
# ----------------------------------------------------------------------------------


def _base_python() -> str:
    """A Python 3.9-3.11 interpreter (LagrangeBench 0.2.0 supports only these)."""
    if (3, 9) <= sys.version_info[:2] <= (3, 11):
        return sys.executable
    for name in ("python3.11", "python3.10", "python3.9"):
        path = shutil.which(name)
        if path:
            return path
    raise SystemExit("need a Python 3.9-3.11 interpreter (python3.11) to build the venv")


def _venv_python(venv: str) -> str:
    return os.path.join(venv, "bin", "python")


def _pip_env() -> dict:
    env = dict(os.environ)
    env["PIP_DISABLE_PIP_VERSION_CHECK"] = "1"
    env.setdefault("PIP_NO_INPUT", "1")
    return env


def _run_quiet(cmd: list[str], what: str, check: bool = True) -> subprocess.CompletedProcess:
    t0 = time.time()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=_pip_env())
    dt = time.time() - t0
    if proc.returncode != 0 and check:
        out = "\n".join(
            ln
            for ln in (proc.stdout + proc.stderr).splitlines()
            if "is ignored: it is neither a file nor a directory" not in ln
        )
        print(out[-4000:], file=sys.stderr)
        raise SystemExit(f"failed ({proc.returncode}) after {dt:.0f}s: {what}")
    return proc


def _pip(venv: str, args: list[str], what: str, check: bool = True):
    log(f"pip install {what}")
    cmd = [_venv_python(venv), "-m", "pip", "install", "-q", *args]
    return _run_quiet(cmd, what, check=check)


def _torch_works(venv: str) -> str | None:
    proc = subprocess.run([_venv_python(venv), "-c", TORCH_TEST], capture_output=True, text=True)
    return proc.stdout.strip().splitlines()[-1] if proc.returncode == 0 else None


def _cpu_torch_versions(venv: str) -> list[str]:
    """Versions of torch with a '+cpu' local label that the configured index offers."""
    proc = subprocess.run(
        [_venv_python(venv), "-m", "pip", "index", "versions", "torch"],
        capture_output=True,
        text=True,
        env=_pip_env(),
    )
    m = re.search(r"Available versions:\s*(.*)", proc.stdout)
    if not m:
        return []
    return [v.strip() for v in m.group(1).split(",") if v.strip().endswith("+cpu")]


def _install_torch(venv: str, user_spec: str | None, allow_cuda: bool) -> str:
    """Try torch candidates in order; keep the first one whose import works."""
    candidates: list[tuple[str, bool]] = []  # (requirement, with_deps)
    if user_spec:
        candidates.append((user_spec, True))
    candidates.append((f"torch=={TORCH_PIN}+cpu", True))  # the lock's pin
    candidates += [(f"torch=={v}", True) for v in _cpu_torch_versions(venv)[:1]]
    candidates.append((f"torch=={TORCH_PIN}", False))  # PyPI build; needs CUDA libs
    if allow_cuda:
        candidates.append((f"torch=={TORCH_PIN}", True))  # + nvidia-* wheels (~3 GB)
    for req, with_deps in candidates:
        args = [req] if with_deps else ["--no-deps", req]
        proc = _pip(venv, args, f"{req}{'' if with_deps else ' (--no-deps)'}", check=False)
        if proc.returncode != 0:
            log(f"  {req}: not installable here")
            continue
        if not with_deps:
            _pip(venv, TORCH_PURE_DEPS, "torch's pure-Python dependencies")
        version = _torch_works(venv)
        if version:
            log(f"  using torch {version}")
            return version
        log(f"  {req}: installed but 'import torch' fails; uninstalling")
        _run_quiet(
            [_venv_python(venv), "-m", "pip", "uninstall", "-q", "-y", "torch"],
            "uninstall torch",
            check=False,
        )
    raise SystemExit("no torch build that imports could be installed (try --torch SPEC)")


def ensure_venv(venv: str, rebuild: bool, torch_spec: str | None, allow_cuda: bool) -> dict:
    venv = os.path.abspath(os.path.expanduser(venv))
    marker = os.path.join(venv, ".jaxsph-lagrangebench.json")
    key = hashlib.sha256(
        json.dumps([NO_DEPS_PINS, PINS, TORCH_PIN, torch_spec]).encode()
    ).hexdigest()[:16]
    if not rebuild and os.path.isfile(marker):
        with open(marker) as f:
            info = json.load(f)
        if info.get("key") == key and os.path.exists(_venv_python(venv)):
            log(f"venv ready: {venv} (torch {info.get('torch')})")
            return {**info, "built": False, "build_s": 0.0}
    if os.path.exists(venv):
        if not os.path.isfile(os.path.join(venv, "pyvenv.cfg")):
            raise SystemExit(f"{venv} exists and is not a venv; refusing to replace it")
        log(f"removing old venv {venv}")
        shutil.rmtree(venv)
    t0 = time.time()
    base = _base_python()
    log(f"creating venv {venv} with {base}")
    os.makedirs(os.path.dirname(venv), exist_ok=True)
    _run_quiet([base, "-m", "venv", venv], "python -m venv")
    _pip(venv, ["--no-deps", "--ignore-requires-python", *NO_DEPS_PINS], " ".join(NO_DEPS_PINS))
    _pip(venv, PINS, f"{len(PINS)} pinned dependencies (jax 0.4.29, haiku, optax, ...)")
    torch_version = _install_torch(venv, torch_spec, allow_cuda)
    freeze = _run_quiet([_venv_python(venv), "-m", "pip", "freeze"], "pip freeze").stdout
    with open(os.path.join(venv, "lagrangebench-freeze.txt"), "w") as f:
        f.write(freeze)
    info = {"key": key, "torch": torch_version, "venv": venv}
    with open(marker, "w") as f:
        json.dump(info, f)
    build_s = time.time() - t0
    log(f"venv built in {build_s:.0f}s ({venv}/lagrangebench-freeze.txt lists versions)")
    return {**info, "built": True, "build_s": round(build_s, 1)}


def run_inner(venv: str, flag: str, payload: dict) -> tuple[int, dict | None]:
    """Run this file inside the venv; stream its output; return (rc, result)."""
    env = dict(os.environ)
    env.setdefault("JAX_PLATFORMS", "cpu")
    env["PYTHONUNBUFFERED"] = "1"
    cmd = [
        _venv_python(os.path.expanduser(venv)),
        os.path.abspath(__file__),
        flag,
        json.dumps(payload),
    ]
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env
    )
    result = None
    assert proc.stdout is not None
    for line in proc.stdout:
        if line.startswith(RESULT_MARK):
            result = json.loads(line[len(RESULT_MARK) :])
        else:
            sys.stdout.write(line)
    rc = proc.wait()
    return rc, result


# ----------------------------------------------------------------------------------
# inner side (runs in the venv): shared helpers
# ----------------------------------------------------------------------------------


def _wrap_displacement(box, periodic: bool):
    """jax_md displacement (space.periodic / space.free) in numpy, float64."""
    import numpy as np

    box = np.asarray(box, dtype=np.float64)

    def disp(a, b):
        d = np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)
        if periodic:
            d = np.mod(d + 0.5 * box, box) - 0.5 * box
        return d

    return disp


def lb_statistics(dataset_dir: str, splits, box, periodic: bool) -> dict:
    """Velocity/acceleration statistics exactly as LagrangeBench defines them.

    Mirrors compute_statistics_h5 in lagrangebench's data_gen/lagrangebench_data/
    gen_dataset.py: fluid particles only (particle_type == 0); velocity = per-frame
    (periodic) displacement r[t+1]-r[t], NOT divided by dt; acceleration =
    vel[t+1]-vel[t]; mean = average over trajectories of per-trajectory means over
    (time, particles); std = sqrt(average over trajectories of per-trajectory
    mean squared deviation from that global mean); std < 1e-7 is replaced by 1.
    LagrangeBench runs it over train, valid and test together.
    """
    import h5py
    import numpy as np

    disp = _wrap_displacement(box, periodic)

    def trajs():
        for split in splits:
            with h5py.File(os.path.join(dataset_dir, f"{split}.h5"), "r") as hf:
                for _, g in hf.items():
                    tag = g["particle_type"][:]
                    r = g["position"][:][:, tag == 0]
                    vel = disp(r[1:], r[:-1])
                    yield vel, vel[1:] - vel[:-1]

    vm, am = [], []
    for vel, acc in trajs():
        vm.append(vel.mean((0, 1)))
        am.append(acc.mean((0, 1)))
    vel_mean, acc_mean = np.stack(vm).mean(0), np.stack(am).mean(0)
    vs, as_ = [], []
    for vel, acc in trajs():
        vs.append(np.square(vel - vel_mean).mean((0, 1)))
        as_.append(np.square(acc - acc_mean).mean((0, 1)))
    vel_std, acc_std = np.stack(vs).mean(0) ** 0.5, np.stack(as_).mean(0) ** 0.5
    vel_std = np.where(vel_std < 1e-7, 1.0, vel_std)
    acc_std = np.where(acc_std < 1e-7, 1.0, acc_std)
    return {
        "vel_mean": vel_mean.tolist(),
        "vel_std": vel_std.tolist(),
        "acc_mean": acc_mean.tolist(),
        "acc_std": acc_std.tolist(),
    }


def _connectivity_radius(dx: float) -> float:
    """default_connectivity_radius as gen_dataset.py sets it: 1.45*dx, 2 digits."""
    import numpy as np

    x = np.format_float_positional(1.45 * dx, precision=2, unique=False, fractional=False, trim="k")
    return float(x)


def inner_make_synthetic(opts: dict) -> dict:
    """Small 2-D random-walk dataset in the periodic box [0,1)^2, LB layout."""
    import h5py
    import numpy as np

    out = opts["dir"]
    T, N = int(opts.get("frames", 30)), int(opts.get("particles", 100))
    n_split = {"train": 4, "valid": 2, "test": 2}
    dim, L = 2, 1.0
    dx = L / np.sqrt(N)
    dt, write_every = 0.01, 1
    rng = np.random.default_rng(int(opts.get("seed", 0)))
    os.makedirs(out, exist_ok=True)
    side = int(np.ceil(np.sqrt(N)))
    grid = (
        np.stack(np.meshgrid(np.arange(side), np.arange(side), indexing="ij"), -1).reshape(-1, dim)[
            :N
        ]
        + 0.5
    ) * (L / side)
    for split, n in n_split.items():
        with h5py.File(os.path.join(out, f"{split}.h5"), "w") as hf:
            for j in range(n):
                r = np.mod(grid + rng.normal(0.0, 0.1 * dx, (N, dim)), L)
                v = rng.normal(0.0, 2e-3, (N, dim))
                pos = np.empty((T, N, dim))
                for t in range(T):
                    pos[t] = r
                    v = v + rng.normal(0.0, 2e-4, (N, dim))
                    r = np.mod(r + v, L)
                pos32 = pos.astype(np.float32)
                pos32[pos32 >= L] -= np.float32(L)  # float32 rounding can give exactly L
                g = hf.create_group(str(j).zfill(5))
                g.create_dataset("particle_type", data=np.zeros(N, dtype=np.int32))
                g.create_dataset("position", data=pos32, dtype=np.float32, compression="gzip")
    meta = {
        "case": "SYNTHETIC_RANDOM_WALK",
        "solver": "none",
        "density_evolution": False,
        "dim": dim,
        "dx": float(dx),
        "dt": dt,
        "t_end": dt * write_every * (T - 1),
        "viscosity": 0.0,
        "p_bg_factor": 0.0,
        "g_ext_magnitude": 0.0,
        "artificial_alpha": 0.0,
        "free_slip": False,
        "write_every": write_every,
        "is_bc_trick": False,
        "sequence_length_train": T - 1,
        "num_trajs_train": n_split["train"],
        "sequence_length_test": T - 1,
        "num_trajs_test": n_split["test"],
        "num_particles_max": N,
        "periodic_boundary_conditions": [True] * dim,
        "bounds": [[0.0, L]] * dim,
        "default_connectivity_radius": _connectivity_radius(dx),
    }
    meta.update(lb_statistics(out, ["train", "valid", "test"], [L] * dim, True))
    with open(os.path.join(out, "metadata.json"), "w") as f:
        json.dump(meta, f)
    print(
        f"wrote synthetic dataset to {out}: {n_split} trajectories of "
        f"(T={T}, N={N}, dim={dim}) float32",
        flush=True,
    )
    return {"ok": True, "dir": out, "metadata": meta}


# ----------------------------------------------------------------------------------
# inner side: the check
# ----------------------------------------------------------------------------------

REQUIRED_KEYS = {
    # key: what LagrangeBench 0.2.0 reads it for
    "bounds": "box = bounds[:,1]-bounds[:,0] (runner.py); 'bound' features if not PBC",
    "periodic_boundary_conditions": "any() -> periodic displacement/shift; features",
    "default_connectivity_radius": "neighbour-list cutoff; feature normalisation",
    "num_particles_max": "neighbour list; padding for the matscipy backend",
    "dim": "GNS output size; e_kin metric",
    "dt": "e_kin metric (dt*write_every); EGNN",
    "write_every": "e_kin metric (dt*write_every); EGNN",
    "dx": "e_kin metric (dx**dim)",
    "vel_mean": "input normalisation",
    "vel_std": "input normalisation",
    "acc_mean": "target normalisation",
    "acc_std": "target normalisation",
}
INFO_KEYS = ["sequence_length_train", "sequence_length_test", "num_trajs_train", "num_trajs_test"]


def inner_check(opts: dict) -> dict:
    import contextlib
    import io
    import warnings

    import h5py
    import numpy as np

    res: dict = {"ok": False, "failures": [], "warnings": [], "timings": {}}
    fails, warns = res["failures"], res["warnings"]
    data = os.path.abspath(opts["data"])
    res["data"] = data
    t_start = time.time()

    def finish():
        res["ok"] = not fails
        res["timings"]["total_s"] = round(time.time() - t_start, 1)
        return res

    # ---- metadata ---------------------------------------------------------------
    for fn in ["metadata.json", "train.h5", "valid.h5", "test.h5"]:
        if not os.path.isfile(os.path.join(data, fn)):
            fails.append(f"missing {fn}")
    if fails:
        return finish()
    with open(os.path.join(data, "metadata.json")) as f:
        meta = json.load(f)
    for k in REQUIRED_KEYS:
        if k not in meta:
            fails.append(f"metadata.json lacks '{k}' ({REQUIRED_KEYS[k]})")
    for k in INFO_KEYS:
        if k not in meta:
            warns.append(f"metadata.json lacks '{k}' (written by LB's generator, unread)")
    if fails:
        return finish()
    dim = meta["dim"]
    bounds = np.asarray(meta["bounds"], dtype=np.float64)
    pbc = list(meta["periodic_boundary_conditions"])
    periodic = bool(np.any(pbc))  # LB: PBC in all directions or none (case.py)
    if not isinstance(dim, int) or bounds.shape != (dim, 2):
        fails.append(f"bounds must be a [[lo, hi]] * dim list, got shape {bounds.shape}")
        return finish()
    if not all(isinstance(b, bool) for b in pbc):
        fails.append(f"periodic_boundary_conditions must be bools, got {pbc}")
    if periodic and not all(pbc):
        warns.append(f"mixed PBC {pbc}: LagrangeBench treats every direction as periodic")
    if not np.all(bounds[:, 0] == 0.0):
        fails.append(
            f"bounds must start at 0 (jax_md cell list/periodic shift use [0, L)): "
            f"{bounds.tolist()}"
        )
    if not np.all(bounds[:, 1] > bounds[:, 0]):
        fails.append(f"bounds upper <= lower: {bounds.tolist()}")
    box = bounds[:, 1] - bounds[:, 0]
    for k in ["vel_mean", "vel_std", "acc_mean", "acc_std"]:
        v = np.asarray(meta[k], dtype=np.float64)
        if v.shape != (dim,) or not np.all(np.isfinite(v)):
            fails.append(f"{k} must be {dim} finite numbers, got {meta[k]}")
        elif k.endswith("std") and not np.all(v > 0):
            fails.append(f"{k} must be > 0, got {meta[k]}")
    r_cut = meta["default_connectivity_radius"]
    if not (isinstance(r_cut, (int, float)) and r_cut > 0):
        fails.append(f"default_connectivity_radius must be > 0, got {r_cut}")
    for k in ["dt", "dx"]:
        if not (isinstance(meta[k], (int, float)) and meta[k] > 0):
            fails.append(f"{k} must be a positive number, got {meta[k]}")
    for k in ["write_every", "num_particles_max"]:
        if not (isinstance(meta[k], int) and meta[k] > 0):
            fails.append(f"{k} must be a positive int, got {meta[k]}")
    if fails:
        return finish()
    if r_cut > 0 and np.all(box / r_cut < 3):
        warns.append("box < 3*cutoff: jax_md falls back to an O(N^2) neighbour list")

    # ---- raw h5 layout ----------------------------------------------------------
    t0 = time.time()
    shapes: dict = {}
    for split in ["train", "valid", "test"]:
        with h5py.File(os.path.join(data, f"{split}.h5"), "r") as hf:
            keys = list(hf.keys())
            info = {"n_trajs": len(keys), "keys": keys[:3] + (["..."] if len(keys) > 3 else [])}
            shapes[split] = info
            if "00000" not in keys:
                fails.append(f"{split}.h5: no group '00000' (LB reads f['00000/position'])")
                continue
            Ts, Ns = set(), set()
            lo, hi = np.full(dim, np.inf), np.full(dim, -np.inf)
            for key in keys:
                g = hf[key]
                if not isinstance(g, h5py.Group) or "position" not in g or "particle_type" not in g:
                    fails.append(f"{split}.h5/{key}: needs datasets position, particle_type")
                    continue
                p, pt = g["position"], g["particle_type"]
                if p.ndim != 3 or p.shape[2] != dim:
                    fails.append(f"{split}.h5/{key}/position shape {p.shape} != (T, N, {dim})")
                    continue
                if p.dtype != np.float32:
                    warns.append(f"{split}.h5/{key}/position is {p.dtype} (LB writes float32)")
                if pt.shape != (p.shape[1],) or pt.dtype.kind not in "iu":
                    fails.append(
                        f"{split}.h5/{key}/particle_type {pt.shape} {pt.dtype}: "
                        f"must be integer (N,) = ({p.shape[1]},)"
                    )
                    continue
                tags = pt[:]
                if tags.min() < 0 or tags.max() > 8:
                    fails.append(f"{split}.h5/{key}: particle_type outside 0..8 (NodeType)")
                if not np.any(tags == 0):
                    warns.append(f"{split}.h5/{key}: no fluid (type 0) particles")
                Ts.add(p.shape[0])
                Ns.add(p.shape[1])
                step = max(1, 2_000_000 // max(1, p.shape[1] * dim))
                for t in range(0, p.shape[0], step):
                    chunk = p[t : t + step]
                    if not np.all(np.isfinite(chunk)):
                        fails.append(f"{split}.h5/{key}: non-finite positions")
                        break
                    lo = np.minimum(lo, chunk.min((0, 1)))
                    hi = np.maximum(hi, chunk.max((0, 1)))
            info.update(T=sorted(Ts), N=sorted(Ns), pos_min=lo.tolist(), pos_max=hi.tolist())
            if len(Ts) > 1:
                fails.append(
                    f"{split}.h5: trajectories differ in length {sorted(Ts)} "
                    "(LB takes T from '00000' for all)"
                )
            if len(Ns) > 1:
                warns.append(f"{split}.h5: particle counts differ {sorted(Ns)}")
            if Ns and max(Ns) > meta["num_particles_max"]:
                fails.append(f"{split}.h5: N={max(Ns)} > num_particles_max")
            if np.any(lo < bounds[:, 0]):
                fails.append(f"{split}.h5: positions below lower bounds: min {lo.tolist()}")
            above = hi >= bounds[:, 1] if periodic else hi > bounds[:, 1]
            if np.any(above):
                fails.append(
                    f"{split}.h5: positions {'>=' if periodic else '>'} upper "
                    f"bounds: max {hi.tolist()} vs {bounds[:, 1].tolist()}"
                )
    res["shapes"] = shapes
    res["timings"]["layout_s"] = round(time.time() - t0, 1)
    for k, split in [("sequence_length_train", "train"), ("sequence_length_test", "test")]:
        Ts = shapes.get(split, {}).get("T", [])
        if k in meta and Ts and meta[k] != Ts[0] - 1:
            warns.append(f"{k}={meta[k]} but T={Ts[0]} frames (LB's generator writes T-1)")
    for k, split in [("num_trajs_train", "train"), ("num_trajs_test", "test")]:
        if k in meta and meta[k] != shapes.get(split, {}).get("n_trajs"):
            warns.append(
                f"{k}={meta[k]} but {split}.h5 has "
                f"{shapes.get(split, {}).get('n_trajs')} trajectories"
            )
    if fails:
        return finish()

    # ---- statistics -------------------------------------------------------------
    t0 = time.time()
    rtol = float(opts.get("stats_rtol", 1e-3))
    refs = {
        "lagrangebench(train+valid+test)": lb_statistics(
            data, ["train", "valid", "test"], box, periodic
        ),
        "train_only": lb_statistics(data, ["train"], box, periodic),
    }
    wanted = {
        "lb": ["lagrangebench(train+valid+test)"],
        "train": ["train_only"],
        "any": list(refs),
    }[opts.get("stats_def", "any")]
    stats_res = {
        "file": {k: meta[k] for k in ["vel_mean", "vel_std", "acc_mean", "acc_std"]},
        "recomputed": refs,
        "rtol": rtol,
        "matches": [],
    }
    for name in wanted:
        ref = refs[name]
        ok = True
        for q in ["vel", "acc"]:
            std_r = np.asarray(ref[f"{q}_std"])
            d_std = np.abs(np.asarray(meta[f"{q}_std"]) - std_r)
            d_mean = np.abs(np.asarray(meta[f"{q}_mean"]) - np.asarray(ref[f"{q}_mean"]))
            ok &= bool(np.all(d_std <= rtol * std_r) and np.all(d_mean <= rtol * std_r))
        if ok:
            stats_res["matches"].append(name)
    res["stats"] = stats_res
    res["timings"]["stats_s"] = round(time.time() - t0, 1)
    if not stats_res["matches"]:
        fails.append(
            "metadata statistics match neither definition "
            f"{wanted} within rtol={rtol}: file={stats_res['file']} "
            f"recomputed={ {n: refs[n] for n in wanted} }"
        )
    if opts.get("stats_only"):
        return finish()

    # ---- LagrangeBench itself ---------------------------------------------------
    import jax

    if opts.get("dtype", "float64") == "float64":
        jax.config.update("jax_enable_x64", True)  # as runner.py does for dtype=float64
    # harmless int64->int32 scatter notice from jax_md's cell list under x64
    warnings.filterwarnings("ignore", message="scatter inputs have incompatible types")
    import haiku as hk
    import jmp
    import lagrangebench
    from lagrangebench import GNS, H5Dataset, Trainer, case_builder, infer
    from lagrangebench.evaluate import averaged_metrics
    from lagrangebench.utils import NodeType

    res["versions"] = {"lagrangebench": lagrangebench.__version__, "jax": jax.__version__}
    try:
        import torch

        res["versions"]["torch"] = torch.__version__
    except Exception:  # pragma: no cover
        pass

    isl = int(opts.get("input_seq_length", 6))
    pf_max = int(opts.get("pushforward_unroll", 3))
    n_roll = int(opts.get("n_rollout_steps", 20))
    t0 = time.time()
    with warnings.catch_warnings(record=True) as wlist:
        warnings.simplefilter("always")
        try:
            ds = {
                "train": H5Dataset("train", data, input_seq_length=isl, extra_seq_length=pf_max),
                "valid": H5Dataset("valid", data, input_seq_length=isl, extra_seq_length=n_roll),
                "test": H5Dataset("test", data, input_seq_length=isl, extra_seq_length=n_roll),
            }
        except (AssertionError, FileNotFoundError, KeyError) as e:
            fails.append(f"lagrangebench.H5Dataset rejected the data: {type(e).__name__}: {e}")
            return finish()
    for msg in dict.fromkeys(str(w.message) for w in wlist):
        warns.append(f"H5Dataset: {msg}")
    lb_shapes = {}
    for split, d in ds.items():
        pos, pt = d[0]
        lb_shapes[split] = {
            "num_samples": len(d),
            "sample_position": list(pos.shape),
            "sample_particle_type": list(pt.shape),
            "sequence_length": d.sequence_length,
            "subseq_length": d.subseq_length,
            "name": d.name,
        }
        print(
            f"H5Dataset {split}: {len(d)} samples, position {pos.shape} "
            f"(N, frames, dim) {pos.dtype}, particle_type {pt.shape} {pt.dtype}",
            flush=True,
        )
    res["lagrangebench_datasets"] = lb_shapes
    if ds["train"].external_force_fn is not None:
        res["external_force"] = "force.py loaded"

    dtype = opts.get("dtype", "float64")
    case = case_builder(
        box=box,
        metadata=ds["train"].metadata,
        input_seq_length=isl,
        cfg_neighbors={"backend": "jaxmd_vmap", "multiplier": 1.25},
        cfg_model={"isotropic_norm": False, "magnitude_features": False},
        noise_std=float(opts.get("noise_std", 3e-4)),
        external_force_fn=ds["train"].external_force_fn,
        dtype=dtype,
    )
    res["normalization_stats"] = jax.tree_util.tree_map(
        lambda x: np.asarray(x).tolist(), case.normalization_stats
    )

    # neighbour list of LagrangeBench vs brute force on the first training window
    pos, pt = ds["train"][0]
    key, features, target, nbrs = case.allocate(jax.random.PRNGKey(0), (pos, pt))
    N = pos.shape[0]
    n_edges = int((np.asarray(nbrs.idx[0]) < N).sum())
    nb = {"edges_lagrangebench": n_edges, "overflow": bool(nbrs.did_buffer_overflow)}
    if N <= 20000:
        disp = _wrap_displacement(box, periodic)
        x = np.asarray(pos[:, isl - 1], dtype=np.float64)
        count = 0
        for i in range(0, N, 512):
            d = disp(x[i : i + 512, None, :], x[None, :, :])
            count += int((np.sum(d * d, -1) < r_cut**2).sum())
        nb["edges_bruteforce"] = count
        if abs(count - n_edges) > max(2, 1e-3 * count):
            fails.append(
                f"neighbour list has {n_edges} edges, brute force {count}: "
                "positions outside the box or wrong bounds/PBC"
            )
    nb["mean_neighbours"] = round(n_edges / N, 2)
    res["neighbours"] = nb
    print(
        f"case_builder: neighbours {nb}; features "
        f"{ {k: list(v.shape) for k, v in features.items()} }; targets "
        f"{ {k: list(v.shape) for k, v in target.items()} }",
        flush=True,
    )
    if nb["mean_neighbours"] < 2:
        warns.append("fewer than 2 neighbours per particle: connectivity radius too small?")
    res["timings"]["datasets_case_s"] = round(time.time() - t0, 1)
    if opts.get("no_train"):
        return finish()

    # ---- a few GNS training steps with lagrangebench.Trainer ---------------------
    t0 = time.time()
    steps = int(opts.get("steps", 5))

    def model_fn(x):
        return GNS(
            particle_dimension=dim,
            latent_size=int(opts.get("latent", 16)),
            blocks_per_step=2,
            num_mp_steps=int(opts.get("mp_steps", 2)),
            particle_type_embedding_size=16,
            num_particle_types=NodeType.SIZE,
        )(x)

    model = hk.without_apply_rng(hk.transform_with_state(model_fn))
    hk.mixed_precision.set_policy(
        GNS, jmp.get_policy("params=float32,compute=float32,output=float32")
    )
    from lagrangebench.defaults import defaults
    from omegaconf import OmegaConf

    cfg_train = {
        "step_max": steps - 1,  # Trainer runs steps 0..step_max
        "num_workers": 0,
        "noise_std": float(opts.get("noise_std", 3e-4)),
        # unroll 0..pf_max available from step 1 on, so pushforward is exercised
        "pushforward": {
            "steps": [-1] + list(range(1, pf_max + 1)),
            "unrolls": list(range(pf_max + 1)),
            "probs": [1] * (pf_max + 1),
        },
    }
    cfg_eval = OmegaConf.merge(
        defaults.eval,
        {
            "n_rollout_steps": n_roll,
            "train": {"n_trajs": -1, "batch_size": 1, "metrics": ["mse"], "metrics_stride": 1},
            "infer": {"batch_size": 1},
        },
    )
    cfg_logging = {
        "log_steps": 1,
        "eval_steps": max(1, steps - 1),
        "wandb": False,
        "ckp_dir": None,  # unused: no checkpoints are stored
    }
    buf = io.StringIO()
    try:
        trainer = Trainer(
            model,
            case,
            ds["train"],
            ds["valid"],
            cfg_train=cfg_train,
            cfg_eval=cfg_eval,
            cfg_logging=cfg_logging,
            input_seq_length=isl,
            seed=0,
        )
        with contextlib.redirect_stdout(buf):
            params, state, _ = trainer.train(step_max=steps - 1)
    except Exception as e:
        print(buf.getvalue(), flush=True)
        fails.append(f"lagrangebench.Trainer failed: {type(e).__name__}: {e}")
        return finish()
    out = buf.getvalue()
    print(out, end="", flush=True)
    losses = [float(m.group(1)) for m in re.finditer(r"^\d+, train/loss: (\S+?)\.$", out, re.M)]
    res["train_losses"] = losses
    res["reallocations"] = out.count("Reallocate neighbors list")
    m = re.search(r"^(\{'val/.*\})$", out, re.M)
    if m:
        import ast

        res["valid_metrics"] = ast.literal_eval(m.group(1))
    if len(losses) != steps or not all(np.isfinite(losses)):
        fails.append(f"expected {steps} finite training losses, got {losses}")
    if "valid_metrics" not in res or not all(np.isfinite(list(res["valid_metrics"].values()))):
        fails.append(f"validation rollout metrics missing/non-finite: {res.get('valid_metrics')}")
    res["timings"]["train_s"] = round(time.time() - t0, 1)

    # ---- inference on the test split (mse, e_kin uses dt/write_every/dx/dim) ----
    t0 = time.time()
    metrics = ["mse", "e_kin"] + (["sinkhorn"] if N <= 3000 else [])
    try:
        test_metrics = infer(
            model,
            case,
            ds["test"],
            params=params,
            state=state,
            cfg_eval_infer={
                "n_trajs": -1,
                "batch_size": 1,
                "metrics": metrics,
                "metrics_stride": 5,
                "out_type": "none",
            },
            rollout_dir=None,
            n_rollout_steps=n_roll,
            seed=0,
        )
        res["test_metrics"] = averaged_metrics(test_metrics)
    except Exception as e:
        fails.append(f"lagrangebench.infer on test failed: {type(e).__name__}: {e}")
        return finish()
    if not all(np.isfinite(list(res["test_metrics"].values()))):
        fails.append(f"non-finite test metrics {res['test_metrics']}")
    print(f"infer(test): {res['test_metrics']}", flush=True)
    res["timings"]["infer_s"] = round(time.time() - t0, 1)
    return finish()


def _inner_main(flag: str, payload: str) -> int:
    opts = json.loads(payload)
    try:
        res = inner_make_synthetic(opts) if flag == "--_inner-make-synthetic" else inner_check(opts)
    except Exception as e:  # report, don't hide
        import traceback

        traceback.print_exc()
        res = {"ok": False, "failures": [f"{type(e).__name__}: {e}"]}
    print(RESULT_MARK + json.dumps(res), flush=True)
    return 0 if res.get("ok") else 1


# ----------------------------------------------------------------------------------
# host side: main
# ----------------------------------------------------------------------------------


def main(argv=None) -> int:
    if argv is None:
        argv = sys.argv[1:]
    if argv and argv[0] in ("--_inner-check", "--_inner-make-synthetic"):
        return _inner_main(argv[0], argv[1])
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", help="dataset directory to check")
    ap.add_argument("--make-synthetic", metavar="DIR", help="write the synthetic dataset")
    ap.add_argument(
        "--self-test",
        action="store_true",
        help="synthetic dataset must pass; one with wrong statistics must fail",
    )
    ap.add_argument("--venv", default=DEFAULT_VENV)
    ap.add_argument("--rebuild-venv", action="store_true")
    ap.add_argument("--torch", help="torch requirement to try first (e.g. 'torch==2.3.1+cpu')")
    ap.add_argument(
        "--allow-cuda-torch",
        action="store_true",
        help="last resort: torch 2.3.1 from PyPI with its nvidia-* wheels (~3 GB)",
    )
    ap.add_argument("--steps", type=int, default=5, help="GNS training steps")
    ap.add_argument("--latent", type=int, default=16)
    ap.add_argument("--mp-steps", type=int, default=2)
    ap.add_argument("--input-seq-length", type=int, default=6, help="LB default 6")
    ap.add_argument(
        "--pushforward-unroll",
        type=int,
        default=3,
        help="max pushforward unroll = train extra_seq_length (LB default 3)",
    )
    ap.add_argument(
        "--n-rollout-steps",
        type=int,
        default=20,
        help="valid/test extra_seq_length and rollout length (LB default 20)",
    )
    ap.add_argument(
        "--dtype",
        choices=["float32", "float64"],
        default="float64",
        help="LB default float64 (enables jax x64)",
    )
    ap.add_argument(
        "--stats-def",
        choices=["any", "lb", "train"],
        default="any",
        help="which statistics definition the file must match: "
        "lb = train+valid+test as LB's generator, train = train only",
    )
    ap.add_argument("--stats-rtol", type=float, default=1e-3)
    ap.add_argument("--stats-only", action="store_true", help="skip LagrangeBench itself")
    ap.add_argument("--no-train", action="store_true", help="load + case only, no training")
    args = ap.parse_args(argv)
    if not (args.data or args.make_synthetic or args.self_test):
        ap.error("give --data DIR, --make-synthetic DIR or --self-test")

    t0 = time.time()
    venv_info = ensure_venv(args.venv, args.rebuild_venv, args.torch, args.allow_cuda_torch)
    summary: dict = {
        "venv": venv_info["venv"],
        "torch": venv_info["torch"],
        "venv_build_s": venv_info["build_s"],
    }
    opts = {
        k: getattr(args, k)
        for k in [
            "steps",
            "latent",
            "mp_steps",
            "input_seq_length",
            "pushforward_unroll",
            "n_rollout_steps",
            "dtype",
            "stats_def",
            "stats_rtol",
            "stats_only",
            "no_train",
        ]
    }
    ok = True

    if args.make_synthetic:
        rc, res = run_inner(
            args.venv, "--_inner-make-synthetic", {"dir": os.path.abspath(args.make_synthetic)}
        )
        ok &= rc == 0
        summary["synthetic"] = os.path.abspath(args.make_synthetic)

    if args.data:
        log(f"checking {args.data}")
        t1 = time.time()
        rc, res = run_inner(args.venv, "--_inner-check", {**opts, "data": args.data})
        summary["check_s"] = round(time.time() - t1, 1)
        summary["result"] = res
        ok &= rc == 0 and bool(res and res.get("ok"))

    if args.self_test:
        tmp = tempfile.mkdtemp(prefix="lbcheck_selftest_")
        good, bad = os.path.join(tmp, "synthetic_2d"), os.path.join(tmp, "wrong_stats")
        rc, _ = run_inner(args.venv, "--_inner-make-synthetic", {"dir": good})
        if rc != 0:
            raise SystemExit("could not write the synthetic dataset")
        log(f"self-test 1/2: full check of the synthetic dataset {good}")
        t1 = time.time()
        rc, res_good = run_inner(args.venv, "--_inner-check", {**opts, "data": good})
        summary["check_s"] = round(time.time() - t1, 1)
        shutil.copytree(good, bad)
        with open(os.path.join(bad, "metadata.json")) as f:
            meta = json.load(f)
        frame_dt = meta["dt"] * meta["write_every"]
        meta["vel_std"] = [s / frame_dt for s in meta["vel_std"]]  # velocity per unit time
        meta["acc_std"] = [s / frame_dt**2 for s in meta["acc_std"]]
        with open(os.path.join(bad, "metadata.json"), "w") as f:
            json.dump(meta, f)
        log("self-test 2/2: statistics divided by dt must be rejected")
        rc_bad, res_bad = run_inner(
            args.venv, "--_inner-check", {**opts, "data": bad, "stats_only": True}
        )
        rejected = (
            rc_bad != 0
            and res_bad is not None
            and any("statistics" in f for f in res_bad.get("failures", []))
        )
        good_ok = rc == 0 and bool(res_good and res_good.get("ok"))
        summary["self_test"] = {
            "synthetic_passes": good_ok,
            "wrong_stats_rejected": rejected,
            "dir": tmp,
        }
        summary["result"] = res_good
        ok &= good_ok and rejected
        if ok:
            shutil.rmtree(tmp, ignore_errors=True)

    summary["ok"] = bool(ok)
    summary["total_s"] = round(time.time() - t0, 1)
    res = summary.get("result") or {}
    for f in res.get("failures", []):
        log(f"FAIL: {f}")
    for w in res.get("warnings", []):
        log(f"warning: {w}")
    log("PASSED" if ok else "FAILED")
    print(json.dumps(summary), flush=True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
