"""Neighbour lists on flows with a wide range of h: list slots, the slots the physics passes
run on, and whole-run wall time, with the compacted pairs (``compact=auto``, the default)
and without (``compact=off``, the list's own blocks).

Each case runs ``jaxsph.run`` on the scene's defaults (whole runs in this process: setup,
compiling and running, no persistent compilation cache), the two settings alternated within
each repeat (in turn first) so that they see the same machine load, after one warm-up run
(the process's first run pays JAX's start-up); reports medians over the repeats and the
ratio of the medians. ``real`` is the mean number of pairs inside each pair's own support at
the end of the run.

``--gradient`` also times ``jax.value_and_grad`` with respect to (alpha, beta) through 40
fixed steps of ``jaxsph.simulate`` (``checkpoint_every=8``) from a Sedov 64^2 blast at
t = 0.02 (its hot centre set in), each setting in a process of its own so that the peak
resident memory is its own; the second, compiled call is timed. Usage::

    python benchmarks/bench_neighbors.py [--repeats 3] [--only sedov noh] [--gradient]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from dataclasses import replace

from _common import RESULTS, machine, median, table, write_json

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


def gradient_one(mode: str) -> dict:
    """value_and_grad through 40 steps of a Sedov 64^2 blast, compacted (auto) or not."""
    import jax
    import jax.numpy as jnp

    scene = jaxsph.make_scene("sedov", n=64, t_end=0.02)
    settings = jaxsph.NeighborSettings(blast=True, skin=0.3, capacity_multiplier=2.0)
    res = jaxsph.run_particles(scene.particles, scene.params, scene.physics, 0.02,
                               neighbor=settings)
    search, nbrs, p = res.search, res.nbrs, res.final.particles
    if mode == "off":
        search = replace(search, compact=0)

    def loss(alpha, beta):
        params = jaxsph.Params(alpha, beta, scene.params.gamma)
        final, _ = jaxsph.simulate(p, params, scene.physics, search, nbrs, 40, fixed_dt=2e-5,
                                   checkpoint_every=8)
        return jnp.sum(final.particles.mass * jnp.sum(final.particles.velocity**2, axis=1))

    f = jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))
    t0 = time.perf_counter()
    jax.block_until_ready(f(1.0, 2.0))
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    value, grad = jax.block_until_ready(f(1.0, 2.0))
    second = time.perf_counter() - t0
    final, _ = jaxsph.simulate(p, scene.params, scene.physics, search, nbrs, 40, fixed_dt=2e-5)
    return {"compact": mode, "compacted": search.compact > 0, "first_call_s": first,
            "grad_s": second, "grad": [float(g) for g in grad], "value": float(value),
            "status": jaxsph.simulation_status(final, nbrs, search, scene.physics),
            "peak_rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6}


def gradient_rows() -> list[dict]:
    rows = []
    for mode in ("auto", "off"):
        out = subprocess.run([sys.executable, __file__, "--gradient-one", mode], check=True,
                             capture_output=True, text=True).stdout
        rows.append(json.loads(out.strip().splitlines()[-1]))
        print(f"  gradient {mode}: {rows[-1]['grad_s']:.1f} s, "
              f"{rows[-1]['peak_rss_gb']:.2f} GB", flush=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--only", nargs="*", default=None)
    ap.add_argument("--gradient", action="store_true")
    ap.add_argument("--gradient-one", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.gradient_one:
        print(json.dumps(gradient_one(args.gradient_one)))
        return
    grads = gradient_rows() if args.gradient else []
    rows = []
    cases = [(scene, n) for scene, n in CASES if not args.only or scene in args.only]
    if cases:
        jaxsph.run("sedov", n=16)  # warm-up: the process's first run pays JAX's start-up
    for scene, n in cases:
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
    # The cases not run this time keep their rows (and figures) from the last run's JSON.
    last = RESULTS / "neighbors.json"
    if last.exists():
        old = json.loads(last.read_text())
        done = {r["scene"] for r in rows}
        rows = [r for r in old.get("rows", []) if r["scene"] not in done] + rows
        grads = grads or old.get("gradient", [])
    print(table(rows, [("scene", "scene", ""), ("n", "n", "d"), ("compact", "compact", ""),
                       ("compacted", "compacted", ""), ("slots", "list slots", ".1f"),
                       ("force_slots", "force slots", ".1f"), ("real", "real", ".1f"),
                       ("force_over_real", "force/real", ".2f"), ("error", "L1", ".4g"),
                       ("wall_s", "wall s (median)", ".1f"), ("vs_off", "vs off", ".3f")]))
    if grads:
        print(table(grads, [("compact", "compact", ""), ("compacted", "compacted", ""),
                            ("grad_s", "value_and_grad s", ".2f"),
                            ("first_call_s", "first call s", ".1f"),
                            ("peak_rss_gb", "peak RSS GB", ".2f"), ("status", "status", "d")]))
    path = write_json("neighbors", {"machine": machine(), "repeats": args.repeats,
                                    "rows": rows, "gradient": grads})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
