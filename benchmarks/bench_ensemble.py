"""Per-member time of a batched ensemble against a loop of jitted single runs.

Sod (1-D, gamma 1.4) at about 400 particles, a fixed step, alpha spread over [0.2, 2]
with beta = 2 alpha. Three ways, in one process, each compiled before it is timed:

- loop: ``jax.jit`` of one :func:`jaxsph.simulate` run, called once per member;
- vmap: ``jax.jit(jax.vmap(...))`` of the same function (each member's neighbour update
  is a ``lax.cond`` that vmap turns into a ``select``: every list is built every step);
- ensemble: :func:`jaxsph.simulate_ensemble`, one rebuild decision for the batch.

Reports the median per-member wall time of ``--repeats`` runs of each, and the speed-ups
over the loop. Usage::

    python benchmarks/bench_ensemble.py [--members 64 256] [--n 405] [--steps 200]
        [--repeats 3] [--loop-members 16] [--vmap-max 64]
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np
from _common import machine, table, write_json

import jaxsph
from jaxsph.batch import batch_lists, stack
from jaxsph.scenes.base import make_scene


def _timed(fn, *args, repeats):
    jax.block_until_ready(fn(*args))  # compiled and warm
    walls = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        walls.append(time.perf_counter() - t0)
    return float(np.median(walls)), walls


def measure(scene, m: int, args) -> dict:
    """One row: ``m`` members, the loop (its first ``--loop-members``), vmap and ensemble."""
    physics = scene.physics
    gamma = float(scene.params.gamma)
    params = [jaxsph.Params.create(alpha=a, beta=2 * a, gamma=gamma)
              for a in np.linspace(0.2, 2.0, m)]
    batch, search, nbrs_b = batch_lists([scene.particles] * m, params, physics)
    params_b = stack(params)
    one = jax.tree.map(lambda x: x[0], (batch, nbrs_b))

    def single(p, q, nb):
        return jaxsph.simulate(p, q, physics, search, nb, args.steps, fixed_dt=args.dt)[0]

    loop_fn = jax.jit(single)
    k = min(args.loop_members, m)

    def loop():
        return [loop_fn(one[0], jax.tree.map(lambda x, i=i: x[i], params_b), one[1])
                for i in range(k)]

    loop_s, _ = _timed(loop, repeats=args.repeats)
    per_loop = loop_s / k
    ens_fn = jax.jit(lambda p, q, nb: jaxsph.simulate_ensemble(
        p, q, physics, search, nb, args.steps, fixed_dt=args.dt)[0])
    ens_s, _ = _timed(ens_fn, batch, params_b, nbrs_b, repeats=args.repeats)
    row = {"members": m, "n": args.n, "steps": args.steps,
           "loop_ms_per_member": 1e3 * per_loop,
           "ensemble_ms_per_member": 1e3 * ens_s / m,
           "ensemble_speedup": per_loop / (ens_s / m)}
    if m <= args.vmap_max:
        vm_fn = jax.jit(jax.vmap(single))
        vm_s, _ = _timed(vm_fn, batch, params_b, nbrs_b, repeats=args.repeats)
        row["vmap_ms_per_member"] = 1e3 * vm_s / m
        row["vmap_speedup"] = per_loop / (vm_s / m)
    # Same answers: the batched program's first member against its single run.
    a = np.asarray(ens_fn(batch, params_b, nbrs_b).particles.position[0])
    b = np.asarray(loop_fn(one[0], jax.tree.map(lambda x: x[0], params_b),
                           one[1]).particles.position)
    row["max_position_difference"] = float(np.max(np.abs(a - b)))
    print(row, flush=True)
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--members", type=int, nargs="+", default=[64, 256])
    ap.add_argument("--n", type=int, default=405)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--dt", type=float, default=4e-4)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--loop-members", type=int, default=16,
                    help="members timed in the loop (its per-member time does not depend on M)")
    ap.add_argument("--vmap-max", type=int, default=64,
                    help="time the plain vmap only up to this many members (0: never)")
    args = ap.parse_args()
    scene = make_scene("sod", n=args.n)
    rows = [measure(scene, m, args) for m in args.members]
    cols = [("members", "members", ""), ("loop_ms_per_member", "loop ms/member", ".1f"),
            ("vmap_ms_per_member", "vmap ms/member", ".1f"),
            ("ensemble_ms_per_member", "ensemble ms/member", ".1f"),
            ("ensemble_speedup", "ensemble / loop", ".2f"), ("vmap_speedup", "vmap / loop", ".2f")]
    cols = [c for c in cols if all(c[0] in r for r in rows)]
    print(table(rows, cols))
    path = write_json("ensemble", {"machine": machine(), "rows": rows, "args": vars(args)})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
