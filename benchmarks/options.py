"""The accuracy options' effect: each option's errors on Sod and on the square, and where
Sod's L1(rho) comes from.

Sod (gamma 1.4, t = 0.2, the README's window x in [-0.45, 0.45]) at each resolution, with
the default physics and each option on top of it:

- the L1 errors of rho, v, P and e (the run's summary);
- the pressure blip at the contact: max |P - p*| / p* within 0.03 of it;
- the share of L1(rho) from each part of the solution: within 0.03 of the rarefaction's
  head, its tail, the contact and the shock, in the fan between head and tail, and in the
  constant states elsewhere (wave positions from the exact solution).

The square (Saitoh & Makino 2013; 2-D, a contact in pressure balance moving diagonally, to
t = 1) with the same options: its L1(rho)/<rho>, L1(P)/p, max |P - p|/p and the fraction of
its particles that stay inside the moved square.

The Gresho vortex (2-D, a shear flow in pressure balance, to t = 1; its scene's M6 kernel at
h = 2.4 dx) with no switch, Balsara's, Morris & Monaghan's (alone and with Balsara's
factor) and Cullen & Dehnen's (at its
default floor alpha_min = 0.1 and at 0): L1(v_phi) for r < 0.5 and the kinetic energy kept.

Writes ``benchmarks/results/options.json`` and prints the tables. Usage::

    python benchmarks/options.py [--sod-n 360 720 1440] [--square-n 64] [--gresho-n 64 100]
                                 [--options ...] [--gresho ...]
    python benchmarks/options.py --markdown benchmarks/results/options.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from _common import machine, table, write_json

import jaxsph
from jaxsph.reference.riemann import RiemannState, star_state, wave_speeds

OPTIONS = {
    "default": {},
    "conductivity=price2008": {"conductivity": "price2008"},
    "conductivity=velocity": {"conductivity": "velocity"},
    "viscosity_switch=balsara": {"viscosity_switch": "balsara"},
    "viscosity_switch=mm97": {"viscosity_switch": "mm97"},
    "viscosity_switch=mm97_balsara": {"viscosity_switch": "mm97_balsara"},
    "viscosity_switch=cd10": {"viscosity_switch": "cd10"},
}
# The Gresho vortex runs with its scene's kernel and width (M6, h = 2.4 dx) and each switch.
GRESHO = {"viscosity_switch=none": {"viscosity_switch": None},
          "viscosity_switch=balsara": {"viscosity_switch": "balsara"},
          "viscosity_switch=mm97": {"viscosity_switch": "mm97"},
          "viscosity_switch=mm97_balsara": {"viscosity_switch": "mm97_balsara"},
          "viscosity_switch=cd10": {"viscosity_switch": "cd10"},
          "viscosity_switch=cd10,alpha_min=0": {"viscosity_switch": "cd10", "alpha_min": 0.0}}
WINDOW = 0.03


def sod_parts(frame: dict, t: float, gamma: float = 1.4) -> tuple[dict, float]:
    """Shares of L1(rho) in [-0.45, 0.45] by part of the solution, and the contact's blip."""
    left, right = RiemannState(1.0, 0.0, 1.0), RiemannState(0.125, 0.0, 0.1)
    s = wave_speeds(left, right, gamma)
    p_star = star_state(left, right, gamma)[0]
    x = np.asarray(frame["position"])[:, 0]
    sc = jaxsph.make_scene("sod")
    ref = sc.reference(np.asarray(frame["position"]), t)
    sel = (x >= -0.45) & (x <= 0.45)
    err = np.abs(np.asarray(frame["density"]) - ref["rho"])
    where = {"head": s["left_head"] * t, "tail": s["left_tail"] * t,
             "contact": s["contact"] * t, "shock": s["right_head"] * t}
    near = {k: np.abs(x - v) < WINDOW for k, v in where.items()}
    fan = (x > where["head"] + WINDOW) & (x < where["tail"] - WINDOW)
    total = err[sel].sum()
    parts = {k: float(err[sel & m].sum() / total) for k, m in near.items()}
    parts["fan"] = float(err[sel & fan].sum() / total)
    parts["states"] = 1.0 - sum(parts.values())
    blip = float(np.max(np.abs(np.asarray(frame["pressure"])[near["contact"]] - p_star))
                 / p_star)
    return parts, blip


def _timed(scene: str, n: int, kw: dict):
    t0 = time.perf_counter()
    res = jaxsph.run(scene, n=n, **kw)
    return res, time.perf_counter() - t0


def run_sod(n: int, label: str, kw: dict) -> dict:
    res, wall = _timed("sod", n, kw)
    f = res.frames[-1]
    parts, blip = sod_parts(f, float(f["time"]))
    l1 = res.summary["l1"]
    return {"flow": "sod", "n": n, "option": label, "l1_rho": l1["rho"], "l1_v": l1["v"],
            "l1_p": l1["P"], "l1_e": l1["e"], "contact_blip": blip,
            **{f"share_{k}": v for k, v in parts.items()},
            "energy_change": res.summary["conservation"]["energy"]["relative_change"],
            "wall_s": wall}


