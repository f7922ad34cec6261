"""The integrator: the leapfrog (SPEC's KDK with the mid-step prediction) against diffrax's
Runge-Kutta solvers on Sod, at equal step and at equal cost.

diffrax integrates ``y = (r, v, e, h)`` with the vector field ``f(t, y) = (v, a, de/dt,
(h* - h) / dt)``, where ``a``, ``de/dt`` and ``h*`` come from CALCFORCE at the stage's own
state. ``h`` in ``y`` is only the h solve's warm start: every stage solves h afresh from
it, and the relaxation term carries the stages' solved h into the next step (a step of
Heun's ends at the mean of its two stages' h), so no evaluation is spent on h alone. The
neighbour list is handled inside the vector field: the list carried from step to step is
updated at each step's start (positions wrapped back into the box on periodic axes; Sod's
mirrored tube is periodic), and every stage calls the search's ``update`` at its own
positions, which rebuilds only where the stage has moved past the list's skin, so every
pair within a support is found at every stage. Steps are fixed: ``dt = t_end / steps``,
with ``steps`` the leapfrog's own step count at the Courant number of the scene (``x1``)
or a multiple of it; each solver's cost is its force evaluations a step. The steps run in
compiled chunks of 100; a chunk whose list overflowed is run again from its start on a list
re-allocated there, as the driver does for the leapfrog (a rarefaction's h outgrows the
cells, a shock crowds the rows), and the time of every try counts.

Reports, for each resolution, L1(rho) on Sod's window at t = 0.2 and the run's wall time
(compilation apart), and writes ``benchmarks/results/integrators.json``. Usage::

    python benchmarks/integrators.py [--n 360 720] [--repeats 3]
"""

from __future__ import annotations

import argparse
import time

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
from _common import machine, median, table, write_json

import jaxsph
from jaxsph.metrics import l1_errors
from jaxsph.neighbors import allocate, make_space
from jaxsph.physics import calcforce

SOLVERS = {"heun": (diffrax.Heun, 2), "ralston": (diffrax.Ralston, 2),
           "bosh3": (diffrax.Bosh3, 3), "tsit5": (diffrax.Tsit5, 6)}


def sod_error(scene, position, velocity, energy, rho, pressure, t) -> float:
    frame = {"position": np.asarray(position), "velocity": np.asarray(velocity),
             "internal_energy": np.asarray(energy), "density": np.asarray(rho),
             "pressure": np.asarray(pressure), "time": float(t)}
    return l1_errors(frame, scene.reference, scene.origin, scene.region,
                     float(scene.params.gamma), scene.profile, scene.center)["rho"]


def diffrax_run(scene, solver_name: str, steps: int, repeats: int, chunk: int = 100,
                max_retries: int = 10) -> dict:
    physics, params = scene.physics, scene.params.astype(scene.physics.dtype)
    settings = jaxsph.NeighborSettings()
    p, search0, nbrs0 = jaxsph.prepare(scene.particles, params, physics, settings)
    t_end = float(scene.t_end)
    dt = t_end / steps
    mass = p.mass
    solver = SOLVERS[solver_name][0]()
    _, shift = make_space(physics)
    programs: dict = {}
    timing = {"compile_s": 0.0}

    def program(search, y, nb):
        """The compiled chunk of ``chunk`` steps and the final observation for ``search``
        (compiled on first use; its time kept apart)."""
        if search in programs:
            return programs[search]

        def field(t, y, nb):
            r, v, e, h = y
            nb = search.update(r, h, nb)
            d = calcforce(r, v, e, mass, h, nb, params, physics, search)
            return v, d.accel, d.dedt, (d.smoothing_length - h) / dt

        term = diffrax.ODETerm(field)

        def run(y0, nb0, k0):
            state0 = solver.init(term, k0 * dt, k0 * dt + dt, y0, nb0)

            def body(carry, k):
                y, nb, sstate, bits = carry
                nb = search.update(y[0], y[3], nb)
                y1, _, _, s1, _ = solver.step(term, k * dt, k * dt + dt, y, nb, sstate,
                                              made_jump=False)
                # periodic axes: back into the box after the step (the stages' pairs take
                # the minimum image, so a stage a little outside it is fine)
                y1 = (shift(y1[0], jnp.zeros_like(y1[0])),) + tuple(y1[1:])
                live = k < steps
                y1 = jax.tree_util.tree_map(lambda a, b: jnp.where(live, a, b), y1, y)
                return (y1, nb, s1, bits | jnp.where(live, nb.overflow, 0)), None

            ks = (k0 + jnp.arange(chunk)).astype(physics.dtype)
            (y, nb, _, bits), _ = jax.lax.scan(body, (y0, nb0, state0, nb0.overflow), ks)
            return y, nb, bits

        def observe(y, nb):
            nb = search.update(y[0], y[3], nb)
            d = calcforce(y[0], y[1], y[2], mass, y[3], nb, params, physics, search)
            return d.density, d.pressure, nb.overflow

        t0 = time.perf_counter()
        k0 = jnp.asarray(0, jnp.int32)
        fns = (jax.jit(run).lower(y, nb, k0).compile(), jax.jit(observe).lower(y, nb).compile())
        timing["compile_s"] += time.perf_counter() - t0
        programs[search] = fns
        return fns

    def once():
        y = (p.position, p.velocity, p.internal_energy, p.smoothing_length)
        search, nb, k, run_s, retries = search0, nbrs0, 0, 0.0, 0
        while k < steps:
            fn = program(search, y, nb)[0]
            t0 = time.perf_counter()
            y1, nb1, bits = fn(y, nb, jnp.asarray(k, jnp.int32))
            jax.block_until_ready(y1)
            run_s += time.perf_counter() - t0
            finite = all(bool(np.all(np.isfinite(np.asarray(a)))) for a in y1)
            if int(bits):  # as the driver does: a list for the chunk's start, re-run
                retries += 1
                if retries > max_retries:
                    raise RuntimeError(f"{solver_name}: the list kept overflowing (bits "
                                       f"{int(bits)}) at step {k}")
                also = ((y1[0], y1[3]),) if finite else ()
                search, nb = allocate(physics, y[0], y[3], settings, previous=search,
                                      grow=int(bits), also=also)
                continue
            if not finite:
                raise RuntimeError(f"{solver_name}: non-finite state by step {k + chunk}")
            y, nb, k = y1, nb1, k + chunk
        t0 = time.perf_counter()
        rho, pressure, bits = program(search, y, nb)[1](y, nb)
        jax.block_until_ready(rho)
        return y, rho, pressure, int(bits), run_s + time.perf_counter() - t0, retries

    walls = []
    for _ in range(repeats):
        y, rho, pressure, bits, wall, retries = once()
        walls.append(wall)
    if bits:
        raise RuntimeError(f"{solver_name}: the final list overflowed (bits {bits})")
    err = sod_error(scene, y[0], y[1], y[2], rho, pressure, t_end)
    return {"integrator": f"diffrax {solver_name}", "steps": steps,
            "evaluations": steps * SOLVERS[solver_name][1], "l1_rho": err,
            "run_s": median(walls), "compile_s": timing["compile_s"],
            "reallocations": retries}


