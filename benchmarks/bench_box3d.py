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
before), and ``x loop`` is the loop's time over this row's. Usage::

    python benchmarks/bench_box3d.py [--n 32 64] [--steps 10] [--repeats 5]
        [--chunks 0 1024] [--pair-kernels xla native] [--loop]
"""

from __future__ import annotations

import argparse

from _common import compiled_chunk, machine, median, table, time_chunks, write_json

import jaxsph
from jaxsph.neighbors import list_stats


def measure(n: int, steps: int, repeats: int, precision: str, label: str, row_chunk,
            dispatch=None, pair_kernels: str = "xla", **physics_kw):
    scene = jaxsph.make_scene("uniform", dim=3, n=n, velocity_noise=0.05, **physics_kw)
    physics = scene.physics.replace(precision=precision, pair_kernels=pair_kernels)
    if row_chunk is not None:  # None: the default
        physics = physics.replace(row_chunk=row_chunk)
    row_chunk = physics.row_chunk
    params = scene.params.astype(physics.dtype)
    p, search, nbrs = jaxsph.prepare(scene.particles, params, physics)
    compiled, state, nbrs, t_end, dt_min, compile_s = compiled_chunk(
        p, params, physics, steps, search, nbrs, dispatch=dispatch)
    times, s, nb, grown = time_chunks(compiled, state, nbrs, params, t_end, dt_min,
                                      repeats, steps, physics, search, dispatch=dispatch)
    per_step = median(times) / steps
    count = p.n
    info = list_stats(search, nbrs, p.smoothing_length)
    k = info["real_mean"]
    return {"case": label, "pair_kernels": pair_kernels, "precision": precision,
            "row_chunk": row_chunk,
            "chunk_form": "loop" if dispatch is False else "driver", "particles": count,
            "neighbours": k, "slots": info["slots"], "s_per_step": per_step,
            "steps_per_s": 1.0 / per_step, "particle_steps_per_s": count / per_step,
            "pairs_per_s": count * k / per_step, "compile_s": compile_s,
            "reallocations": grown, "runs_s": times}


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
    rows = []
    cases = [("gradh, adaptive h", {})]
    if args.fixed_h:
        cases.append(("fixed h", {"formulation": "averaged", "adaptive_h": False}))
    for n in args.n:
        for label, kw in cases:
            for precision in ("f64", "f32"):
                base = None
                runs = [(pk, chunk) for pk in args.pair_kernels
                        for chunk in (args.chunks if pk == "xla" else [None])
                        if not (pk == "native" and kw)]  # native: grad-h only
                for pk, chunk in runs:
                    loop = None
                    for dispatch in ([False] if args.loop else []) + [None]:
                        row = measure(n, args.steps, args.repeats, precision, label, chunk,
                                      dispatch, pair_kernels=pk, **kw)
                        base = base or row["s_per_step"]
                        row["speedup"] = base / row["s_per_step"]
                        loop = loop or row["s_per_step"]
                        row["x_loop"] = loop / row["s_per_step"]
                        rows.append(row)
                        print(f"done: {n}^3 {label} {pk} {precision} row_chunk={chunk} "
                              f"{row['chunk_form']}: {row['s_per_step']:.3f} s/step", flush=True)
                    write_json("box3d", {"machine": machine(), "n_side": args.n,
                                         "steps": args.steps, "repeats": args.repeats,
                                         "rows": rows})
    cols = [("case", "case", ""), ("pair_kernels", "pairs", ""), ("precision", "prec", ""),
            ("row_chunk", "chunk", "d"),
            ("chunk_form", "form", ""),
            ("particles", "N", "d"),
            ("neighbours", "nbrs in 2h", ".1f"), ("slots", "list slots", ".1f"),
            ("s_per_step", "s/step", ".3f"), ("steps_per_s", "steps/s", ".2f"),
            ("particle_steps_per_s", "particle-steps/s", ".3e"),
            ("pairs_per_s", "pairs/s", ".3e"), ("speedup", "x first row", ".2f"),
            ("x_loop", "x loop", ".2f"),
            ("compile_s", "compile s", ".1f")]
    print(table(rows, cols))
    print("(the peers on the same box: python benchmarks/peers/box3d.py)")
    path = write_json("box3d", {"machine": machine(), "n_side": args.n, "steps": args.steps,
                                "repeats": args.repeats, "rows": rows})
    print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
