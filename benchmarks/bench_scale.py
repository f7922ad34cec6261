"""Memory and time against N: the 3-D periodic box of ``bench_box3d.py`` from 10^4 to 10^6
particles, each size in a fresh process so that its peak resident memory is its own.

Each process builds the lattice with random velocities (5 % of the sound speed), prepares
it (the host allocation of the neighbour list and the h solve), compiles a chunk of
``--steps`` leapfrog steps and runs it ``--repeats`` times. It reports the peak RSS
(``getrusage``: the largest the process ever was, allocation included), that over N, and the
median time per particle-step. Usage::

    python benchmarks/bench_scale.py [--sides 22 46 100] [--steps 5] [--repeats 3]
        [--row-chunk N] [--precision f64]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from _common import machine, median, table, write_json


def child(side: int, steps: int, repeats: int, row_chunk: int | None, precision: str) -> dict:
    import resource

    from _common import compiled_chunk, time_chunks

    import jaxsph
    from jaxsph.neighbors import list_stats

    t0 = time.perf_counter()
    kw = {} if row_chunk is None else {"row_chunk": row_chunk}
    scene = jaxsph.make_scene("uniform", dim=3, n=side, velocity_noise=0.05, **kw)
    physics = scene.physics.replace(precision=precision)
    params = scene.params.astype(physics.dtype)
    p, search, nbrs = jaxsph.prepare(scene.particles, params, physics)
    prepare_s = time.perf_counter() - t0
    rss_prepare = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    compiled, state, nbrs, t_end, dt_min, compile_s = compiled_chunk(p, params, physics,
                                                                     steps, search, nbrs)
    times, s, nb, grown = time_chunks(compiled, state, nbrs, params, t_end, dt_min,
                                      repeats, steps, physics, search)
    info = list_stats(search, nbrs, p.smoothing_length)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    per_step = median(times) / steps
    return {"side": side, "particles": p.n, "precision": precision,
            "row_chunk": physics.row_chunk,
            "slots": info["slots"], "neighbours": info["real_mean"],
            "builds": int(nb.builds - nbrs.builds) if not grown else None,
            "reallocations": grown, "prepare_s": prepare_s,
            "compile_s": compile_s, "s_per_step": per_step,
            "us_per_particle_step": 1e6 * per_step / p.n, "peak_rss_bytes": rss,
            "rss_after_prepare_bytes": rss_prepare, "bytes_per_particle": rss / p.n,
            "runs_s": times}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sides", type=int, nargs="+", default=[22, 46, 100])
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--row-chunk", type=int, default=None, help="default: the physics'")
    ap.add_argument("--precision", default="f64")
    ap.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child is not None:
        print(json.dumps(child(args.child, args.steps, args.repeats, args.row_chunk,
                               args.precision)))
        return
    rows = []
    for side in args.sides:
        proc = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--child",
                               str(side), "--steps", str(args.steps), "--repeats",
                               str(args.repeats), "--precision", args.precision]
                              + ([] if args.row_chunk is None
                                 else ["--row-chunk", str(args.row_chunk)]),
                              capture_output=True, text=True)
        if proc.returncode != 0:
            print(f"{side}^3 failed:\n{proc.stderr[-2000:]}", flush=True)
            rows.append({"side": side, "particles": side**3, "failed": proc.stderr[-2000:]})
        else:
            rows.append(json.loads(proc.stdout.strip().splitlines()[-1]))
            r = rows[-1]
            print(f"done: {side}^3: {r['peak_rss_bytes'] / 2**30:.2f} GiB peak, "
                  f"{r['us_per_particle_step']:.2f} us/particle-step", flush=True)
        write_json("scale", {"machine": machine(), "steps": args.steps, "rows": rows})
    for r in rows:
        if "peak_rss_bytes" in r:
            r["peak_gib"] = r["peak_rss_bytes"] / 2**30
            r["kib_per_particle"] = r["bytes_per_particle"] / 1024
    cols = [("particles", "N", "d"), ("precision", "prec", ""), ("row_chunk", "chunk", "d"),
            ("slots", "slots", ".0f"), ("builds", "rebuilds", "d"),
            ("prepare_s", "prepare s", ".1f"), ("compile_s", "compile s", ".1f"),
            ("s_per_step", "s/step", ".3f"), ("us_per_particle_step", "us/particle-step", ".2f"),
            ("peak_gib", "peak RSS GiB", ".2f"), ("kib_per_particle", "KiB/particle", ".2f")]
    print(table(rows, cols))
    path = write_json("scale", {"machine": machine(), "steps": args.steps, "rows": rows})
    print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
