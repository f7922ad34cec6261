"""Throughput on a 3-D periodic box of 32^3 particles (M4, h = 1.2 dx, ~58 neighbours).

Times the production step (a compiled chunk of leapfrog steps with the host-side checks)
in float64 and float32, for the default physics (grad-h, adaptive h: three Newton passes
over the neighbours per step) and for fixed h (one density pass). The lattice carries small
random velocities (5 % of the sound speed) so that the neighbour list is rebuilt now and
then, as in a real flow. Reports medians over repeats, and each row's speed-up over the
same case with the passes over all rows at once (``row_chunk=0``, the layout before row
chunks), measured in the same run. Each case runs with the ``jax.numpy`` passes
(``Physics.pair_kernels="xla"``) and with the native ones (``"native"``, grad-h only;
:mod:`jaxsph.native`). The chunk runs as the driver runs it
(:func:`jaxsph.integrate.compile_chunk`: at these sizes one compiled step dispatched from the
host per step); ``--loop`` also times each case as one compiled loop (``lax.scan``, the form
before), and ``x loop`` is the loop's time over this row's.

All the cases of one ``--n`` are compiled first, then timed in rounds: each round runs every
case once, in an order turned by one case a round, so that a change in the machine's speed
(it is shared) falls on every case alike. ``f32 / f64`` is a float32 row's speed over the
float64 row of the same case: the median over the rounds of the two runs' ratio within a
round. On a GPU (or any device but the CPU) the ``native`` cases are left out, with a line
saying so: they are CPU code. Usage::

    python benchmarks/bench_box3d.py [--n 32 64] [--steps 10] [--repeats 5]
        [--chunks 0 1024] [--pair-kernels xla native] [--loop]
"""

from __future__ import annotations

import argparse

import jax
from _common import ChunkRunner, compiled_chunk, machine, median, table, write_json

import jaxsph
from jaxsph.neighbors import list_stats


def setup(n: int, steps: int, precision: str, label: str, row_chunk, dispatch=None,
          pair_kernels: str = "xla", **physics_kw) -> dict:
    """One case compiled, with its runner (:class:`ChunkRunner`) and its row's fixed
    fields."""
    scene = jaxsph.make_scene("uniform", dim=3, n=n, velocity_noise=0.05, **physics_kw)
    physics = scene.physics.replace(precision=precision, pair_kernels=pair_kernels)
    if row_chunk is not None:  # None: the default
        physics = physics.replace(row_chunk=row_chunk)
    row_chunk = physics.row_chunk
    params = scene.params.astype(physics.dtype)
    p, search, nbrs = jaxsph.prepare(scene.particles, params, physics)
    compiled, state, nbrs, t_end, dt_min, compile_s = compiled_chunk(
        p, params, physics, steps, search, nbrs, dispatch=dispatch)
    runner = ChunkRunner(compiled, state, nbrs, params, t_end, dt_min, steps, physics, search,
                         dispatch)
    info = list_stats(search, nbrs, p.smoothing_length)
    row = {"case": label, "pair_kernels": pair_kernels, "precision": precision,
           "row_chunk": row_chunk, "chunk_form": "loop" if dispatch is False else "driver",
           "particles": p.n, "neighbours": info["real_mean"], "slots": info["slots"],
           "compile_s": compile_s, "runs_s": []}
    return {"row": row, "runner": runner, "steps": steps}


def finish(case: dict) -> dict:
    """The row of a timed case: medians of its runs."""
    row, steps = case["row"], case["steps"]
    per_step = median(row["runs_s"]) / steps
    row.update(s_per_step=per_step, steps_per_s=1.0 / per_step,
               particle_steps_per_s=row["particles"] / per_step,
               pairs_per_s=row["particles"] * row["neighbours"] / per_step,
               reallocations=case["runner"].grown, builds=case["runner"].builds)
    return row


