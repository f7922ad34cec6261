"""Convergence studies of the validation scenes: error against resolution, with wall time.

For each scene with an exact (or shipped high-resolution) reference, runs three or more
resolutions on the scene's defaults otherwise, and reports the scene's headline error, the
observed order (least-squares slope of log error against log 1/n) and the wall time of each
run (setup + compile + run, in this process; the persistent compilation cache is off, so
every run pays its own compiling), next to the peer's figure where one was measured on this
machine (PySPH 1.0b2, serial; see the README) and, for Sod, pyclaw's figures from
``benchmarks/godunov_sod.py``'s last run (``results/godunov_sod.json``). Writes
``benchmarks/results/accuracy.json`` and prints the table; ``--readme`` also rewrites the
accuracy table of the README between its markers. With ``--only``, the other studies keep
their rows from the last run's JSON. Usage::

    python benchmarks/accuracy.py [--only sod sedov ...] [--quick] [--readme]
"""

from __future__ import annotations

import argparse
import json
import re
import time
from pathlib import Path

import numpy as np
from _common import machine, table, write_json

import jaxsph
from jaxsph.metrics import observed_order

README = Path(__file__).resolve().parents[1] / "README.md"
RESULTS = Path(__file__).resolve().parent / "results"

# (study, scene, fixed options, resolutions, quick resolutions, headline metric, label,
#  peer figures {n: (value, "who")})
STUDIES = [
    ("sod", "sod", {}, [360, 720, 1440], [180, 360, 720], "l1.rho",
     "L1(rho), x in [-0.45, 0.45]",
     {720: (3.03e-3, "PySPH std SPH"), 1440: (1.96e-3, "PySPH std SPH")}),
    ("sound_wave 1-D", "sound_wave", {"dim": 1}, [16, 32, 64, 128], [16, 32, 64],
     "metrics.l1_v", "L1(v_x) after one period", {}),
    ("sound_wave 2-D", "sound_wave", {"dim": 2}, [16, 32, 64, 128, 256], [16, 32],
     "metrics.l1_v", "L1(v_x) after one period (M6, IAD, h = 1.4 dx)", {}),
    # The kernel gradient at the usual width: a fixed error of the lattice sums.
    ("sound_wave 2-D kernel gradient", "sound_wave", {"dim": 2, "gradient": "kernel",
                                                      "eta_h": 1.2},
     [16, 32, 64, 128], [16, 32], "metrics.l1_v", "L1(v_x) after one period (M6)", {}),
    # The joint limit: with a kernel twice as wide (about 160 neighbours) the fixed error of
    # the lattice sums falls below the resolution's own, and the order comes back.
    ("sound_wave 2-D wide", "sound_wave", {"dim": 2, "gradient": "kernel", "eta_h": 2.4},
     [32, 64, 128, 256], [32, 64], "metrics.l1_v",
     "L1(v_x) after one period (M6, h = 2.4 dx)", {}),
    ("sound_wave 2-D M4", "sound_wave", {"dim": 2, "kernel": "m4", "gradient": "kernel",
                                         "eta_h": 1.2},
     [16, 32, 64], [16, 32], "metrics.l1_v", "L1(v_x) after one period (M4)", {}),
    ("sound_wave 3-D", "sound_wave", {"dim": 3}, [16, 32, 64], [16, 32], "metrics.l1_v",
     "L1(v_x) after one period (M6, IAD, h = 1.4 dx)", {}),
    ("sound_wave 3-D kernel gradient", "sound_wave", {"dim": 3, "gradient": "kernel",
                                                      "eta_h": 1.2},
     [16, 32, 64], [16, 32], "metrics.l1_v", "L1(v_x) after one period (M6)", {}),
    ("sedov 2-D", "sedov", {"dim": 2}, [32, 48, 64, 104], [24, 32], "metrics.l1_rel_rho",
     "L1rel(rho), r < 1.2 R", {104: (0.157, "PySPH tsph")}),
    ("noh 2-D", "noh", {"dim": 2}, [30, 40, 50, 100], [20, 30], "metrics.l1_rel_rho",
     "L1rel(rho), r < 0.4", {100: (0.128, "PySPH adke")}),
    ("gresho", "gresho", {}, [32, 64, 100], [24, 32], "metrics.l1_v_phi",
     "L1(v_phi), r < 0.5, t = 1", {100: (0.031, "PySPH adke")}),
    ("square", "square", {}, [32, 48, 64], [16, 32], "metrics.l1_p_relative",
     "L1(P)/P, t = 1", {}),
    ("blast_wave", "blast_wave", {}, [200, 300, 400], [200, 300], "l1.rho",
     "L1(rho) vs 16000-cell FV", {}),
    ("kelvin_helmholtz", "kelvin_helmholtz", {}, [64, 96], [32], "metrics.mode_amplitude",
     "M(t = 1.5), reference 0.1479", {}),
]