def run_square(n: int, label: str, kw: dict) -> dict:
    res, wall = _timed("square", n, kw)
    m = res.summary["metrics"]
    return {"flow": "square", "n": n, "option": label, "l1_rho_rel": m["l1_rho_relative"],
            "l1_p_rel": m["l1_p_relative"], "max_p_dev": m["max_p_deviation"],
            "shape_kept": m["shape_kept"], "wall_s": wall}


def run_gresho(n: int, label: str, kw: dict) -> dict:
    res, wall = _timed("gresho", n, kw)
    m = res.summary["metrics"]
    return {"flow": "gresho", "n": n, "option": label, "l1_vphi": m["l1_v_phi"],
            "kinetic_kept": m["kinetic_energy_kept"], "wall_s": wall}


def markdown(payload: dict) -> str:
    """The README's tables (Sod, the square, Gresho) from a results JSON."""
    out = ["| flow | n | option | L1(rho) | L1(v) | L1(P) | L1(e) | pressure blip |",
           "|---|---|---|---|---|---|---|---|"]
    for r in sorted(payload["sod"], key=lambda r: (list(OPTIONS).index(r["option"])
                                                   if r["option"] in OPTIONS else 99, r["n"])):
        out.append(f"| Sod | {r['n']} | {r['option']} | {r['l1_rho']:.2e} | {r['l1_v']:.2e} "
                   f"| {r['l1_p']:.2e} | {r['l1_e']:.2e} | {r['contact_blip']:.3f} |")
    out += ["", "| square, n | option | L1(rho)/<rho> | L1(P)/p | max abs(P - p)/p | kept |",
            "|---|---|---|---|---|---|"]
    for r in payload["square"]:
        out.append(f"| {r['n']} | {r['option']} | {r['l1_rho_rel']:.3f} | {r['l1_p_rel']:.3f} "
                   f"| {r['max_p_dev']:.3f} | {r['shape_kept']:.3f} |")
    out += ["", "| Gresho, n | switch | L1(v_phi) | kinetic energy kept | wall s |",
            "|---|---|---|---|---|"]
    for r in payload["gresho"]:
        out.append(f"| {r['n']} | {r['option'].replace('viscosity_switch=', '')} "
                   f"| {r['l1_vphi']:.4f} "
                   f"| {100 * r['kinetic_kept']:.1f} % | {r['wall_s']:.0f} |")
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sod-n", type=int, nargs="*", default=[360, 720, 1440])
    ap.add_argument("--square-n", type=int, nargs="*", default=[64])
    ap.add_argument("--gresho-n", type=int, nargs="*", default=[64, 100])
    ap.add_argument("--options", nargs="*", default=list(OPTIONS), choices=list(OPTIONS))
    ap.add_argument("--gresho", nargs="*", default=list(GRESHO), choices=list(GRESHO))
    ap.add_argument("--name", default="options")
    ap.add_argument("--markdown", metavar="JSON", type=Path,
                    help="print the README's tables from a results JSON and exit")
    args = ap.parse_args()
    if args.markdown:
        print(markdown(json.loads(args.markdown.read_text())))
        return
    sod, square = [], []
    for n in args.sod_n:
        for label in args.options:
            sod.append(run_sod(n, label, OPTIONS[label]))
            print(f"done: sod {n} {label}", flush=True)
    for n in args.square_n:
        for label in args.options:
            square.append(run_square(n, label, OPTIONS[label]))
            print(f"done: square {n} {label}", flush=True)
    gresho = []
    for n in args.gresho_n:
        for label in args.gresho:
            gresho.append(run_gresho(n, label, GRESHO[label]))
            print(f"done: gresho {n} {label}", flush=True)
    if sod:
        print(table(sod, [("n", "n", "d"), ("option", "option", ""),
                          ("l1_rho", "L1 rho", ".3e"), ("l1_v", "L1 v", ".3e"),
                          ("l1_p", "L1 P", ".3e"), ("l1_e", "L1 e", ".3e"),
                          ("contact_blip", "blip/p*", ".4f"), ("wall_s", "wall s", ".1f")]))
        print("\nshare of L1(rho) by part of the solution")
        print(table(sod, [("n", "n", "d"), ("option", "option", ""),
                          *[(f"share_{k}", k, ".2f") for k in
                            ("head", "fan", "tail", "contact", "shock", "states")]]))
    if square:
        print()
        print(table(square, [("n", "n", "d"), ("option", "option", ""),
                             ("l1_rho_rel", "L1 rho/<rho>", ".4f"),
                             ("l1_p_rel", "L1 P/p", ".4f"), ("max_p_dev", "max|P-p|/p", ".4f"),
                             ("shape_kept", "kept", ".3f"), ("wall_s", "wall s", ".1f")]))
    if gresho:
        print()
        print(table(gresho, [("n", "n", "d"), ("option", "option", ""),
                             ("l1_vphi", "L1 v_phi", ".4f"), ("kinetic_kept", "KE kept", ".3f"),
                             ("wall_s", "wall s", ".1f")]))
    path = write_json(args.name, {"machine": machine(), "window": WINDOW, "sod": sod,
                                  "square": square, "gresho": gresho})
    print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