def timed_rounds(cases: list[dict], repeats: int) -> None:
    """``repeats`` rounds, each running every case once, the order turned by one a round."""
    for r in range(repeats):
        k = r % len(cases)
        for case in cases[k:] + cases[:k]:
            case["row"]["runs_s"].append(case["runner"].run())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, nargs="+", default=[32])
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--chunks", type=int, nargs="+", default=[0, 1024],
                    help="row_chunk values to compare (0: all rows at once)")
    ap.add_argument("--fixed-h", action="store_true", help="also the fixed-h case")
    ap.add_argument("--pair-kernels", nargs="+", default=["xla", "native"],
                    choices=["xla", "native"],
                    help="Physics.pair_kernels values to time (native: row_chunk is unused, "
                         "so only the default is run)")
    ap.add_argument("--loop", action="store_true",
                    help="also each case as one compiled loop of steps (lax.scan), against "
                         "the driver's form (steps dispatched from the host at this size)")
    args = ap.parse_args()
    backend = jax.default_backend()
    if backend != "cpu" and "native" in args.pair_kernels:
        # the native passes are CPU code (an FFI target for the host only)
        print(f"native: not run, the passes are CPU code and the device is {backend}",
              flush=True)
        args.pair_kernels = [pk for pk in args.pair_kernels if pk != "native"]
    rows = []
    cases = [("gradh, adaptive h", {})]
    if args.fixed_h:
        cases.append(("fixed h", {"formulation": "averaged", "adaptive_h": False}))
    for n in args.n:
        built = []
        for label, kw in cases:
            for precision in ("f64", "f32"):
                runs = [(pk, chunk) for pk in args.pair_kernels
                        for chunk in (args.chunks if pk == "xla" else [None])
                        if not (pk == "native" and kw)]  # native: grad-h only
                for pk, chunk in runs:
                    for dispatch in ([False] if args.loop else []) + [None]:
                        built.append(setup(n, args.steps, precision, label, chunk, dispatch,
                                           pair_kernels=pk, **kw))
                        print(f"compiled: {n}^3 {label} {pk} {precision} row_chunk={chunk}",
                              flush=True)
        timed_rounds(built, args.repeats)
        new = [finish(c) for c in built]
        by_key = {(r["case"], r["pair_kernels"], r["row_chunk"], r["chunk_form"],
                   r["precision"]): r for r in new}
        for r in new:
            key = (r["case"], r["pair_kernels"], r["row_chunk"], r["chunk_form"])
            base = next(x for x in new if (x["case"], x["precision"]) ==
                        (r["case"], r["precision"]))  # the first row of its case
            r["speedup"] = base["s_per_step"] / r["s_per_step"]
            loop = by_key.get(key[:3] + ("loop", r["precision"]))
            r["x_loop"] = loop["s_per_step"] / r["s_per_step"] if loop else 1.0
            f64 = by_key.get(key + ("f64",))
            r["f32_over_f64"] = (median([a / b for a, b in zip(f64["runs_s"], r["runs_s"],
                                                                strict=True)])
                                 if r["precision"] == "f32" and f64 else None)
            print(f"done: {n}^3 {r['case']} {r['pair_kernels']} {r['precision']} "
                  f"row_chunk={r['row_chunk']} {r['chunk_form']}: "
                  f"{r['s_per_step']:.3f} s/step", flush=True)
        rows.extend(new)
        write_json("box3d", {"machine": machine(), "n_side": args.n, "steps": args.steps,
                             "repeats": args.repeats, "rows": rows})
    cols = [("case", "case", ""), ("pair_kernels", "pairs", ""), ("precision", "prec", ""),
            ("row_chunk", "chunk", "d"),
            ("chunk_form", "form", ""),
            ("particles", "N", "d"),
            ("neighbours", "nbrs in 2h", ".1f"), ("slots", "list slots", ".1f"),
            ("s_per_step", "s/step", ".3f"), ("steps_per_s", "steps/s", ".2f"),
            ("particle_steps_per_s", "particle-steps/s", ".3e"),
            ("pairs_per_s", "pairs/s", ".3e"), ("speedup", "x first row", ".2f"),
            ("x_loop", "x loop", ".2f"), ("f32_over_f64", "f32 / f64", ".2f"),
            ("compile_s", "compile s", ".1f")]
    print(table(rows, cols))
    print("(the peers on the same box: python benchmarks/peers/box3d.py)")
    path = write_json("box3d", {"machine": machine(), "n_side": args.n, "steps": args.steps,
                                "repeats": args.repeats, "rows": rows})
    print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
