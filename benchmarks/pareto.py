"""The speed-accuracy trade: error against wall time over the choices a user makes, and the
Pareto front of each code.

Sweeps, one choice at a time around the scene's defaults, at each resolution:

- Sod (1-D, t = 0.2, L1(rho) on x in [-0.45, 0.45]) at n = 180, 360, 720, 1440: the kernel
  (M4, M6, Wendland C2), the h factor (eta_h 1.2, 1.5), the Courant number (0.15, 0.3, 0.6),
  the precision (f64, f32), the formulation (grad-h, averaged), the viscosity switches
  (mm97_balsara, cd10), conductivity (price2008) and the IAD gradient;
- the 2-D Sedov blast (L1rel(rho) for r < 1.2 R) at n = 32, 48, 64 with the defaults, M6,
  Courant 0.15, f32, cd10 and price2008;
- PySPH 1.0b2 on the same Sod (its own example, ``benchmarks/peers/pysph_sod.py``, run in
  its venv): its adke and mpm schemes at 160, 320, 640 and 1280 particles on the left (the
  same particle counts), with its stock fixed step (1e-4) and its adaptive step (Courant
  0.3).

Wall time is the time stepping alone, in this process: jaxsph's ``run_s`` (the compiled
chunks; compilation, which a second run skips with the persistent cache, and the setup
apart) and PySPH's ``app.run()`` after a warm-up run that compiles its generated code (it
includes PySPH's own setup of the particles and the neighbour search, under a second at
these sizes). The front of a code is its set of runs that no other of its runs beats in
both error and time. The goal is that jaxsph's front lies below PySPH's: for every PySPH
run, a jaxsph run at most as slow with a smaller error.

Writes ``benchmarks/results/pareto.json`` and ``pareto.png``, prints the tables; with
``--readme`` it rewrites the README's table between ``<!-- pareto-table -->`` markers. Usage::

    python benchmarks/pareto.py [--quick] [--no-pysph] [--install] [--readme]
    python benchmarks/pareto.py --plot-only     # redraw from the JSON
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
from _common import RESULTS, machine, write_json

HERE = Path(__file__).resolve().parent
PYSPH = HERE / "peers" / ".venv-pysph" / "bin" / "python"

SOD_VARIANTS = [
    ("default (M4, eta 1.2, cfl 0.3, f64, grad-h)", {}),
    ("M6", {"kernel": "m6"}),
    ("Wendland C2", {"kernel": "wendland_c2"}),
    ("eta_h 1.5", {"eta_h": 1.5}),
    ("cfl 0.15", {"cfl": 0.15}),
    ("cfl 0.6", {"cfl": 0.6}),
    ("f32", {"precision": "f32"}),
    ("averaged", {"formulation": "averaged"}),
    ("mm97_balsara", {"viscosity_switch": "mm97_balsara"}),
    ("cd10", {"viscosity_switch": "cd10"}),
    ("price2008", {"conductivity": "price2008"}),
    ("iad", {"gradient": "iad"}),
]
SEDOV_VARIANTS = [
    ("default", {}), ("M6", {"kernel": "m6"}), ("cfl 0.15", {"cfl": 0.15}),
    ("f32", {"precision": "f32"}), ("cd10", {"viscosity_switch": "cd10"}),
    ("price2008", {"conductivity": "price2008"}),
]
SOD_N = [180, 360, 720, 1440]
SEDOV_N = [32, 48, 64]
PYSPH_NL = [160, 320, 640, 1280]  # particles on the left: 9/8 of them in all


def jaxsph_run(scene: str, n: int, kw: dict, key: str) -> dict:
    import jaxsph

    kw = dict(kw)
    precision = kw.pop("precision", "f64")
    try:
        res = jaxsph.run(scene, n=n, precision=precision, save_frames=False, **kw)
    except jaxsph.SimulationError as err:
        return {"error": float("inf"), "failed": str(err)[:300]}
    s = res.summary
    value = s
    for part in key.split("."):
        value = value[part]
    return {"error": float(value), "run_s": res.stats.run_s, "setup_s": res.stats.setup_s,
            "compile_s": res.stats.compile_s, "steps": s["steps"],
            "particles": s["n_particles"]}


def pysph_run(scheme: str, nl: int, adaptive: bool, warmup: bool) -> dict:
    import jaxsph
    from jaxsph.metrics import l1_errors

    cmd = [str(PYSPH), str(HERE / "peers" / "pysph_sod.py"), "--scheme", scheme,
           "--nl", str(nl)] + (["--adaptive", "--cfl", "0.3"] if adaptive else []) + (
               ["--warmup"] if warmup else [])
    proc = subprocess.run(cmd, capture_output=True, text=True)
    lines = [s for s in proc.stdout.splitlines() if s.startswith("RESULT ")]
    if proc.returncode or not lines:
        return {"error": float("inf"), "failed": proc.stderr[-500:]}
    r = json.loads(lines[-1][len("RESULT "):])
    scene = jaxsph.make_scene("sod")
    x = np.asarray(r["x"])[:, None] - np.asarray(scene.origin)[None, :]
    frame = {"position": x, "velocity": np.zeros_like(x), "density": np.asarray(r["rho"]),
             "pressure": np.zeros(x.shape[0]), "internal_energy": np.zeros(x.shape[0]),
             "time": r["time"]}
    err = l1_errors(frame, scene.reference, scene.origin, scene.region,
                    float(scene.params.gamma), scene.profile, scene.center)["rho"]
    return {"error": err, "run_s": r["wall_s"], "steps": r["steps"],
            "particles": r["particles"], "time": r["time"]}


def front(rows: list[dict]) -> list[dict]:
    """The runs no other run beats in both time and error, fastest first."""
    done = sorted((r for r in rows if np.isfinite(r.get("error", np.inf))
                   and r.get("run_s") is not None), key=lambda r: (r["run_s"], r["error"]))
    out, best = [], np.inf
    for r in done:
        if r["error"] < best:
            out.append(r)
            best = r["error"]
    return out


def compare(ours: list[dict], theirs: list[dict]) -> list[dict]:
    """For each run on the peer's front: the best error of ours at no more wall time."""
    out = []
    for t in theirs:
        within = [r for r in ours if r["run_s"] <= t["run_s"]]
        best = min(within, key=lambda r: r["error"]) if within else None
        out.append({"peer": t["label"], "peer_particles": t["particles"],
                    "peer_run_s": t["run_s"], "peer_error": t["error"],
                    "ours": best["label"] if best else None,
                    "ours_n": best["n"] if best else None,
                    "ours_run_s": best["run_s"] if best else None,
                    "ours_error": best["error"] if best else None,
                    "below": bool(best and best["error"] < t["error"])})
    return out


