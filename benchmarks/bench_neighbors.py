"""Neighbour lists on flows with a wide range of h: list slots, the slots the physics passes
run on, and whole-run wall time, with the compacted pairs (``compact=auto``, the default)
and without (``compact=off``, the list's own blocks).

Each case runs ``jaxsph.run`` on the scene's defaults (whole runs in this process: setup,
compiling and running, no persistent compilation cache), the two settings alternated within
each repeat (in turn first) so that they see the same machine load, after one warm-up run
(the process's first run pays JAX's start-up); reports medians over the repeats and the
ratio of the medians. ``real`` is the mean number of pairs inside each pair's own support at
the end of the run. Usage::

    python benchmarks/bench_neighbors.py [--repeats 3] [--only sedov noh]
"""

from __future__ import annotations

import argparse
import time

from _common import machine, median, table, write_json

import jaxsph

CASES = [("sedov", 104), ("noh", 100), ("gresho", 32)]


def one(scene: str, n: int, compact: str) -> dict:
    t0 = time.perf_counter()
    res = jaxsph.run(scene, n=n, compact=compact)
    wall = time.perf_counter() - t0
    s = res.summary
    nb = s["neighbors"]
    m = s["metrics"]
    err = m.get("l1_rel_rho", m.get("l1_v_phi"))
    return {"wall_s": wall, "steps": s["steps"], "slots": nb["slots"],
            "force_slots": nb["force_slots"], "real": nb["real_mean"],
            "listed": nb["listed_mean"], "compact": nb["compact"], "error": err,
            "builds": nb["list_builds"]}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--only", nargs="*", default=None)
    args = ap.parse_args()
    rows = []
    jaxsph.run("sedov", n=16)  # warm-up: the process's first run pays JAX's own start-up
    for scene, n in CASES:
        if args.only and scene not in args.only:
            continue
        runs = {"auto": [], "off": []}
        for rep in range(args.repeats):
            for mode in (("auto", "off") if rep % 2 == 0 else ("off", "auto")):
                runs[mode].append(one(scene, n, mode))
                print(f"  {scene} {n} {mode}: {runs[mode][-1]['wall_s']:.1f} s", flush=True)
        walls = {k: median([r["wall_s"] for r in v]) for k, v in runs.items()}
        for mode, rs in runs.items():
            last = rs[-1]
            rows.append({"scene": scene, "n": n, "compact": mode, "wall_s": walls[mode],
                         "walls": [r["wall_s"] for r in rs],
                         "vs_off": walls[mode] / walls["off"], "slots": last["slots"],
                         "force_slots": last["force_slots"], "real": last["real"],
                         "listed": last["listed"],
                         "force_over_real": last["force_slots"] / last["real"],
                         "error": last["error"], "steps": last["steps"],
                         "builds": last["builds"], "compacted": last["compact"] > 0})
    print(table(rows, [("scene", "scene", ""), ("n", "n", "d"), ("compact", "compact", ""),
                       ("compacted", "compacted", ""), ("slots", "list slots", ".1f"),
                       ("force_slots", "force slots", ".1f"), ("real", "real", ".1f"),
                       ("force_over_real", "force/real", ".2f"), ("error", "L1", ".4g"),
                       ("wall_s", "wall s (median)", ".1f"), ("vs_off", "vs off", ".3f")]))
    path = write_json("neighbors", {"machine": machine(), "repeats": args.repeats,
                                    "rows": rows})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
