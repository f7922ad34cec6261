"""Sod shock tube: L1(rho) against the exact solution vs resolution, with run time.

For each formulation/eta_h in the list, runs n = 180 ... 2880 particles in the tube to
t = 0.2 and reports L1(rho) (mean over particles in [-0.45, 0.45]), the observed order
and the wall time of the run (setup + compile + run), next to PySPH's standard SPH
figures measured on this machine (L1 = 3.03e-3 at 720, 1.96e-3 at 1440). Usage::

    python benchmarks/bench_sod_convergence.py [--ns 180 360 720 1440 2880]
"""

from __future__ import annotations

import argparse

from _common import machine, table, write_json

import jaxsph
from jaxsph.metrics import observed_order

CASES = [
    ("gradh, eta_h=1.2 (default)", {}),
    ("gradh, eta_h=1.0", {"eta_h": 1.0}),
    ("averaged, eta_h=1.2", {"formulation": "averaged"}),
    ("averaged, eta_h=1.0", {"formulation": "averaged", "eta_h": 1.0}),
]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--ns", type=int, nargs="+", default=[180, 360, 720, 1440, 2880])
    args = ap.parse_args()
    rows = []
    for label, kw in CASES:
        errs = []
        for n in args.ns:
            res = jaxsph.run("sod", n=n, **kw)
            s = res.summary
            errs.append(s["l1"]["rho"])
            rows.append({"case": label, "n": n, "l1_rho": s["l1"]["rho"], "l1_v": s["l1"]["v"],
                         "l1_P": s["l1"]["P"], "steps": s["steps"],
                         "energy": s["conservation"]["energy"]["max_relative_change"],
                         "wall_s": s["timings"]["total_s"]})
            print(f"done {label} n={n}", flush=True)
        order = observed_order(args.ns, errs)
        for r in rows[-len(args.ns):]:
            r["order"] = order
    cols = [("case", "case", ""), ("n", "n", "d"), ("l1_rho", "L1(rho)", ".3e"),
            ("l1_v", "L1(v)", ".3e"), ("l1_P", "L1(P)", ".3e"), ("order", "order(rho)", ".2f"),
            ("steps", "steps", "d"), ("energy", "max |dE|/E", ".1e"), ("wall_s", "wall s", ".1f")]
    print(table(rows, cols))
    print("PySPH standard SPH (issue figures): L1(rho) 3.03e-3 at 720, 1.96e-3 at 1440")
    path = write_json("sod_convergence", {"machine": machine(), "rows": rows,
                                          "pysph": {"720": 3.03e-3, "1440": 1.96e-3}})
    print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