def plot(payload: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(13, 5.2))
    for ax, study in zip(axes, ("sod", "sedov"), strict=True):
        rows = [r for r in payload["rows"] if r["study"] == study
                and np.isfinite(r.get("error", np.inf)) and r.get("run_s")]
        codes = sorted({r["code"] for r in rows}, key=lambda c: c != "jaxsph")
        for code, color in zip(codes, ("C0", "C3", "C2", "C1"), strict=False):
            mine = [r for r in rows if r["code"] == code]
            ax.scatter([r["run_s"] for r in mine], [r["error"] for r in mine], s=14,
                       color=color, alpha=0.45, label=f"{code}: every run")
            fr = front(mine)
            ax.step([r["run_s"] for r in fr], [r["error"] for r in fr], where="post",
                    color=color, lw=2, label=f"{code}: front")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("wall time of the time stepping [s]")
        ax.set_ylabel("L1(rho)" if study == "sod" else "L1rel(rho), r < 1.2 R")
        ax.set_title("Sod, t = 0.2" if study == "sod" else "Sedov 2-D, t = 0.1")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"speed against accuracy, {payload['machine']['cpus']} cores "
                 f"({payload['machine']['processor'] or payload['machine']['platform']})")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def markdown(payload: dict) -> str:
    lines = ["| PySPH run (on its front) | its time s | its L1(rho) | jaxsph's best at no more "
             "time | time s | L1(rho) | below |", "|---|---|---|---|---|---|---|"]
    for c in payload["comparison"]:
        ours = (f"{c['ours']}, n = {c['ours_n']}" if c["ours"] else "none that fast")
        lines.append(f"| {c['peer']}, {c['peer_particles']} particles | "
                     f"{c['peer_run_s']:.2f} | {c['peer_error']:.3g} | {ours} | "
                     + (f"{c['ours_run_s']:.2f} | {c['ours_error']:.3g} | "
                        if c["ours"] else "- | - | ")
                     + ("yes" if c["below"] else "**no**") + " |")
    lines += ["", "| jaxsph front, Sod | n | time s | L1(rho) |", "|---|---|---|---|"]
    for r in payload["fronts"]["sod"]["jaxsph"]:
        lines.append(f"| {r['label']} | {r['n']} | {r['run_s']:.2f} | {r['error']:.3g} |")
    lines += ["", "| jaxsph front, Sedov 2-D | n | time s | L1rel(rho) |", "|---|---|---|---|"]
    for r in payload["fronts"]["sedov"]["jaxsph"]:
        lines.append(f"| {r['label']} | {r['n']} | {r['run_s']:.2f} | {r['error']:.3g} |")
    return "\n".join(lines)


