"""What each physics option costs to compile and to run: a scene compiles only its terms.

For one flow (default: a 2-D periodic lattice of n^2 particles carrying small random
velocities, 5 % of the sound speed, as ``bench_box3d.py`` does in 3-D; one h scale, so that
the repeated chunks need no re-allocation of the list)
and a ladder of physics from the simplest (no viscosity, fixed h, the averaged kernel) to
the fullest (grad-h with its h solve, viscosity with the Balsara switch, the conductivity,
the integral gradients), then the per-particle alpha switches (mm97, cd10) in Balsara's
place, reports:

- the equations in one step's jaxpr (nested ones included; :mod:`jaxsph.introspect`) and
  how many sit under each optional term's name scope,
- the compile time of a chunk of steps (lower + compile, one process, no cache),
- the step time (median over repeated chunks, after the compile).

Writes ``benchmarks/results/compile.json`` and prints the table. Usage::

    python benchmarks/bench_compile.py [--scene uniform] [--n 96] [--steps 20] [--repeats 5]
"""

from __future__ import annotations

import argparse
import time

import jax
from _common import compiled_chunk, machine, median, table, write_json

import jaxsph
from jaxsph.introspect import TERM_SCOPES, count_equations, scopes, step_jaxpr

LADDER = [
    ("simplest: fixed h, no viscosity", {"formulation": "averaged", "adaptive_h": False,
                                         "viscosity": None}),
    ("fixed h, viscosity", {"formulation": "averaged", "adaptive_h": False}),
    ("default: grad-h, viscosity", {}),
    ("+ conductivity", {"conductivity": "price2008"}),
    ("+ Balsara switch", {"conductivity": "price2008", "viscosity_switch": "balsara"}),
    ("fullest: + IAD gradients", {"conductivity": "price2008", "viscosity_switch": "balsara",
                                  "gradient": "iad"}),
    # The per-particle alpha switches in Balsara's place (one more field in the state).
    # cd10 runs with its floor at 1: at the default 0.1 the noisy lattice loses its order
    # within 40 steps (as with alpha = 0.1 and no switch) and its lists overflow again and
    # again; the switch's work is the same at any floor (alpha_min is a traced parameter).
    ("+ conductivity, mm97 switch", {"conductivity": "price2008", "viscosity_switch": "mm97"}),
    ("+ conductivity, cd10 switch", {"conductivity": "price2008", "viscosity_switch": "cd10",
                                     "alpha_min": 1.0}),
    ("+ conductivity, cd10, IAD", {"conductivity": "price2008", "viscosity_switch": "cd10",
                                   "alpha_min": 1.0, "gradient": "iad"}),
]


def measure(scene_name: str, n: int, steps: int, repeats: int, label: str, kw: dict) -> dict:
    extra = {"dim": 2, "velocity_noise": 0.05} if scene_name == "uniform" else {}
    scene = jaxsph.make_scene(scene_name, n=n, **extra, **kw)
    physics, params = scene.physics, scene.params
    jaxpr, *_ = step_jaxpr(scene.particles, params, physics)
    counts = scopes(jaxpr)
    compiled, state, nbrs, t_end, dt_min, compile_s = compiled_chunk(
        scene.particles, params, physics, steps)
    times, reallocations = [], 0
    s, nb = state, nbrs
    while len(times) < repeats:
        t0 = time.perf_counter()
        out, nb_out, status, *_ = compiled(s, nb, params, t_end, dt_min)
        jax.block_until_ready(out)
        if int(status) == 0:
            times.append(time.perf_counter() - t0)
            s, nb = out, nb_out
            continue
        # A full buffer (the list's sizes follow h, which settles in the first steps): the
        # returned state is the last good one; re-allocate there, as the driver would, and
        # recompile (neither is timed).
        if int(status) != 2 or reallocations >= 3:
            raise RuntimeError(f"{label}: the benchmark run raised status {int(status)}")
        reallocations += 1
        compiled, s, nb, *_ = compiled_chunk(out.particles, params, physics, steps)
    return {"case": label, "options": kw, "particles": scene.particles.n,
            "equations": count_equations(jaxpr),
            **{f"eq_{k}": counts[k] for k in TERM_SCOPES},
            "compile_s": compile_s, "s_per_step": median(times) / steps,
            "runs_s": times, "reallocations": reallocations}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scene", default="uniform")
    ap.add_argument("--n", type=int, default=96)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    rows = []
    for label, kw in LADDER:
        rows.append(measure(args.scene, args.n, args.steps, args.repeats, label, kw))
        print(f"done: {label}", flush=True)
    cols = [("case", "physics", ""), ("particles", "N", "d"), ("equations", "step eqns", "d"),
            *[(f"eq_{k}", k, "d") for k in TERM_SCOPES],
            ("compile_s", "compile s", ".2f"), ("s_per_step", "s/step", ".4f")]
    print(table(rows, cols))
    path = write_json("compile", {"machine": machine(), "scene": args.scene, "n": args.n,
                                  "steps": args.steps, "repeats": args.repeats,
                                  "rows": rows})
    print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
