"""One run split over several devices (``jaxsph.shard``): time per step against the mesh's
size, on the 3-D box of ``bench_box3d.py``.

Each configuration runs in a fresh process, since the host device count is fixed when jax
starts (``XLA_FLAGS=--xla_force_host_platform_device_count=D``): a process of one device
(the plain run), and processes of D devices with meshes of 1..D of them. Every process
orders the particles by cell, prepares once, compiles a chunk of ``--steps`` steps for its
mesh and runs it ``--repeats`` times from the same state; it reports the median and how far
its final state lies from the one-device run's (written by the first process). Usage::

    python benchmarks/bench_shard.py [--n 32] [--devices 4] [--steps 10] [--repeats 5]
        [--row-chunk N]

Over more than one device the rows are taken at once (``jaxsph.shard.physics_for``: the
partitioner cannot split the row chunks' loop); the one-device runs keep the physics' row
chunks unless ``--row-chunk`` is given. Host devices share the machine's cores: on a CPU
this measures what the partitioning costs, not what more machines would give.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _common import machine, median, table, write_json


def child(n: int, mesh_size: int, steps: int, repeats: int, reference: str,
          row_chunk: int | None) -> dict:
    import jax
    import numpy as np
    from _common import compiled_chunk

    import jaxsph
    from jaxsph.shard import order_by_cell, particle_mesh, physics_for, placer

    kw = {} if row_chunk is None else {"row_chunk": row_chunk}
    scene = jaxsph.make_scene("uniform", dim=3, n=n, velocity_noise=0.05, **kw)
    mesh = particle_mesh(mesh_size) if len(jax.devices()) > 1 else None
    physics, params = physics_for(scene.physics, mesh), scene.params
    p = order_by_cell(scene.particles, physics)
    p, search, nbrs = jaxsph.prepare(p, params, physics)
    fn, state, nbrs, t_end, dt_min, compile_s = compiled_chunk(
        p, params, physics, steps, search, nbrs, place=placer(mesh, p.n),
        dispatch=False)  # one compiled loop on every mesh, as the driver runs a sharded run
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn(state, nbrs, params, t_end, dt_min)
        jax.block_until_ready(out)
        times.append(time.perf_counter() - t0)
    final, status = out[0], int(out[2])
    if status:
        raise RuntimeError(f"the chunk stopped with status {status}")
    pos = np.asarray(final.particles.position)
    vel = np.asarray(final.particles.velocity)
    ref = Path(reference)
    if ref.exists():
        r = np.load(ref)
        diff = float(max(np.abs(pos - r["position"]).max(), np.abs(vel - r["velocity"]).max()))
    else:
        np.savez(ref, position=pos, velocity=vel)
        diff = 0.0
    return {"particles": p.n, "host_devices": len(jax.devices()),
            "row_chunk": physics.row_chunk,
            "mesh": mesh_size if len(jax.devices()) > 1 else 0,
            "compile_s": compile_s, "s_per_step": median(times) / steps,
            "runs_s": times, "max_diff_vs_one_device": diff,
            "sharding": str(final.particles.position.sharding)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=32, help="particles per side")
    ap.add_argument("--devices", type=int, default=4)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--row-chunk", type=int, default=None, help="default: the physics'")
    ap.add_argument("--child", nargs=2, type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--reference", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child is not None:
        print("RESULT " + json.dumps(child(args.n, args.child[1], args.steps, args.repeats,
                                           args.reference, args.row_chunk)))
        return
    ref = str(Path(tempfile.mkdtemp()) / "one_device.npz")
    configs = [(1, 1)] + [(args.devices, m) for m in range(1, args.devices + 1)
                          if args.devices % m == 0]
    rows = []
    for devices, mesh in configs:
        env = dict(os.environ, JAX_PLATFORMS="cpu",
                   XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}")
        proc = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--child",
                               str(devices), str(mesh), "--n", str(args.n), "--steps",
                               str(args.steps), "--repeats", str(args.repeats),
                               "--reference", ref]
                              + ([] if args.row_chunk is None
                                 else ["--row-chunk", str(args.row_chunk)]),
                              capture_output=True, text=True, env=env)
        lines = [s for s in proc.stdout.splitlines() if s.startswith("RESULT ")]
        if proc.returncode or not lines:
            raise SystemExit(f"{devices} devices, mesh {mesh} failed:\n{proc.stderr[-3000:]}")
        rows.append(json.loads(lines[-1][len("RESULT "):]))
        print(f"done: {devices} host devices, mesh {mesh}: "
              f"{rows[-1]['s_per_step']:.3f} s/step", flush=True)
        write_json("shard", {"machine": machine(), "n": args.n, "steps": args.steps,
                             "rows": rows})
    base = rows[0]["s_per_step"]
    for r in rows:
        r["speedup"] = base / r["s_per_step"]
    cols = [("particles", "N", "d"), ("row_chunk", "chunk", "d"),
            ("host_devices", "host devices", "d"),
            ("mesh", "mesh", "d"), ("compile_s", "compile s", ".1f"),
            ("s_per_step", "s/step", ".3f"), ("speedup", "vs 1 device", ".2f"),
            ("max_diff_vs_one_device", "max |diff|", ".1e")]
    print(table(rows, cols))
    path = write_json("shard", {"machine": machine(), "n": args.n, "steps": args.steps,
                                "rows": rows})
    print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
