"""Per-member time of a batched ensemble against a loop of jitted single runs.

Two flows, in one process, each way compiled before it is timed:

- ``sod``: 1-D Sod (gamma 1.4, about 400 particles in the tube, 810 in the mirrored box),
  ``--steps`` steps of a fixed ``--dt``, alpha spread over [0.2, 2] with beta = 2 alpha;
- ``kh``: the 2-D Kelvin-Helmholtz scene at ``--kh-n`` (4096 particles at the default 64), its
  seeded mode's amplitude spread over [0.005, 0.02], ``--kh-steps`` steps.

Two levels. ``pure``: three ways to run the members with the pure functions:

- loop: ``jax.jit`` of one :func:`jaxsph.simulate` run, called once per member (the first
  ``--loop-members`` are timed; the time per member does not depend on their number);
- vmap: ``jax.jit(jax.vmap(...))`` of the same function (each member's neighbour update is
  a ``lax.cond`` that vmap turns into a ``select``: every list is built every step);
- ensemble: :func:`jaxsph.simulate_ensemble`, one rebuild decision for the batch.

with the engine's list settings, sized with room (capacity multiplier 2), and every run's
status checked (nothing re-allocates here: a row whose lists overflowed is marked, not
hidden). ``driver``: the checked drivers that recover from overflow, a loop of
:func:`jaxsph.run_particles` against :func:`jaxsph.batch.run_batch`, with the engine's list
settings and with the former 1-D ensemble settings (:data:`jaxsph.batch.ENSEMBLE_NEIGHBORS`:
a cell list and a larger skin and h margin; capacity multiplier 2). Reports the median
per-member wall time of ``--repeats`` runs and the ratios to the loop at the same settings
and at the engine's defaults. Usage::

    python benchmarks/bench_ensemble.py [--members 64 256] [--kh-members 16] [--repeats 3]
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import jax
import numpy as np
from _common import machine, table, timed, write_json

import jaxsph
from jaxsph.batch import ENSEMBLE_NEIGHBORS, _fitting, batch_lists, run_batch, stack
from jaxsph.integrate import simulation_status
from jaxsph.neighbors import NeighborSettings
from jaxsph.scenes.base import make_scene

SETTINGS = {"engine": NeighborSettings(capacity_multiplier=2.0),
            "ensemble": replace(ENSEMBLE_NEIGHBORS, capacity_multiplier=2.0)}


def members_of(flow: str, m: int, args):
    if flow == "sod":
        scene = make_scene("sod", n=args.n)
        params = [jaxsph.Params.create(alpha=a, beta=2 * a, gamma=1.4)
                  for a in np.linspace(0.2, 2.0, m)]
        return scene.physics, [scene.particles] * m, params, args.steps, args.dt
    amps = np.linspace(0.005, 0.02, m)
    scenes = [make_scene("kelvin_helmholtz", n=args.kh_n, perturbation=float(a)) for a in amps]
    return (scenes[0].physics, [s.particles for s in scenes], [s.params for s in scenes],
            args.kh_steps, args.kh_dt)


def measure(flow: str, m: int, label: str, args) -> dict:
    physics, particles, params, steps, dt = members_of(flow, m, args)
    batch, search, nbrs_b = batch_lists(particles, params, physics, SETTINGS[label])
    params_b = stack(params)

    def single(p, q, nb):
        return jaxsph.simulate(p, q, physics, search, nb, steps, fixed_dt=dt)

    def member(i):
        return jax.tree.map(lambda x: x[i], (batch, params_b, nbrs_b))

    loop_fn = jax.jit(single)
    k = min(args.loop_members, m)
    loop_s = timed(lambda: [loop_fn(*member(i)) for i in range(k)], repeats=args.repeats) / k
    ens_fn = jax.jit(lambda p, q, nb: jaxsph.simulate_ensemble(p, q, physics, search, nb,
                                                                steps, fixed_dt=dt))
    ens_s = timed(ens_fn, batch, params_b, nbrs_b, repeats=args.repeats) / m
    state, nb_out = ens_fn(batch, params_b, nbrs_b)
    status = [simulation_status(*jax.tree.map(lambda x, i=i: x[i], (state, nb_out)), search,
                                physics) for i in range(m)]
    one_state, one_nb = loop_fn(*member(0))
    row = {"flow": flow, "level": "pure", "settings": label, "members": m,
           "particles": int(batch.position.shape[1]), "steps": steps,
           "builds": int(np.asarray(nb_out.builds)[0] - np.asarray(nbrs_b.builds)[0]),
           "slots": int(nbrs_b.idx.shape[-1]),
           "loop_ms": 1e3 * loop_s, "ensemble_ms": 1e3 * ens_s,
           "ensemble_vs_loop": loop_s / ens_s,
           "status": "ok" if not any(status) and not simulation_status(
               one_state, one_nb, search, physics) else f"status bits {sorted(set(status))}",
           "max_position_difference": float(np.max(np.abs(
               np.asarray(state.particles.position[0])
               - np.asarray(one_state.particles.position))))}
    if m <= args.vmap_max and label == "engine":
        vm_s = timed(jax.jit(jax.vmap(single)), batch, params_b, nbrs_b,
                      repeats=args.repeats) / m
        row["vmap_ms"] = 1e3 * vm_s
        row["vmap_vs_loop"] = loop_s / vm_s
    print(row, flush=True)
    return row


def measure_driver(flow: str, m: int, label: str, args) -> dict:
    """The checked host drivers, which recover from overflow: a loop of
    :func:`jaxsph.run_particles` against :func:`jaxsph.batch.run_batch` (their run time,
    compiling excluded; the same fixed steps to the same end time)."""
    physics, particles, params, steps, dt = members_of(flow, m, args)
    settings = _fitting(physics, particles[0], SETTINGS[label])  # cells where they fit
    t_end = steps * dt
    kw = dict(fixed_dt=dt, chunk_steps=steps, neighbor=settings)
    k = min(args.loop_members, m)
    loop = []
    for i in range(k + 1):  # the first compiles
        r = jaxsph.run_particles(particles[i % m], params[i % m], physics, t_end,
                                 save_frames=False, **kw)
        loop.append(r.stats.run_s)
    loop_s = float(np.median(loop[1:]))
    batch = []
    for _ in range(args.repeats):
        b = run_batch(particles, params, physics, t_end, **kw)
        batch.append(b.stats.run_s / m)
    ens_s = float(np.median(batch))
    row = {"flow": flow, "level": "driver", "settings": label, "members": m,
           "particles": int(np.asarray(particles[0].position).shape[0]), "steps": steps,
           "builds": b.stats.list_builds, "slots": b.stats.neighbor_capacity,
           "loop_ms": 1e3 * loop_s, "ensemble_ms": 1e3 * ens_s,
           "ensemble_vs_loop": loop_s / ens_s,
           "status": "ok" if not b.failures else f"failed {sorted(b.failures)}",
           "retried_chunks": b.stats.retried_chunks,
           "max_position_difference": float(np.max(np.abs(
               np.asarray(b.final.particles.position[k % m])
               - np.asarray(r.final.particles.position))))}
    print(row, flush=True)
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--members", type=int, nargs="*", default=[64, 256])
    ap.add_argument("--n", type=int, default=405, help="Sod: particles in the tube")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--dt", type=float, default=4e-4)
    ap.add_argument("--kh-members", type=int, nargs="*", default=[16])
    ap.add_argument("--kh-n", type=int, default=64)
    ap.add_argument("--kh-steps", type=int, default=50)
    ap.add_argument("--kh-dt", type=float, default=1e-3)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--loop-members", type=int, default=8)
    ap.add_argument("--vmap-max", type=int, default=64,
                    help="time the plain vmap only up to this many members (0: never)")
    ap.add_argument("--levels", nargs="+", default=["pure", "driver"],
                    choices=["pure", "driver"],
                    help="pure: simulate against simulate_ensemble (engine settings, lists "
                    "sized with room); driver: the checked drivers, both list settings")
    args = ap.parse_args()
    rows = []
    for flow, counts in (("sod", args.members), ("kh", args.kh_members)):
        for m in counts:
            if "pure" in args.levels:
                rows.append(measure(flow, m, "engine", args))
            if "driver" in args.levels:
                for label in SETTINGS:
                    rows.append(measure_driver(flow, m, label, args))
    for r in rows:  # against the loop at the engine's default settings
        base = next(x for x in rows if x["flow"] == r["flow"] and x["members"] == r["members"]
                    and x["settings"] == "engine" and x["level"] == r["level"])
        r["ensemble_vs_default_loop"] = base["loop_ms"] / r["ensemble_ms"]
    cols = [("flow", "flow", ""), ("level", "level", ""), ("particles", "n", ""),
            ("members", "M", ""),
            ("settings", "lists", ""), ("slots", "K", ""), ("builds", "builds", ""),
            ("loop_ms", "loop ms/member", ".1f"), ("ensemble_ms", "ensemble ms/member", ".1f"),
            ("ensemble_vs_loop", "ens/loop", ".2f"),
            ("ensemble_vs_default_loop", "ens/default loop", ".2f"), ("status", "status", "")]
    print(table(rows, cols))
    vm = [r for r in rows if "vmap_ms" in r]
    if vm:
        print(table(vm, [("flow", "flow", ""), ("members", "M", ""),
                         ("vmap_ms", "plain vmap ms/member", ".1f"),
                         ("vmap_vs_loop", "vmap/loop", ".2f")]))
    path = write_json("ensemble", {"machine": machine(), "rows": rows, "args": vars(args)})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
