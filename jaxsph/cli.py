"""Command line: ``jaxsph run SCENE ...``, ``jaxsph ensemble SCENE ...``, ``jaxsph tune SCENE ...``,
``jaxsph dataset SCENE ...``, ``jaxsph export DIR`` and ``jaxsph scenes``.

Bad input is a one-line error and exit code 2; a run that fails (non-finite values, a
collapsing time step) is a one-line error and exit code 3, with the last good state in
``DIR/last_good.h5``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

DEFAULT_OUT = "jaxsph-out"


def _parse_set(items: list[str]) -> dict[str, str]:
    out = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"--set expects key=value, got {item!r}")
        key, value = item.split("=", 1)
        key = key.strip().replace("-", "_")
        if not key:
            raise ValueError(f"--set expects key=value, got {item!r}")
        out[key] = value.strip()
    return out


def _fmt(x: float) -> str:
    return f"{x:.3e}"


def print_summary(s: dict) -> None:
    n = s["parameters"].get("n")
    size = f"n = {n}, " if n is not None else ""
    print(f"\n{s['scene']}: {size}{s['n_particles']} particles in the box, "
          f"t = {s['time']:.6g}, {s['steps']} steps, {s['precision']}")
    if s.get("l1"):
        l1 = s["l1"]
        axis = s.get("profile", "x")
        where = "all particles" if s["l1_region"] is None else (
            "{} in [{:.4g}, {:.4g}]".format(axis, *s["l1_region"]))
        print(f"L1 errors vs exact over {where} ({l1['particles']} particles):")
        print("  " + "  ".join(f"{k} {_fmt(l1[k])}" for k in ("rho", "v", "P", "e")))
    elif s.get("note"):
        print(s["note"])
    figures = {k: v for k, v in (s.get("metrics") or {}).items() if isinstance(v, (int, float))}
    if figures:
        print("figures: " + "  ".join(f"{k} {v:.4g}" for k, v in figures.items()))
    c = s["conservation"]
    print("conservation (relative change):")
    print(f"  mass {_fmt(c['mass']['relative_change'])}  "
          f"momentum {_fmt(c['momentum']['relative_change'])}  "
          f"energy {_fmt(c['energy']['relative_change'])} "
          f"(max over run {_fmt(c['energy']['max_relative_change'])})")
    for warning in s.get("warnings", []):
        print(f"warning: {warning}")
    t = s["timings"]
    print(f"wall time: import {t.get('import_s', 0):.2f} s, setup {t['setup_s']:.2f} s "
          f"(allocation, h solve, bootstrap), compile {t['compile_s']:.2f} s, "
          f"run {t['run_s']:.2f} s; total {t.get('total_s', 0) + t.get('import_s', 0):.2f} s")


def cmd_scenes() -> int:
    from .scenes import SCENES, scene_parameters
    from .scenes.base import PARAM_OPTIONS, PHYSICS_OPTIONS

    for name, spec in sorted(SCENES.items()):
        print(f"{name}: {spec.description}")
        for key, default in spec.defaults.items():
            print(f"    {key:<16} = {default!r:<10}  {spec.docs.get(key, '')}")
        own = spec.physics_defaults | spec.param_defaults | spec.run_defaults
        if own:
            print("    (its own option defaults: "
                  + ", ".join(f"{k}={v!r}" for k, v in own.items()) + ")")
    any_scene = next(iter(SCENES))
    params = scene_parameters(any_scene)
    print("options for every scene (--set key=value):")
    for key in PARAM_OPTIONS + PHYSICS_OPTIONS:
        print(f"    {key:<16} = {params[key]!r}")
    from .api import RUN_OPTIONS

    print("run options (--set key=value): " + ", ".join(RUN_OPTIONS))
    return 0


def cmd_run(args, import_s: float) -> int:
    from pathlib import Path

    from . import api

    overrides = _parse_set(args.set or [])
    if args.n is not None:
        overrides["n"] = args.n
    if args.t_end is not None:
        overrides["t_end"] = args.t_end
    out = Path(args.out or f"{DEFAULT_OUT}/{args.scene}")
    from .plot import preload

    # The plot's import overlaps the steps. Started before the set-up, it took the GIL
    # from it instead: half the main thread's time while it lasted (a warm run's program
    # loading and h solve are Python).
    res = api.run(args.scene, precision=args.precision, out=out, progress=not args.quiet,
                  timings={"import_s": import_s}, save_every=args.save_every,
                  on_running=preload, **overrides)
    print_summary(res.summary)
    extra = f", {out}/frames.h5 ({res.summary['frames_h5']['frames']} frames)" if (
        "frames_h5" in res.summary) else ""
    print(f"wrote {out}/summary.json, {out}/final.h5, {out}/profiles.png{extra}")
    return 0


def print_ensemble(s: dict, limit: int = 12) -> None:
    print(f"\n{s['scene']}: {s['members']} members of {s['n_particles']} particles, "
          f"{s['precision']}, {s['ok']} finished, {len(s['failed'])} failed "
          f"({s['processes']} process(es), {s['devices']} device(s))")
    rows = s["member_summaries"]
    keys = sorted({k for r in rows for k in r["values"]})
    head = "member  " + "".join(f"{k:>12}" for k in keys) + "   L1(rho)      dE/E      status"
    print(head)
    for r in rows[:limit]:
        vals = "".join(f"{r['values'][k]:>12.5g}" if isinstance(r["values"].get(k), float)
                       else f"{r['values'].get(k, ''):>12}" for k in keys)
        l1 = f"{r['l1']['rho']:.3e}" if r.get("l1") else "    -    "
        de = _fmt(r["conservation"]["energy"]["relative_change"])
        status = r["status"] if r["status"] == "ok" else f"failed: {r['cause']}"
        print(f"{r['member']:>6}  {vals}   {l1}   {de}   {status}")
    if len(rows) > limit:
        print(f"  ... {len(rows) - limit} more in ensemble.json")
    for f in s["failed"]:
        print(f"  {f['message']}")
    if s.get("l1"):
        q = s["l1"]["rho"]
        print(f"L1(rho) over the finished members: min {_fmt(q['min'])} (member "
              f"{q['best_member']}), median {_fmt(q['median'])}, max {_fmt(q['max'])}")
    t = s["timings"]
    print(f"wall time: setup {t['setup_s']:.2f} s, compile {t['compile_s']:.2f} s, run "
          f"{t['run_s']:.2f} s ({1e3 * t['run_s'] / max(s['members'], 1):.1f} ms per member); "
          f"total {t.get('total_s', 0) + t.get('import_s', 0):.2f} s")


def cmd_ensemble(args, import_s: float) -> int:
    from pathlib import Path

    from . import ensemble_api

    overrides = _parse_set(args.set or [])
    if args.n is not None:
        overrides["n"] = args.n
    if args.t_end is not None:
        overrides["t_end"] = args.t_end
    if args.distributed or args.coordinator:
        import jax

        jax.distributed.initialize(coordinator_address=args.coordinator,
                                   num_processes=args.num_processes,
                                   process_id=args.process_id)
    out = Path(args.out or f"{DEFAULT_OUT}/{args.scene}-ensemble")
    res = ensemble_api.ensemble(args.scene, members=args.members, vary=args.vary or [],
                                sampling=args.sampling, seed=args.seed, perturb=args.perturb,
                                precision=args.precision, out=out, progress=not args.quiet,
                                timings={"import_s": import_s}, **overrides)
    import jax

    if jax.process_index() == 0:
        print_ensemble(res.summary)
        print(f"wrote {out}/ensemble.json, {out}/members/, {out}/final.h5")
    return 0 if res.summary["ok"] else 3


def cmd_tune(args) -> int:
    from pathlib import Path

    from . import tuning

    overrides = _parse_set(args.set or [])
    guess = {}
    for key, value in _parse_set(args.guess or []).items():
        try:
            guess[key] = float(value)
        except ValueError:
            raise ValueError(f"--guess {key} must be a number, got {value!r}") from None
    out = Path(args.out or f"{DEFAULT_OUT}/{args.scene}-tune")
    res = tuning.tune(args.scene, fit=args.fit, target=args.target, loss=args.loss,
                    times=args.times, optimizer=args.optimizer, learning_rate=args.lr,
                    iterations=args.iterations, tol=args.tol, n=args.n, t_end=args.t_end,
                    fixed_dt=args.fixed_dt, checkpoint_every=args.checkpoint_every,
                    horizon=args.horizon, mode=args.mode,
                    precision=args.precision, out=out, progress=not args.quiet, guess=guess,
                    **overrides)
    s = res.summary
    fit = s["fit"]
    first = s["iterations"][0]["params"]
    print(f"\n{s['scene']}: {s['loss']} against {s['target']}; {s['optimizer']}, "
          f"{len(s['iterations'])} iterations ({s['stopped']}), {s['steps_per_run']} steps "
          f"of {s['fixed_dt']:.4g} per run, {s['mode']}-mode gradients, {s['wall_s']:.1f} s")
    print("  start: " + ", ".join(f"{k} {first[k]:.5g}" for k in fit)
          + f"   loss {s['iterations'][0]['loss']:.4e}")
    print("  tuned: " + ", ".join(f"{k} {res.values[k]:.5g}" for k in fit)
          + f"   loss {s['best_loss']:.4e} (iteration {s['best_iteration']})")
    for k, q in s.get("initial", {}).items():
        err = q.get("relative_error")
        print(f"  {k}: recovered {q['recovered']:.6g} from {q['start']:.6g}"
              + (f"; the scene's value {q['scene_value']:.6g} ({err:+.2%})"
                 if err is not None else ""))
    b, a = s["before"]["l1"], s["after"]["l1"]
    if b and a and "initial" not in s:
        print("checked runs (jaxsph run), L1 against the exact solution:")
        for k in ("rho", "v", "P", "e"):
            print(f"  {k:<4} {_fmt(b[k])} -> {_fmt(a[k])} ({a[k] / b[k] - 1:+.1%})")
    print(f"wrote {out}/tune.json, {out}/tune.png and the tuned run's summary.json, final.h5, "
          f"profiles.png")
    return 0


def cmd_dataset(args) -> int:
    from . import datasets

    overrides = _parse_set(args.set or [])
    meta = datasets.dataset(args.scene, members=args.members, out=args.out,
                           vary=args.vary or [], sampling=args.sampling, seed=args.seed,
                           perturb=args.perturb, train=args.train, valid=args.valid,
                           test=args.test, frames=args.frames, t_end=args.t_end, n=args.n,
                           batch=args.batch, precision=args.precision,
                           connectivity=args.connectivity, progress=not args.quiet,
                           **overrides)
    print(f"{args.out}: {meta['num_trajs_train']} train, {meta['num_trajs_valid']} valid, "
          f"{meta['num_trajs_test']} test trajectories of {meta['sequence_length_train'] + 1} "
          f"frames, {meta['num_particles_max']} particles, {meta['dim']}-D "
          f"(frame every {meta['frame_dt']:.4g} = {meta['write_every']} steps of "
          f"{meta['dt']:.4g})")
    print(f"wrote {args.out}/train.h5, valid.h5, test.h5, metadata.json")
    return 0


def cmd_export(args) -> int:
    from pathlib import Path

    from .io.hdf5 import read_frames, read_snapshot
    from .io.vtk import write_series

    if not args.vtu:
        raise ValueError("jaxsph export: give a format (--vtu)")
    directory = Path(args.dir)
    if (directory / "frames.h5").exists():
        frames = read_frames(directory / "frames.h5")
    elif (directory / "final.h5").exists():
        import h5py

        with h5py.File(directory / "final.h5", "r") as f:
            if "members" in f.attrs:
                raise ValueError(f"{directory}/final.h5 holds an ensemble (a member axis); "
                                 f"export a single run's directory")
        frames = [read_snapshot(directory / "final.h5")]
    else:
        raise ValueError(f"{directory} holds neither frames.h5 nor final.h5 (run with "
                         f"'jaxsph run ... --save-every DT --out {directory}')")
    pvd = write_series(directory, frames)
    print(f"wrote {pvd} and {len(frames)} VTU files in {directory / 'frames'}")
    return 0


def _scene_options(p: argparse.ArgumentParser, set_help: str, out_default: str) -> None:
    """The options every scene command takes: --n, --t-end, --set, --precision, --out."""
    p.add_argument("--n", type=int, default=None, help="resolution (the scene's n)")
    p.add_argument("--t-end", type=float, default=None, help="end time")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help=set_help)
    p.add_argument("--precision", choices=("f32", "f64"), default="f64")
    p.add_argument("--out", default=None,
                   help=f"output directory (default {DEFAULT_OUT}/{out_default})")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="jaxsph", description="Differentiable SPH in JAX.")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="run a scene")
    r.add_argument("scene", help="scene name (see 'jaxsph scenes')")
    _scene_options(r, "override a scene parameter or option (repeatable)", "SCENE")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    r.add_argument("--save-every", type=float, default=None, metavar="DT",
                   help="stream a frame every DT in time to DIR/frames.h5")
    e = sub.add_parser("ensemble", help="run many members of a scene in one program")
    e.add_argument("scene", help="scene name (see 'jaxsph scenes')")
    e.add_argument("--members", type=int, default=None,
                   help="member count (grid sampling: may follow from the --vary points)")
    e.add_argument("--vary", action="append", metavar="KEY=LO:HI[:N]",
                   help="a varied key: a range, a range of N grid points, or V1,V2,... "
                   "(repeatable)")
    e.add_argument("--sampling", choices=("grid", "uniform", "lhs"), default="grid")
    e.add_argument("--seed", type=int, default=0,
                   help="seeds the sampling, each member's scene seed (seed + i) and the "
                   "perturbations")
    e.add_argument("--perturb", type=float, default=0.0,
                   help="jitter the initial positions by up to this many particle spacings")
    _scene_options(e, "a scene parameter or option for every member (repeatable)",
                   "SCENE-ensemble")
    e.add_argument("--distributed", action="store_true",
                   help="one of several processes: jax.distributed.initialize(), its settings "
                   "detected from the cluster (Slurm, Open MPI, ...) or given below")
    e.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                   help="process 0's address (default: $JAX_COORDINATOR_ADDRESS or detected)")
    e.add_argument("--num-processes", type=int, default=None)
    e.add_argument("--process-id", type=int, default=None)
    e.add_argument("--quiet", action="store_true", help="no progress bar")
    d = sub.add_parser("dataset", help="write LagrangeBench training data (train/valid/test.h5)")
    d.add_argument("scene", help="scene name (2-D or 3-D; see 'jaxsph scenes')")
    d.add_argument("--members", type=int, default=None, help="trajectories in all")
    d.add_argument("--out", required=True, help="dataset directory")
    d.add_argument("--vary", action="append", metavar="KEY=LO:HI[:N]",
                   help="a varied key, as in 'jaxsph ensemble' (repeatable)")
    d.add_argument("--sampling", choices=("grid", "uniform", "lhs"), default="grid")
    d.add_argument("--seed", type=int, default=0,
                   help="member i's scene seed and position jitter use seed + i")
    d.add_argument("--perturb", type=float, default=0.05,
                   help="jitter the initial positions by up to this many spacings")
    d.add_argument("--train", type=int, default=None, help="train trajectories (80%%)")
    d.add_argument("--valid", type=int, default=None, help="validation trajectories (10%%)")
    d.add_argument("--test", type=int, default=None, help="test trajectories (10%%)")
    d.add_argument("--frames", type=int, default=51,
                   help="frames per trajectory (>= 26 for LagrangeBench's default windows)")
    d.add_argument("--t-end", type=float, default=None, help="time of the last frame")
    d.add_argument("--n", type=int, default=None, help="resolution (the scene's n)")
    d.add_argument("--batch", type=int, default=8, help="members per compiled batch")
    d.add_argument("--connectivity", type=float, default=1.45,
                   help="default_connectivity_radius in units of the mean spacing")
    d.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="a scene parameter or option for every member (repeatable)")
    d.add_argument("--precision", choices=("f32", "f64"), default="f64")
    d.add_argument("--quiet", action="store_true", help="no progress bar")
    t = sub.add_parser("tune", help="fit alpha, beta (gamma, alpha_u), or an initial quantity "
                       "(Sod's p_left, Sedov's energy), to a target by gradient")
    t.add_argument("scene", help="scene name (see 'jaxsph scenes')")
    t.add_argument("--fit", default="alpha,beta",
                   help="the parameters to fit, comma-separated (alpha, beta, gamma; alpha_u "
                   "with --set conductivity=price2008; alpha_min, sigma with --set "
                   "viscosity_switch=mm97 or cd10; or the scene's initial quantities: "
                   "sod p_left, p_right; sedov energy)")
    t.add_argument("--guess", action="append", metavar="KEY=VALUE",
                   help="the starting value of a fitted quantity (default: the scene's; "
                   "the target keeps the scene's own)")
    t.add_argument("--target", default=None, metavar="FILE",
                   help="a final.h5 of a finer run (default: the scene's exact solution)")
    t.add_argument("--loss", default="l1:rho",
                   help="NORM:FIELD[=W],... with NORM l1 or l2 and FIELD rho, v, P, e")
    t.add_argument("--times", default=None, metavar="T1,T2,...",
                   help="loss times (default: the end time); the loss is their mean")
    t.add_argument("--optimizer", choices=("adam", "lbfgs"), default="adam")
    t.add_argument("--lr", type=float, default=0.05,
                   help="Adam's learning rate (in softplus-inverse units)")
    t.add_argument("--iterations", type=int, default=40, help="the step budget")
    t.add_argument("--tol", type=float, default=1e-4,
                   help="stop when the loss changes by less than this fraction three times")
    t.add_argument("--fixed-dt", type=float, default=None,
                   help="the tuning run's step (default: 0.8 of the shortest chunk-mean "
                   "step of the checked run at the starting values)")
    t.add_argument("--checkpoint-every", type=int, default=None,
                   help="steps per checkpointed chunk (default about sqrt(steps))")
    t.add_argument("--horizon", type=int, default=None, metavar="STEPS",
                   help="differentiate through the last STEPS steps before each loss time "
                   "only (a truncated gradient, for long runs; default: the whole run)")
    t.add_argument("--mode", choices=("auto", "forward", "reverse"), default="auto",
                   help="the gradient's mode: forward (one tangent pass per fitted value; "
                   "the forward run's memory), reverse (checkpointed), or auto (forward "
                   "up to 3 values)")
    _scene_options(t, "a scene parameter or option (alpha, beta: the starting values)",
                   "SCENE-tune")
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    x = sub.add_parser("export", help="convert a run's frames for ParaView")
    x.add_argument("dir", help="a run's output directory (frames.h5, else final.h5)")
    x.add_argument("--vtu", action="store_true",
                   help="VTU files (meshio) and a .pvd time series, DIR/frames.pvd")
    sub.add_parser("scenes", help="list the scenes and their parameters")
    for cmd in sub.choices.values():
        cmd.add_argument("--no-compile-cache", action="store_true",
                         help="do not keep or load compiled programs in the persistent "
                         "cache (on by default, in $XDG_CACHE_HOME/jaxsph/xla or "
                         "~/.cache/jaxsph/xla; JAXSPH_COMPILE_CACHE=0 does the same)")
    return p


def _cache_env_on() -> bool:
    """``JAXSPH_COMPILE_CACHE`` is unset or not ``0`` (``off``, ``false``, ``no``)."""
    env = os.environ.get("JAXSPH_COMPILE_CACHE", "1").strip().lower()
    return env not in ("0", "off", "false", "no")


def compile_cache_on(args) -> bool:
    """The persistent compilation cache is on unless ``--no-compile-cache`` is given or
    ``JAXSPH_COMPILE_CACHE`` turns it off."""
    return not getattr(args, "no_compile_cache", False) and _cache_env_on()


def entry() -> int:
    """The ``jaxsph`` command: :func:`main` with the CPU loader's warnings about cached
    programs dropped from standard error (see :mod:`jaxsph.cache`)."""
    if _cache_env_on():
        from jaxsph.cache import drop_loader_lines

        drop_loader_lines()
    rc = main()
    quick_exit(rc)
    return rc


def quick_exit(rc: int) -> None:
    """End the process now, with what an orderly exit does that matters here: the streams
    flushed and the exit handlers run (the standard error's filter drains its pipe, h5py
    and logging close). The interpreter's own teardown, freeing every module and jax's
    compiled programs and thread pools, took 0.4-0.5 s after a Sod run: a tenth of a warm
    ``jaxsph run sod``. Every file the command writes is closed before it returns."""
    import atexit

    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    atexit._run_exitfuncs()
    os._exit(rc)


def main(argv: list[str] | None = None) -> int:
    t0 = time.perf_counter()
    args = build_parser().parse_args(argv)
    import jaxsph
    from jaxsph.datasets import DatasetError
    from jaxsph.driver import SimulationError
    from jaxsph.tuning import TuneError

    import_s = jaxsph.IMPORT_SECONDS + (time.perf_counter() - t0)
    if compile_cache_on(args):
        from jaxsph.cache import enable_compilation_cache

        enable_compilation_cache()
    try:
        if args.command == "scenes":
            return cmd_scenes()
        if args.command == "ensemble":
            return cmd_ensemble(args, import_s)
        if args.command == "dataset":
            return cmd_dataset(args)
        if args.command == "tune":
            return cmd_tune(args)
        if args.command == "export":
            return cmd_export(args)
        return cmd_run(args, import_s)
    except (SimulationError, DatasetError, TuneError) as err:
        print(f"jaxsph: run failed: {err}", file=sys.stderr)
        return 3
    except ValueError as err:
        print(f"jaxsph: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(entry())