def finish(payload: dict, readme: bool) -> None:
    for study in ("sod", "sedov"):
        rows = [r for r in payload["rows"] if r["study"] == study]
        payload["fronts"][study] = {code: front([r for r in rows if r["code"] == code])
                                    for code in sorted({r["code"] for r in rows})}
    peer = [r for r in payload["rows"] if r["study"] == "sod" and r["code"] == "PySPH"]
    ours = [r for r in payload["rows"] if r["study"] == "sod" and r["code"] == "jaxsph"
            and np.isfinite(r.get("error", np.inf))]
    payload["comparison"] = compare(ours, front(peer)) if peer else []
    path = write_json("pareto", payload)
    plot(payload, RESULTS / "pareto.png")
    text = markdown(payload)
    print(text)
    print(f"\nwrote {path} and {RESULTS / 'pareto.png'}")
    if readme:
        readme_path = HERE.parent / "README.md"
        old = readme_path.read_text()
        if "<!-- pareto-table -->" not in old:
            raise SystemExit("the README has no <!-- pareto-table --> markers")
        readme_path.write_text(re.sub(r"(<!-- pareto-table -->\n).*?(<!-- /pareto-table -->)",
                                      lambda m: m.group(1) + text + "\n" + m.group(2), old,
                                      flags=re.S))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="two resolutions, fewer variants")
    ap.add_argument("--no-pysph", action="store_true")
    ap.add_argument("--install", action="store_true", help="install PySPH's venv if missing")
    ap.add_argument("--readme", action="store_true")
    ap.add_argument("--plot-only", action="store_true")
    args = ap.parse_args()
    if args.plot_only:
        finish(json.loads((RESULTS / "pareto.json").read_text()), args.readme)
        return
    import jax

    jax.config.update("jax_enable_x64", True)
    sod_n, sedov_n = (SOD_N[:2], SEDOV_N[:1]) if args.quick else (SOD_N, SEDOV_N)
    sod_v = SOD_VARIANTS[:4] if args.quick else SOD_VARIANTS
    sedov_v = SEDOV_VARIANTS[:2] if args.quick else SEDOV_VARIANTS
    payload = {"machine": machine(), "rows": [], "fronts": {}, "comparison": []}

    def add(row):
        payload["rows"].append(row)
        print(f"  {row['study']} {row['code']} {row['label']} n={row['n']}: error "
              f"{row.get('error', float('nan')):.4g}, {row.get('run_s') or float('nan'):.2f} s"
              + (f"  FAILED {row['failed'][:120]}" if "failed" in row else ""), flush=True)
        write_json("pareto", payload)

    for n in sod_n:
        for label, kw in sod_v:
            add({"study": "sod", "code": "jaxsph", "label": label, "n": n, "options": kw}
                | jaxsph_run("sod", n, kw, "l1.rho"))
    for n in sedov_n:
        for label, kw in sedov_v:
            add({"study": "sedov", "code": "jaxsph", "label": label, "n": n, "options": kw}
                | jaxsph_run("sedov", n, kw, "metrics.l1_rel_rho"))
    if not args.no_pysph:
        if not PYSPH.exists() and args.install:
            subprocess.run(["bash", str(HERE / "peers" / "install_pysph.sh")], check=True)
        if not PYSPH.exists():
            print(f"skipped PySPH: no venv (bash {HERE / 'peers' / 'install_pysph.sh'}, or "
                  f"--install)", flush=True)
        else:
            for scheme in ("adke", "mpm"):
                for adaptive in (False, True):
                    for j, nl in enumerate(PYSPH_NL[:2] if args.quick else PYSPH_NL):
                        label = f"{scheme}, " + ("adaptive dt (cfl 0.3)" if adaptive
                                                 else "fixed dt 1e-4")
                        add({"study": "sod", "code": "PySPH", "label": label,
                             "n": nl * 9 // 8}
                            | pysph_run(scheme, nl, adaptive, warmup=j == 0))
    finish(payload, args.readme)


if __name__ == "__main__":
    sys.exit(main())
