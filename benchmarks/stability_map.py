"""The stability map: every case of :mod:`jaxsph.stability` in float64 and float32.

For each case and precision: ran (with its relative L1 errors against the exact solution, its
energy and momentum conservation) or stopped (with the driver's cause and step). Where a case
stops or leaves its bound (:data:`jaxsph.stability.BOUNDS`) in float64, it is run again with
each remedy of :data:`REMEDIES` (half the Courant factor or fixed step, the Morris & Monaghan
switch, the conductivity, the viscosity) to see which one moves the limit; for a float32
case the remedy to read is its float64 run.

Writes ``benchmarks/results/stability_map.json`` and ``stability_map.png`` (cases against
outcome) and prints the table (markdown). Usage::

    python benchmarks/stability_map.py [--n 400] [--precision f64 f32] [--families ...]
                                       [--jobs 2] [--no-remedies] [--redraw]

With ``--families`` the sweep replaces only those families' outcomes in the JSON of the
last sweep (where there is one). ``--redraw`` prints the tables and draws the figure again
from the JSON of the last sweep, with the bounds as they now stand, without running
anything.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import time
from concurrent.futures import ProcessPoolExecutor

from _common import RESULTS, machine, write_json


def _half_step(case) -> dict:
    if "fixed_dt" in case.values:  # the long runs: half the fixed step, to the same time
        return {"fixed_dt": case.values["fixed_dt"] / 2}
    return {"cfl": case.values.get("cfl", 0.3) / 2,
            "force_cfl": case.values.get("force_cfl", 0.25) / 2}


REMEDIES = {
    "C/2": _half_step,
    "mm97": lambda case: {"viscosity": "monaghan", "viscosity_switch": "mm97"},
    "conductivity": lambda case: {"conductivity": "price2008"},
    "viscosity": lambda case: {"viscosity": "monaghan"},
}


def _work(job):
    import jax

    jax.config.update("jax_enable_x64", True)
    from jaxsph.stability import find, run_case

    name, precision, n, remedy = job
    case = find(name)
    options = REMEDIES[remedy](case) if remedy else {}
    try:
        out = run_case(case, precision, n=n, **options)
    except Exception as err:  # a remedy the case cannot take: recorded, not fatal
        out = {"case": name, "family": case.family, "label": case.label, "x": case.x,
               "precision": precision, "outcome": "error", "cause": type(err).__name__,
               "message": str(err), "steps": 0, "l1": None, "energy": None,
               "momentum": None, "warnings": [], "wall_s": 0.0}
    out["remedy"] = remedy
    return out


def failed(o: dict, bounds: dict) -> str | None:
    """Why an outcome is outside its bounds (None: within)."""
    from jaxsph.stability import momentum_bound

    if o["outcome"] == "error":
        return f"error: {o['message']}"
    if o["outcome"] != "ran":
        return f"stopped: {o['cause']}"
    b = bounds[o["family"]]
    if o["l1"] and "rho" in b and o["l1"]["rho"] > b["rho"]:
        return f"L1(rho) {o['l1']['rho']:.2g} > {b['rho']:g}"
    if o["energy"] is not None and o["energy"] > b["energy"]:
        return f"energy {o['energy']:.2g} > {b['energy']:g}"
    bound = momentum_bound(o["family"], o["precision"])
    if o["momentum"] is not None and o["momentum"] > bound:
        return f"momentum {o['momentum']:.2g} > {bound:g}"
    return None


def cell(o: dict) -> str:
    if o["outcome"] == "error":
        return f"not applicable ({o['message'][:60]})"
    if o["outcome"] != "ran":
        return f"**stop: {o['cause']}** at step {o['steps']}"
    l1 = f"{o['l1']['rho']:.2e}" if o["l1"] else "-"
    return f"{l1} / {o['energy']:.1e}"


def draw(outcomes: list[dict], precisions: list[str], path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.colors import LogNorm

    from jaxsph.stability import BOUNDS

    base = [o for o in outcomes if o["remedy"] is None]
    names = list(dict.fromkeys(o["case"] for o in base))
    fig, axes = plt.subplots(1, len(precisions), figsize=(5.2 * len(precisions), 0.28 * len(names)
                                                           + 1.6), squeeze=False)
    norm = LogNorm(1e-4, 1e-1)
    cmap = plt.get_cmap("viridis")
    for ax, prec in zip(axes[0], precisions, strict=True):
        by = {o["case"]: o for o in base if o["precision"] == prec}
        for i, name in enumerate(names):
            o = by.get(name)
            if o is None:
                continue
            why = failed(o, BOUNDS)
            if o["outcome"] != "ran":
                ax.barh(i, 1, color="#d62728", hatch="//", edgecolor="white")
                ax.text(0.02, i, f"stopped at step {o['steps']}: {o['cause']}", va="center",
                        fontsize=7, color="white")
                continue
            err = o["l1"]["rho"] if o["l1"] else None
            color = cmap(norm(np.clip(err, 1e-4, 1e-1))) if err else "#999999"
            ax.barh(i, 1, color=color, edgecolor="red" if why else "white",
                    linewidth=2 if why else 0.5)
            text = (f"L1(rho) {err:.1e}, " if err else "") + f"dE {o['energy']:.0e}"
            text += f"  [{why}]" if why else ""
            ax.text(0.02, i, text, va="center", fontsize=7,
                    color="white" if err and err < 3e-3 else "black")
        ax.set_yticks(range(len(names)), names if ax is axes[0][0] else [""] * len(names),
                      fontsize=7)
        ax.set_ylim(len(names) - 0.5, -0.5)
        ax.set_xticks([])
        ax.set_title(f"{prec}: ran (colour: relative L1(rho)) or stopped (red)", fontsize=8)
    fig.colorbar(plt.cm.ScalarMappable(norm=norm, cmap=cmap), ax=axes[0].tolist(),
                 label="relative L1(rho)", shrink=0.6)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def report(outcomes: list[dict], extra: list[dict], precs: list[str], chosen) -> None:
    """Print the map's table and the remedies' (markdown) and draw the figure."""
    from jaxsph.stability import BOUNDS

    base = [o for o in outcomes if o["remedy"] is None]
    names = [c.name for c in chosen] if chosen else list(dict.fromkeys(o["case"] for o in base))
    print()
    print("| case | " + " | ".join(f"{p}: L1(rho) / energy" for p in precs) + " |")
    print("|---" * (1 + len(precs)) + "|")
    by = {(o["case"], o["precision"]): o for o in base}
    for name in names:
        print(f"| {name} | " + " | ".join(cell(by[name, p]) for p in precs) + " |")
    if extra:
        print("\nremedies for the cases outside their bounds:\n")
        print("| case | precision | remedy | outcome | within bounds |")
        print("|---|---|---|---|---|")
        for o in extra:
            why = failed(o, BOUNDS)
            print(f"| {o['case']} | {o['precision']} | {o['remedy']} | {cell(o)} | "
                  f"{'yes' if not why else 'no: ' + why} |")
    RESULTS.mkdir(parents=True, exist_ok=True)
    draw(base + list(extra), precs, RESULTS / "stability_map.png")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=400, help="particles in the tube")
    ap.add_argument("--precision", nargs="+", default=["f64", "f32"])
    ap.add_argument("--families", nargs="*", default=None)
    ap.add_argument("--jobs", type=int, default=2, help="processes (each runs one case)")
    ap.add_argument("--no-remedies", action="store_true")
    ap.add_argument("--redraw", action="store_true",
                    help="tables and figure from results/stability_map.json, no runs")
    args = ap.parse_args()
    if args.redraw:
        import json

        saved = json.loads((RESULTS / "stability_map.json").read_text())
        base = [o for o in saved["outcomes"] if o["remedy"] is None]
        report(base, [o for o in saved["outcomes"] if o["remedy"] is not None],
               list(dict.fromkeys(o["precision"] for o in base)), None)
        return
    os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")
    from jaxsph.stability import BOUNDS, cases

    chosen = [c for c in cases() if args.families is None or c.family in args.families]
    jobs = [(c.name, p, args.n, None) for c in chosen for p in args.precision]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(args.jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
        outcomes = list(pool.map(_work, jobs))
        for o in outcomes:
            print(f"{o['case']:24s} {o['precision']}  {cell(o)}  ({o['wall_s']:.0f} s)",
                  flush=True)
        redo = []
        if not args.no_remedies:  # each remedy in f64; float32's remedy is the f64 run
            redo = [(o["case"], "f64", args.n, r) for o in outcomes
                    if o["precision"] == "f64" and failed(o, BOUNDS) for r in REMEDIES]
        extra = list(pool.map(_work, redo))
    saved = RESULTS / "stability_map.json"
    if args.families is not None and saved.exists():
        import json

        kept = [o for o in json.loads(saved.read_text())["outcomes"]
                if o["family"] not in args.families]
        order = {c.name: k for k, c in enumerate(cases())}
        outcomes = sorted(kept + outcomes, key=lambda o: (order.get(o["case"], 1e9),
                                                          o["remedy"] is not None))
        extra = [o for o in outcomes if o["remedy"] is not None]
        chosen = None
    report(outcomes, extra, args.precision, chosen)
    path = write_json("stability_map", {"machine": machine(), "n": args.n,
                                        "bounds": BOUNDS, "outcomes": outcomes,
                                        "wall_s": time.perf_counter() - t0})
    print(f"\nwrote {path} and {RESULTS / 'stability_map.png'} "
          f"({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
