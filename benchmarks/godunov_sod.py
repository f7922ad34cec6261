"""Sod against a second-order Godunov code: clawpack's pyclaw (HLLC, MC limiter).

The bar for the SPH options: pyclaw's wave-propagation scheme with the HLLC Riemann solver
and the MC limiter (``benchmarks/peers/pyclaw_sod.py``, run in its own venv; install it with
``bash benchmarks/peers/install_pyclaw.sh``), this package's own MUSCL-Hancock + HLLC + MC
reference solver (:mod:`jaxsph.reference.godunov`, written independently of pyclaw: a
cross-check of the figures), and jaxsph's SPH at the same numbers of cells and particles,
with each option given by ``--sph``. Every method is scored the same way: the mean of
|rho - rho_exact| (and of v, P) over its samples (cell centres or particles) in
x in [-0.45, 0.45] at t = 0.2, against the exact Riemann solution.

Writes ``benchmarks/results/godunov_sod.json`` and prints the table with each SPH row's
ratio to pyclaw's L1(rho). Usage::

    python benchmarks/godunov_sod.py [--n 360 720 1440] [--sph default gradient=iad ...]
                                     [--pyclaw-python PATH]
    python benchmarks/godunov_sod.py --markdown benchmarks/results/godunov_sod.json
"""

from __future__ import annotations

import argparse
import json
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np
from _common import machine, table, write_json

import jaxsph
from jaxsph.cli import _parse_set
from jaxsph.reference.godunov import solve_euler_1d
from jaxsph.reference.riemann import RiemannState, exact_riemann

HERE = Path(__file__).resolve().parent
PYCLAW_PYTHON = HERE / "peers" / ".venv-pyclaw" / "bin" / "python"
LEFT, RIGHT = RiemannState(1.0, 0.0, 1.0), RiemannState(0.125, 0.0, 0.1)
GAMMA, T_END, WINDOW = 1.4, 0.2, (-0.45, 0.45)


def score(x, rho, v, p, volume=None) -> dict:
    """The window means, and ``l1_rho_dx``: the error's integral over the window divided by
    its length, each sample weighted by its volume (``volume``; a cell's is its width, the
    same for every cell, so for the grids it equals ``l1_rho``; a particle's is m/rho). The
    plain mean over particles weights the dense side by its particle count."""
    ref = exact_riemann(np.asarray(x), T_END, LEFT, RIGHT, GAMMA)
    sel = (x >= WINDOW[0]) & (x <= WINDOW[1])
    err = np.abs(rho - ref["rho"])[sel]
    w = np.ones_like(err) if volume is None else np.asarray(volume)[sel]
    return {"l1_rho": float(np.mean(err)), "l1_rho_dx": float(np.sum(w * err) / np.sum(w)),
            "l1_v": float(np.mean(np.abs(v - ref["v"])[sel])),
            "l1_p": float(np.mean(np.abs(p - ref["p"])[sel])), "samples": int(sel.sum())}


def run_pyclaw(ns: list[int], python: Path) -> list[dict]:
    if not python.exists():
        raise SystemExit(f"no pyclaw venv at {python}: run 'bash benchmarks/peers/"
                         "install_pyclaw.sh' first (or pass --pyclaw-python)")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        subprocess.run([str(python), str(HERE / "peers" / "pyclaw_sod.py"), tmp,
                        *map(str, ns)], check=True, cwd=tmp)  # pyclaw logs to its cwd
        for n in ns:
            d = np.load(Path(tmp) / f"pyclaw_sod_{n}.npz")
            if abs(float(d["t"]) - T_END) > 1e-12:
                raise SystemExit(f"pyclaw stopped at t = {float(d['t'])}, not {T_END}")
            rows.append({"n": n, "method": "pyclaw HLLC + MC", **score(d["x"], d["rho"],
                         d["v"], d["p"]), "wall_s": float(d["wall_s"])})
    return rows


