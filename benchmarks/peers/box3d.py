"""jaxsph, JAX-SPH and PySPH side by side on the same 3-D periodic box, from one invocation.

The box of ``benchmarks/bench_box3d.py``: n^3 particles on a lattice of the unit box, M4 with
h = 1.2 dx (56 neighbours inside the support, 57 with the particle itself), at rest plus
random velocities of 5 % of the sound speed. Each code runs in its own venv
(``install_jax_sph.sh``, ``install_pysph.sh``; ``--install`` runs those that are missing)
and reports its median seconds per step; the table adds particle-steps/s, pairs/s (56 pairs
a particle for every code) and each row's time over jaxsph's in the same precision.

What each code computes differs (their scripts say how): jaxsph's default (grad-h, adaptive
h with three Newton passes, Monaghan viscosity, one force evaluation a step), JAX-SPH's
weakly compressible SPH (fixed h, a list rebuilt every step as its ``simulate`` does), and
PySPH's GasDScheme (grad-h MPM with iterated h, two force evaluations a step, OpenMP on
``--threads`` threads, with its stock two layers of periodic ghosts and with one).

Usage::

    python benchmarks/peers/box3d.py [--n 32] [--steps 10] [--repeats 5] [--threads 2]
        [--install] [--only jaxsph jax-sph pysph]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from _common import machine, table, write_json  # noqa: E402

VENVS = {"jax-sph": (HERE / ".venv-jax-sph", "install_jax_sph.sh"),
         "pysph": (HERE / ".venv-pysph", "install_pysph.sh")}
PAIRS = 56  # neighbours inside 2h on this lattice, without the particle itself


def _python(code: str, install: bool) -> Path | None:
    venv, script = VENVS[code]
    py = venv / "bin" / "python"
    if not py.exists() and install:
        subprocess.run(["bash", str(HERE / script)], check=True)
    if not py.exists():
        print(f"skipped {code}: no venv (bash {HERE / script}, or --install)", flush=True)
        return None
    return py


def _peer(py: Path, script: str, args: list[str], env: dict | None = None) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "out.json"
        proc = subprocess.run([str(py), str(HERE / script), *args, "--json", str(out)],
                              capture_output=True, text=True, cwd=tmp,
                              env={**os.environ, **(env or {})})
        if proc.returncode != 0 or not out.exists():
            raise RuntimeError(f"{script} {' '.join(args)} failed:\n{proc.stderr[-3000:]}")
        return json.loads(out.read_text())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=32)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2, help="PySPH's OpenMP threads")
    ap.add_argument("--install", action="store_true", help="install the missing peers first")
    ap.add_argument("--only", nargs="+", default=["jaxsph", "jax-sph", "pysph"])
    args = ap.parse_args()
    rows = []

    def add(row):
        rows.append(row)
        print(f"done: {row['code']} {row['precision']}: {row['s_per_step']:.3f} s/step",
              flush=True)
        write_json("peers_box3d", {"machine": machine(), "n_side": args.n, "rows": rows})

    if "jaxsph" in args.only:
        from importlib.metadata import version

        from bench_box3d import measure

        for precision in ("f64", "f32"):
            r = measure(args.n, args.steps, args.repeats, precision, "default", None)
            add({"code": f"jaxsph {version('jaxsph')}", "precision": precision,
                 "particles": r["particles"], "neighbours": r["neighbours"],
                 "s_per_step": r["s_per_step"], "runs_s": r["runs_s"]})
    common = ["--n", str(args.n), "--steps", str(args.steps)]
    if "jax-sph" in args.only and (py := _python("jax-sph", args.install)):
        for f32 in (False, True):
            r = _peer(py, "jax_sph_box3d.py", common + ["--repeats", str(args.repeats)]
                      + (["--f32"] if f32 else []))
            add({**r, "neighbours": r["neighbours"] - 1.0})
    if "pysph" in args.only and (py := _python("pysph", args.install)):
        for layers in (2.0, 1.0):
            r = _peer(py, "pysph_box3d.py", common + ["--layers", str(layers), "--openmp"],
                      env={"OMP_NUM_THREADS": str(args.threads)})
            r["code"] += f", {args.threads} threads, {layers:g} ghost layers"
            add({**r, "neighbours": None})
    base = {r["precision"]: r["s_per_step"] for r in rows if r["code"].startswith("jaxsph")}
    for r in rows:
        r["particle_steps_per_s"] = r["particles"] / r["s_per_step"]
        r["pairs_per_s"] = r["particles"] * PAIRS / r["s_per_step"]
        b = base.get(r["precision"])
        r["vs_jaxsph"] = r["s_per_step"] / b if b else None
    cols = [("code", "code", ""), ("precision", "prec", ""), ("particles", "N", "d"),
            ("neighbours", "nbrs in 2h", ".1f"), ("s_per_step", "s/step", ".3f"),
            ("particle_steps_per_s", "particle-steps/s", ".3e"),
            ("pairs_per_s", "pairs/s", ".3e"), ("vs_jaxsph", "time / jaxsph's", ".2f")]
    print(table(rows, cols))
    path = write_json("peers_box3d", {"machine": machine(), "n_side": args.n,
                                      "steps": args.steps, "repeats": args.repeats,
                                      "pairs_per_particle": PAIRS, "rows": rows})
    print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
