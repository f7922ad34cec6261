"""Inverse problems: an unknown initial quantity recovered from the final density profile.

Each case is one :func:`jaxsph.tune` call (L-BFGS, L2 of the density over the scene's region
at t_end) that fits an initial quantity of the scene (``Scene.initial``) from a wrong
starting guess, with the scene's own value as the truth:

- ``sod``: the left pressure of Sod's tube (so the pressure ratio p_left / p_right, 10 in
  truth), from the guesses ``--guesses`` (0.4 and 2.5: ratios 4 and 25), at each ``--sod-n``.
  The target is either the exact final density (``exact``) or the final density of a
  jaxsph run at the true value with twice the particles (``run 2n``, its ``final.h5``
  interpolated with the kernel), as measured data would be.
- ``sedov``: the blast energy of the 2-D Sedov-Taylor blast (``--sedov-n`` per side) from
  ``--sedov-guess`` (2: twice the truth; the tuning run's fixed step comes from the run at
  the guess, so a guess above the truth keeps it stable), against the exact self-similar
  density.

Reported: the recovered value, its relative error against the truth, the loss at the start
and at the end, the iterations and the wall time. Prints a table and writes
``results/inverse.json`` (``--name``), rewritten after every case. Usage::

    python benchmarks/inverse.py [--sod-n 100 200 400 800] [--sedov-n 32]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import jax
from _common import machine, table, write_json

import jaxsph

jax.config.update("jax_enable_x64", True)


def case(scene: str, key: str, guess: float, target, label: str, iterations: int,
         **scene_kw) -> dict:
    t0 = time.perf_counter()
    res = jaxsph.tune(scene, fit=key, guess={key: guess}, target=target, loss="l2:rho",
                      optimizer="lbfgs", iterations=iterations, **scene_kw)
    s = res.summary
    truth = float(s["parameters"][key])
    found = res.values[key]
    return {"scene": scene, "quantity": key, "n": scene_kw.get("n"), "target": label,
            "start": guess, "truth": truth, "recovered": found,
            "relative_error": found / truth - 1.0, "loss_start": s["iterations"][0]["loss"],
            "loss_end": s["best_loss"], "iterations": len(s["iterations"]),
            "stopped": s["stopped"], "steps_per_run": s["steps_per_run"],
            "wall_s": time.perf_counter() - t0}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sod-n", type=int, nargs="*", default=[100, 200, 400, 800])
    ap.add_argument("--guesses", type=float, nargs="+", default=[0.4, 2.5])
    ap.add_argument("--run-target-n", type=int, nargs="*", default=[200],
                    help="the Sod sizes that also fit to a run with twice the particles")
    ap.add_argument("--sedov-n", type=int, nargs="*", default=[32])
    ap.add_argument("--sedov-guess", type=float, default=2.0)
    ap.add_argument("--iterations", type=int, default=20)
    ap.add_argument("--name", default="inverse", help="results/NAME.json")
    args = ap.parse_args()
    rows = []

    def save(row):
        rows.append(row)
        print(row, flush=True)
        write_json(args.name, {"machine": machine(), "args": vars(args), "rows": rows})

    with tempfile.TemporaryDirectory() as tmp:
        for n in args.sod_n:
            for g in args.guesses:
                save(case("sod", "p_left", g, None, "exact", args.iterations, n=n))
            if n in args.run_target_n:
                out = Path(tmp) / f"sod{2 * n}"
                jaxsph.run("sod", n=2 * n, out=out)
                save(case("sod", "p_left", args.guesses[0], out / "final.h5",
                          f"run {2 * n}", args.iterations, n=n))
        for n in args.sedov_n:
            save(case("sedov", "energy", args.sedov_guess, None, "exact", args.iterations,
                      n=n))
    print(table(rows, [("scene", "scene", ""), ("quantity", "fit", ""), ("n", "n", ""),
                       ("target", "target", ""), ("start", "start", ".3g"),
                       ("truth", "truth", ".3g"), ("recovered", "recovered", ".5f"),
                       ("relative_error", "error", "+.2%"), ("loss_start", "loss 0", ".3e"),
                       ("loss_end", "loss", ".3e"), ("iterations", "its", ""),
                       ("wall_s", "wall s", ".0f")]))
    print(f"wrote results/{args.name}.json")


if __name__ == "__main__":
    main()