def run_muscl(n: int) -> dict:
    t0 = time.perf_counter()
    sol = solve_euler_1d(-0.5, 0.5, n, lambda x: (np.where(x < 0, 1.0, 0.125), 0.0 * x,
                                                  np.where(x < 0, 1.0, 0.1)),
                         T_END, GAMMA, boundary=("transmissive", "transmissive"))
    wall = time.perf_counter() - t0
    return {"n": n, "method": "MUSCL-Hancock HLLC + MC (jaxsph.reference)",
            **score(sol["x"], sol["rho"], sol["v"], sol["p"]), "wall_s": wall}


def parse_option(text: str) -> dict:
    """``default`` or ``key=value,...``, parsed as the command line's ``--set`` (the scene
    coerces each value)."""
    return {} if text == "default" else _parse_set(text.split(","))


def run_sph(n: int, label: str) -> dict:
    t0 = time.perf_counter()
    res = jaxsph.run("sod", n=n, **parse_option(label))
    wall = time.perf_counter() - t0
    f = res.frames[-1]
    x = np.asarray(f["position"])[:, 0]  # frames hold physical positions
    rho = np.asarray(f["density"])
    ours = score(x, rho, np.asarray(f["velocity"])[:, 0], np.asarray(f["pressure"]),
                 np.asarray(f["mass"]) / rho)
    # the run's own metric is the same window mean: a check of the frame's origin above
    if abs(ours["l1_rho"] - res.summary["l1"]["rho"]) > 1e-9 * res.summary["l1"]["rho"]:
        raise SystemExit(f"scored {ours['l1_rho']} where the run says "
                         f"{res.summary['l1']['rho']}: the frame's origin is off")
    return {"n": n, "method": f"jaxsph SPH {label}", **ours, "wall_s": wall}


def markdown(rows: list[dict]) -> str:
    """The README's table."""
    out = ["| n | method | L1(rho) | dx-weighted | L1(v) | L1(P) | / pyclaw | wall s |",
           "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        out.append(f"| {r['n']} | {r['method'].replace('jaxsph SPH ', 'SPH ')} "
                   f"| {r['l1_rho']:.2e} | {r['l1_rho_dx']:.2e} | {r['l1_v']:.2e} "
                   f"| {r['l1_p']:.2e} | {r['vs_pyclaw']:.2f} | {r['wall_s']:.2f} |")
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, nargs="*", default=[360, 720, 1440])
    ap.add_argument("--sph", nargs="*", default=["default"],
                    help="SPH options, each 'default' or comma-separated key=value")
    ap.add_argument("--pyclaw-python", type=Path, default=PYCLAW_PYTHON)
    ap.add_argument("--name", default="godunov_sod", help="the results JSON's name")
    ap.add_argument("--markdown", metavar="JSON", type=Path,
                    help="print the README's table from a results JSON and exit")
    args = ap.parse_args()
    if args.markdown:
        print(markdown(json.loads(args.markdown.read_text())["rows"]))
        return
    rows = run_pyclaw(args.n, args.pyclaw_python)
    rows += [run_muscl(n) for n in args.n]
    for n in args.n:
        for label in args.sph:
            rows.append(run_sph(n, label))
            print(f"done: sph {n} {label}", flush=True)
    best = {r["n"]: r["l1_rho"] for r in rows if r["method"].startswith("pyclaw")}
    for r in rows:
        r["vs_pyclaw"] = r["l1_rho"] / best[r["n"]]
    rows.sort(key=lambda r: (r["n"], r["l1_rho"]))
    print(table(rows, [("n", "n", "d"), ("method", "method", ""),
                       ("l1_rho", "L1 rho", ".3e"), ("l1_rho_dx", "dx-weighted", ".3e"),
                       ("l1_v", "L1 v", ".3e"),
                       ("l1_p", "L1 P", ".3e"), ("vs_pyclaw", "/ pyclaw", ".2f"),
                       ("samples", "samples", "d"), ("wall_s", "wall s", ".2f")]))
    path = write_json(args.name, {"machine": machine(), "window": WINDOW, "t": T_END,
                                      "rows": rows})
    print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