def leapfrog_run(scene, fixed_steps: int | None, repeats: int) -> dict:
    walls, res = [], None
    kw = {} if fixed_steps is None else {"fixed_dt": float(scene.t_end) / fixed_steps}
    for _ in range(repeats):
        res = jaxsph.run(scene, save_frames=False, **kw)
        walls.append(res.stats.run_s)
    steps = int(res.summary["steps"])
    return {"integrator": "leapfrog" + (" (Courant dt)" if fixed_steps is None else ""),
            "steps": steps, "evaluations": steps, "l1_rho": res.summary["l1"]["rho"],
            "run_s": median(walls), "compile_s": res.stats.compile_s}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, nargs="+", default=[360, 720])
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    jax.config.update("jax_enable_x64", True)
    rows = []

    def add(row):
        rows.append(row)
        print(f"  n={row['n']} {row['integrator']} x{row['dt_factor']}: L1(rho) "
              f"{row['l1_rho']:.4g}, {row['run_s']:.2f} s", flush=True)
        write_json("integrators", {"machine": machine(), "rows": rows})

    for n in args.n:
        scene = jaxsph.make_scene("sod", n=n)
        base = leapfrog_run(scene, None, args.repeats)
        add(base | {"n": n, "dt_factor": 1.0})
        steps = base["steps"]
        add(leapfrog_run(scene, steps, args.repeats) | {"n": n, "dt_factor": 1.0})
        try:
            add(leapfrog_run(scene, steps // 2, args.repeats) | {"n": n, "dt_factor": 2.0})
        except jaxsph.SimulationError as err:
            add({"integrator": "leapfrog", "steps": steps // 2, "l1_rho": float("inf"),
                 "run_s": float("nan"), "failed": str(err), "n": n, "dt_factor": 2.0})
        for name, factor in (("heun", 1), ("heun", 2), ("ralston", 2), ("bosh3", 3),
                             ("tsit5", 1), ("tsit5", 3), ("tsit5", 6)):
            try:
                row = diffrax_run(scene, name, max(steps // factor, 1), args.repeats)
            except (RuntimeError, FloatingPointError) as err:
                row = {"integrator": f"diffrax {name}", "steps": steps // factor,
                       "l1_rho": float("inf"), "run_s": float("nan"), "failed": str(err)}
            add(row | {"n": n, "dt_factor": float(factor)})
    for r in rows:
        r["per_eval_ms"] = 1e3 * r["run_s"] / r["evaluations"] if r.get("evaluations") else None
    cols = [("n", "n", "d"), ("integrator", "integrator", ""), ("dt_factor", "dt x", ".0f"),
            ("steps", "steps", "d"), ("evaluations", "CALCFORCEs", "d"),
            ("l1_rho", "L1(rho)", ".4g"), ("run_s", "run s", ".2f"),
            ("per_eval_ms", "ms/eval", ".3f")]
    print(table(rows, cols))
    print(f"\nwrote {write_json('integrators', {'machine': machine(), 'rows': rows})}")


if __name__ == "__main__":
    main()