EXTRA = {  # further figures worth a column
    "sedov": ("metrics.shock_radius_error", "metrics.peak_density"),
    "noh": ("metrics.shock_radius_error", "metrics.plateau_density"),
    "gresho": ("metrics.kinetic_energy_kept",),
    "square": ("metrics.shape_kept",),
    "kelvin_helmholtz": ("metrics.growth_rate",),
}


def measured_peers(study: str) -> dict:
    """Peer figures that another benchmark measured on this machine and wrote to
    ``results/``: for Sod, pyclaw's (HLLC, MC) from ``benchmarks/godunov_sod.py``, on the same
    window metric. ``{n: [(value, who)]}``; empty where that benchmark has not run."""
    path = RESULTS / "godunov_sod.json"
    if study != "sod" or not path.exists():
        return {}
    return {r["n"]: [(r["l1_rho"], r["method"])] for r in json.loads(path.read_text())["rows"]
            if r["method"].startswith("pyclaw")}


def _get(summary: dict, key: str):
    out = summary
    for part in key.split("."):
        out = out[part]
    return float(out)


def run_study(study, quick: bool) -> list[dict]:
    name, scene, kw, ns, ns_quick, key, label, peers = study
    rows, errs = [], []
    for n in ns_quick if quick else ns:
        t0 = time.perf_counter()
        res = jaxsph.run(scene, n=n, **kw)
        wall = time.perf_counter() - t0
        s = res.summary
        err = _get(s, key)
        errs.append(err)
        extra = {k.split(".")[-1]: _get(s, k) for k in EXTRA.get(scene, ())}
        rows.append({"study": name, "scene": scene, "options": kw, "n": n,
                     "particles": s["n_particles"], "error": err, "measure": label,
                     "steps": s["steps"], "wall_s": wall, "compile_s": s["timings"]["compile_s"],
                     "energy_change": s["conservation"]["energy"]["relative_change"],
                     "extra": extra})
        print(f"  {name} n={n}: {label} = {err:.4g}  ({wall:.1f} s) {extra}", flush=True)
    used = [r["n"] for r in rows]
    order = observed_order(used, errs) if len(rows) >= 2 else float("nan")
    every = {n: [peer] for n, peer in peers.items()}
    for n, more in measured_peers(name).items():
        every.setdefault(n, []).extend(more)

    def text(n):
        return "; ".join(f"{value:.3g} ({who})" for value, who in every.get(n, []))

    for r in rows:
        r["order"] = order
        r["peer"] = text(r["n"])
    for n in every:
        if n not in used:
            rows.append({"study": name, "scene": scene, "options": kw, "n": n,
                         "particles": None, "error": float("nan"), "measure": label,
                         "steps": 0, "wall_s": float("nan"), "compile_s": float("nan"),
                         "energy_change": float("nan"), "extra": {}, "order": float("nan"),
                         "peer": text(n)})
    return rows


def markdown(rows: list[dict]) -> str:
    lines = ["| scene | N | error | measure | order | wall s | other figures | peer |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        err = "" if np.isnan(r["error"]) else f"{r['error']:.3g}"
        order = "" if np.isnan(r["order"]) else f"{r['order']:.2f}"
        wall = "" if np.isnan(r["wall_s"]) else f"{r['wall_s']:.0f}"
        extra = ", ".join(f"{k} {v:.3g}" for k, v in r["extra"].items())
        lines.append(f"| {r['study']} | {r['n']} | {err} | {r['measure']} | {order} | {wall} "
                     f"| {extra} | {r['peer']} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--only", nargs="+", help="study names or scene names")
    ap.add_argument("--quick", action="store_true", help="smaller resolutions")
    ap.add_argument("--readme", action="store_true", help="rewrite the README's table")
    args = ap.parse_args()
    rows = []
    kept = {}  # with --only, the other studies keep their rows from the last full run
    previous = RESULTS / "accuracy.json"
    if args.only and previous.exists():
        for r in json.loads(previous.read_text())["rows"]:
            kept.setdefault(r["study"], []).append(r)
    for study in STUDIES:
        if args.only and study[0] not in args.only and study[1] not in args.only:
            rows += kept.get(study[0], [])
            continue
        rows += run_study(study, args.quick)
    cols = [("study", "scene", ""), ("n", "N", ""), ("error", "error", ".3g"),
            ("order", "order", ".2f"), ("wall_s", "wall s", ".1f"), ("peer", "peer", "")]
    print(table(rows, cols))
    path = write_json("accuracy", {"machine": machine(), "quick": args.quick, "rows": rows})
    print(f"\nwrote {path}")
    md = markdown(rows)
    if args.readme:
        text = README.read_text()
        new = re.sub(r"(<!-- accuracy-table -->\n).*?(\n<!-- /accuracy-table -->)",
                     lambda m: m.group(1) + md + m.group(2), text, flags=re.S)
        if new == text and "<!-- accuracy-table -->" not in text:
            raise SystemExit("the README has no <!-- accuracy-table --> markers")
        README.write_text(new)
        print(f"rewrote the accuracy table in {README}")
    else:
        print(md)


if __name__ == "__main__":
    main()
