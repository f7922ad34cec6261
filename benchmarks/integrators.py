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
or a multiple of it; each solver's cost is its force evaluations a step. Overflow bits of
the carried list are checked at the end: a run that set one is run again with twice the
list's headroom (up to 4x), and one that still overflows is reported as failed.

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
from jaxsph.neighbors import make_space
from jaxsph.physics import calcforce

SOLVERS = {"heun": (diffrax.Heun, 2), "ralston": (diffrax.Ralston, 2),
           "bosh3": (diffrax.Bosh3, 3), "tsit5": (diffrax.Tsit5, 6)}


def sod_error(scene, position, velocity, energy, rho, pressure, t) -> float:
    frame = {"position": np.asarray(position), "velocity": np.asarray(velocity),
             "internal_energy": np.asarray(energy), "density": np.asarray(rho),
             "pressure": np.asarray(pressure), "time": float(t)}
    return l1_errors(frame, scene.reference, scene.origin, scene.region,
                     float(scene.params.gamma), scene.profile, scene.center)["rho"]


def diffrax_run(scene, solver_name: str, steps: int, repeats: int,
                headroom: float = 1.25) -> dict:
    physics, params = scene.physics, scene.params.astype(scene.physics.dtype)
    settings = jaxsph.NeighborSettings(capacity_multiplier=headroom)
    p, search, nbrs = jaxsph.prepare(scene.particles, params, physics, settings)
    t_end = float(scene.t_end)
    dt = t_end / steps
    mass = p.mass
    solver = SOLVERS[solver_name][0]()
    _, shift = make_space(physics)

    def field(t, y, nb):
        r, v, e, h = y
        nb = search.update(r, h, nb)
        d = calcforce(r, v, e, mass, h, nb, params, physics, search)
        return v, d.accel, d.dedt, (d.smoothing_length - h) / dt

    term = diffrax.ODETerm(field)

    @jax.jit
    def run(y0, nb0):
        state0 = solver.init(term, 0.0, dt, y0, nb0)

        def body(carry, k):
            y, nb, sstate, bits = carry
            nb = search.update(y[0], y[3], nb)
            t0 = k * dt
            y1, _, _, sstate, _ = solver.step(term, t0, t0 + dt, y, nb, sstate,
                                              made_jump=False)
            # periodic axes: back into the box after the step (the stages' pairs take the
            # minimum image, so a stage a little outside it is fine)
            y1 = (shift(y1[0], jnp.zeros_like(y1[0])),) + tuple(y1[1:])
            return (y1, nb, sstate, bits | nb.overflow), None

        (y, nb, _, bits), _ = jax.lax.scan(body, (y0, nb0, state0, nb0.overflow),
                                           jnp.arange(steps, dtype=physics.dtype))
        nb = search.update(y[0], y[3], nb)
        d = calcforce(y[0], y[1], y[2], mass, y[3], nb, params, physics, search)
        return y, d.density, d.pressure, bits | nb.overflow, nb.builds

    y0 = (p.position, p.velocity, p.internal_energy, p.smoothing_length)
    t0 = time.perf_counter()
    compiled = run.lower(y0, nbrs).compile()
    compile_s = time.perf_counter() - t0
    walls = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = compiled(y0, nbrs)
        jax.block_until_ready(out)
        walls.append(time.perf_counter() - t0)
    y, rho, pressure, bits, builds = out
    finite = bool(np.all(np.isfinite(np.asarray(rho))))
    if int(bits):
        if headroom < 4.0 and finite:  # once more with room for twice the pairs
            return diffrax_run(scene, solver_name, steps, repeats, 2.0 * headroom)
        raise RuntimeError(f"{solver_name}: the list overflowed (bits {int(bits)}) with "
                           f"capacity headroom {headroom}; the final state is "
                           f"{'finite' if finite else 'not finite'}")
    err = sod_error(scene, y[0], y[1], y[2], rho, pressure, t_end) if finite else float("inf")
    return {"integrator": f"diffrax {solver_name}", "steps": steps,
            "evaluations": steps * SOLVERS[solver_name][1], "l1_rho": err,
            "run_s": median(walls), "compile_s": compile_s, "builds": int(builds),
            "headroom": headroom}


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
