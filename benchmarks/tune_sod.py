"""Tuning alpha and beta on Sod against the exact solution, and the tuned values elsewhere.

For each ``--n``: :func:`jaxsph.tune` (Adam, L1 of density over [-0.45, 0.45] at t = 0.2) from
the defaults alpha = 1, beta = 2, then fresh checked runs (:func:`jaxsph.run`, adaptive step)
with the default and the tuned values on Sod and on other shock tubes at the same n
(``TUBES``). Prints a table and writes ``results/tune_sod.json``. Usage::

    python benchmarks/tune_sod.py [--n 360 720] [--iterations 40] [--lr 0.1]
"""

from __future__ import annotations

import argparse
import time

import jax
from _common import machine, table, write_json

import jaxsph

jax.config.update("jax_enable_x64", True)

# Other shock tubes at the same n: (label, scene parameters).
TUBES = {
    "sod": {},
    "strong (p 1000:0.01)": {"p_left": 1000.0, "p_right": 0.01, "t_end": 0.01},
    "lax (Lax 1954)": {"rho_left": 0.445, "v_left": 0.698, "p_left": 3.528, "rho_right": 0.5,
                       "v_right": 0.0, "p_right": 0.571, "t_end": 0.13},
    "123 (double rarefaction)": {"rho_left": 1.0, "v_left": -2.0, "p_left": 0.4,
                                 "rho_right": 1.0, "v_right": 2.0, "p_right": 0.4,
                                 "t_end": 0.15},
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, nargs="+", default=[360, 720])
    ap.add_argument("--iterations", type=int, default=40)
    ap.add_argument("--lr", type=float, default=0.1)
    ap.add_argument("--optimizer", default="adam", choices=("adam", "lbfgs"))
    args = ap.parse_args()
    rows, runs = [], []
    for n in args.n:
        t0 = time.perf_counter()
        res = jaxsph.tune("sod", n=n, fit=("alpha", "beta"), loss="l1:rho",
                          iterations=args.iterations, learning_rate=args.lr,
                          optimizer=args.optimizer, progress=True,
                          out=f"results/tune_sod_{n}")
        tuned = {k: res.summary["tuned"][k] for k in ("alpha", "beta")}
        runs.append({"n": n, "tune": res.summary, "wall_s": time.perf_counter() - t0})
        for label, kw in TUBES.items():
            try:
                before = jaxsph.run("sod", n=n, **kw).summary["l1"]
                after = jaxsph.run("sod", n=n, **kw, **tuned).summary["l1"]
            except (jaxsph.SimulationError, ValueError) as err:
                before = after = None
                note = str(err)
            else:
                note = "no L1: the reference does not hold at t_end" if None in (before, after) \
                    else ""
            if note:
                rows.append({"n": n, "tube": label, "error": note})
                print(rows[-1], flush=True)
                continue
            rows.append({"n": n, "tube": label, "alpha": tuned["alpha"], "beta": tuned["beta"],
                         "l1_rho_default": before["rho"], "l1_rho_tuned": after["rho"],
                         "change": after["rho"] / before["rho"] - 1,
                         "l1_v_default": before["v"], "l1_v_tuned": after["v"]})
            print(rows[-1], flush=True)
    print(table(rows, [("n", "n", ""), ("tube", "tube", ""), ("alpha", "alpha", ".3f"),
                       ("beta", "beta", ".3f"), ("l1_rho_default", "L1(rho) 1,2", ".3e"),
                       ("l1_rho_tuned", "L1(rho) tuned", ".3e"), ("change", "change", "+.1%"),
                       ("l1_v_default", "L1(v) 1,2", ".3e"), ("l1_v_tuned", "L1(v) tuned",
                                                             ".3e")]))
    path = write_json("tune_sod", {"machine": machine(), "args": vars(args), "rows": rows,
                                   "runs": runs})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
