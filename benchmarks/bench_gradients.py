"""Cost of a gradient against the forward run: time and peak memory, by step count.

For each case (flow, particles, steps, checkpoint layout, h-solve adjoint) a fresh process runs
the loss forward and ``jax.value_and_grad`` of it with respect to (alpha, beta), each compiled
first and then timed (median of ``--repeats``), and reports the wall times, their ratio and the
peak RSS after each (the process's high-water mark, so the second includes the first;
``--repeats 0``: one call each, for long cases whose memory is the question, its time including
the compile). Flows: ``sod`` (1-D, ``--sod-n`` particles in the tube, fixed dt 2e-4) and
``lattice`` (the ``uniform`` scene in 2-D, ``--lattice-n``^2 particles, with its seeded
velocity noise 0.05, fixed dt 1e-3). Layouts: ``chunks`` (``checkpoint_every`` = about
sqrt(steps)), ``nested`` (chunks of about steps^(2/3), inside them chunks of about steps^(1/3),
each step checkpointed) and ``none``. Adjoints of the h solve: ``implicit`` (the engine's) and
``unrolled`` (the Newton steps differentiated). The loss is the mean square density at the end
plus the kinetic energy. Prints a table and writes ``results/gradients.json`` (``--name``). Usage::

    python benchmarks/bench_gradients.py [--steps 100 1000] [--flows sod lattice]
        [--layouts chunks nested] [--adjoints implicit unrolled] [--modes reverse forward]
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time

from _common import machine, median, table, write_json


def layout(name: str, steps: int):
    if name == "none":
        return None
    if name == "chunks":
        return max(1, round(math.sqrt(steps)))
    outer = max(1, round(steps ** (2 / 3)))
    inner = max(1, min(outer, round(steps ** (1 / 3))))
    return (outer, inner, 1)


def case(args) -> dict:
    import resource

    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    import jaxsph
    import jaxsph.physics.density as density
    from jaxsph.tuning import forward_value_and_grad

    density.IMPLICIT = args.adjoint == "implicit"
    if args.flow == "sod":
        scene = jaxsph.make_scene("sod", n=args.n)
        dt = 2e-4
    else:
        scene = jaxsph.make_scene("uniform", dim=2, n=args.n, velocity_noise=0.05)
        dt = 1e-3
    p, search, nbrs = jaxsph.prepare(scene.particles, scene.params, scene.physics)
    ck = layout(args.layout, args.steps) if args.mode == "reverse" else None

    def loss(u):
        params = jaxsph.Params(u["alpha"], u["beta"], scene.params.gamma)
        final, _ = jaxsph.simulate(p, params, scene.physics, search, nbrs, args.steps,
                                   fixed_dt=dt, checkpoint_every=ck)
        q = final.particles
        return (jnp.mean(final.derivs.density ** 2)
                + 0.5 * jnp.sum(q.mass[:, None] * q.velocity ** 2))

    x = {"alpha": jnp.asarray(1.0), "beta": jnp.asarray(2.0)}

    def timed(fn):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(x))
        compile_s = time.perf_counter() - t0
        if args.repeats == 0:  # the first call alone: its wall includes the compile
            return compile_s, compile_s
        walls = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(x))
            walls.append(time.perf_counter() - t0)
        return median(walls), compile_s

    fwd_s, fwd_c = timed(jax.jit(loss))
    rss_fwd = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6
    grad_of = jax.value_and_grad if args.mode == "reverse" else forward_value_and_grad
    grad_s, grad_c = timed(jax.jit(grad_of(loss)))
    rss_grad = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6
    return {"flow": args.flow, "particles": int(p.position.shape[0]), "steps": args.steps,
            "mode": args.mode, "layout": args.layout if args.mode == "reverse" else "-",
            "checkpoint_every": ck, "adjoint": args.adjoint,
            "forward_s": fwd_s, "grad_s": grad_s, "ratio": grad_s / fwd_s,
            "forward_compile_s": fwd_c, "grad_compile_s": grad_c,
            "peak_rss_forward_gb": rss_fwd, "peak_rss_grad_gb": rss_grad}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, nargs="+", default=[100, 1000])
    ap.add_argument("--flows", nargs="+", default=["sod", "lattice"])
    ap.add_argument("--layouts", nargs="+", default=["chunks", "nested"],
                    choices=["none", "chunks", "nested"])
    ap.add_argument("--adjoints", nargs="+", default=["implicit", "unrolled"],
                    choices=["implicit", "unrolled"])
    ap.add_argument("--modes", nargs="+", default=["reverse", "forward"],
                    choices=["reverse", "forward"])
    ap.add_argument("--sod-n", type=int, default=360)
    ap.add_argument("--lattice-n", type=int, default=32)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--name", default="gradients", help="results/NAME.json")
    ap.add_argument("--case", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--flow", help=argparse.SUPPRESS)
    ap.add_argument("--n", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--layout", help=argparse.SUPPRESS)
    ap.add_argument("--adjoint", help=argparse.SUPPRESS)
    ap.add_argument("--mode", default="reverse", help=argparse.SUPPRESS)
    ap.add_argument("--one-steps", type=int, dest="steps_one", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.case:
        args.steps = args.steps_one
        print("RESULT " + json.dumps(case(args)), flush=True)
        return
    rows = []
    for flow in args.flows:
        n = args.sod_n if flow == "sod" else args.lattice_n
        for steps in args.steps:
            for mode in args.modes:
                for lay in args.layouts if mode == "reverse" else args.layouts[:1]:
                    for adj in args.adjoints:
                        cmd = [sys.executable, __file__, "--case", "--flow", flow, "--n",
                               str(n), "--one-steps", str(steps), "--layout", lay,
                               "--adjoint", adj, "--mode", mode,
                               "--repeats", str(args.repeats)]
                        proc = subprocess.run(cmd, capture_output=True, text=True)
                        line = [x for x in proc.stdout.splitlines() if x.startswith("RESULT ")]
                        if proc.returncode or not line:
                            row = {"flow": flow, "steps": steps, "mode": mode, "layout": lay,
                                   "adjoint": adj,
                                   "error": (proc.stderr.strip().splitlines() or ["?"])[-1]}
                        else:
                            row = json.loads(line[0][7:])
                        rows.append(row)
                        print(row, flush=True)
    ok = [r for r in rows if "error" not in r]
    print(table(ok, [("flow", "flow", ""), ("particles", "n", ""), ("steps", "steps", ""),
                     ("mode", "mode", ""), ("layout", "checkpoints", ""),
                     ("adjoint", "h adjoint", ""),
                     ("forward_s", "forward s", ".2f"), ("grad_s", "value_and_grad s", ".2f"),
                     ("ratio", "ratio", ".2f"), ("peak_rss_forward_gb", "RSS fwd GB", ".2f"),
                     ("peak_rss_grad_gb", "RSS grad GB", ".2f")]))
    for r in rows:
        if "error" in r:
            print(f"failed: {r}")
    path = write_json(args.name, {"machine": machine(), "args": vars(args), "rows": rows})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
