"""How the gradient grows with the trajectory's length: |dL/dalpha| against the step count.

Two flows, each run for ``--steps`` fixed steps and differentiated with respect to alpha
(float64, checkpointed in chunks of about sqrt(steps)):

- ``sod``: Sod's tube (``--sod-n`` particles in the tube, mirrored periodic box, dt 2e-4):
  a shock problem, whose waves keep crossing the periodic box;
- ``sound``: the 1-D sound wave with the Monaghan viscosity switched on and amplitude 1e-2
  (64 particles per wavelength, dt 2e-3): a smooth one;
- ``kh``: the 2-D Kelvin-Helmholtz layers (``--kh-n`` per side, dt 2e-3): a flow whose
  instability amplifies perturbations (run it on request: ``--flows kh``).

The loss is ``L = mean_a (rho_a / rho_mean)^2 + KE / KE_scale`` at the end (density from the
last force evaluation). Reported: L, dL/dalpha and the same derivative for the loss taken
over the whole trajectory (the mean of L at ``--windows`` evenly spaced times: the remedy
of a loss over several times), the end loss's derivative by central differences (two
forward runs, alpha +- 1e-4) and its relative difference from the reverse pass's, the run's
status bits (0: clean; anything else, a list overflow for instance, marks the row's figures
as untrustworthy), and the derivative for a truncated horizon (the gradient through the last
``--horizon`` steps only: the state before them is held fixed). Prints a table and writes
``results/grad_horizon.json``. Usage::

    python benchmarks/grad_horizon.py [--steps 100 300 1000 3000 10000]
"""

from __future__ import annotations

import argparse
import math
import time

import jax
import jax.numpy as jnp
from _common import machine, table, write_json

import jaxsph
from jaxsph.integrate import _scan_steps, bootstrap, make_step, simulation_status

jax.config.update("jax_enable_x64", True)


def flow(name: str, args):
    if name == "sod":
        return jaxsph.make_scene("sod", n=args.sod_n), 2e-4
    if name == "kh":
        return jaxsph.make_scene("kelvin_helmholtz", n=args.kh_n), 2e-3
    return jaxsph.make_scene("sound_wave", amplitude=1e-2, viscosity="monaghan"), 2e-3


def measure(name: str, steps: int, args) -> dict:
    scene, dt = flow(name, args)
    p, search, nbrs = jaxsph.prepare(scene.particles, scene.params, scene.physics)
    physics = scene.physics
    step = make_step(physics, search, dt)
    ke0 = float(jnp.sum(p.mass * jnp.sum(p.velocity ** 2, axis=1))) or 1.0

    def functional(state):
        rho = state.derivs.density
        ke = jnp.sum(state.particles.mass * jnp.sum(state.particles.velocity ** 2, axis=1))
        return jnp.mean((rho / jnp.mean(rho)) ** 2) + ke / ke0

    def params_of(alpha):
        return jaxsph.Params(alpha, scene.params.beta, scene.params.gamma)

    def run(state, nb, params, k):
        ck = max(1, round(math.sqrt(k)))
        return _scan_steps(step, state, nb, params, jnp.asarray(jnp.inf), k, ck, None)

    def end_loss(alpha):
        params = params_of(alpha)
        s, _ = run(bootstrap(p, nbrs, params, physics, search), nbrs, params, steps)
        return functional(s)

    windows = max(1, min(args.windows, steps))
    size = steps // windows

    def window_loss(alpha):
        params = params_of(alpha)

        def window(carry, _):
            s, nb = run(*carry, params, size)
            return (s, nb), functional(s)

        carry = (bootstrap(p, nbrs, params, physics, search), nbrs)
        return jnp.mean(jax.lax.scan(window, carry, None, length=windows)[1])

    horizon = min(args.horizon, steps)

    def truncated_loss(alpha):
        params = params_of(alpha)
        s, nb = bootstrap(p, nbrs, params, physics, search), nbrs
        if steps > horizon:
            s, nb = run(s, nb, params, steps - horizon)
            s = jax.lax.stop_gradient(s)
        s, _ = run(s, nb, params, horizon)
        return functional(s)

    a = jnp.asarray(float(scene.params.alpha))
    out = {"flow": name, "steps": steps, "t": steps * dt}
    t0 = time.perf_counter()

    # The run's own status (neighbour overflow, h past the list, non-finite values, ...):
    # a row whose run was not clean is marked, its figures not to be trusted.
    def forward(alpha):
        params = params_of(alpha)
        return run(bootstrap(p, nbrs, params, physics, search), nbrs, params, steps)

    s_end, nb_end = jax.jit(forward)(a)
    out["status"] = int(simulation_status(s_end, nb_end, search, physics))
    for key, fn in (("end", end_loss), ("windows", window_loss), ("truncated", truncated_loss)):
        value, grad = jax.jit(jax.value_and_grad(fn))(a)
        out[f"L_{key}"] = float(value)
        out[f"dL_dalpha_{key}"] = float(grad)
    # The derivative of the end loss by central differences (two forward runs): where the
    # reverse pass's figure matches it, the growth (or not) is the flow's, not round-off's.
    eps = 1e-4
    end_value = jax.jit(end_loss)
    out["dL_dalpha_fd"] = float((end_value(a + eps) - end_value(a - eps)) / (2 * eps))
    out["fd_rel_diff"] = abs(out["dL_dalpha_end"] - out["dL_dalpha_fd"]) / max(
        abs(out["dL_dalpha_fd"]), 1e-300)
    out["wall_s"] = time.perf_counter() - t0
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, nargs="+", default=[100, 300, 1000, 3000, 10000])
    ap.add_argument("--flows", nargs="+", default=["sod", "sound"], choices=["sod", "sound", "kh"])
    ap.add_argument("--sod-n", type=int, default=100)
    ap.add_argument("--kh-n", type=int, default=32)
    ap.add_argument("--name", default="grad_horizon", help="the results file's name")
    ap.add_argument("--windows", type=int, default=10)
    ap.add_argument("--horizon", type=int, default=100)
    args = ap.parse_args()
    rows = []
    for name in args.flows:
        for steps in args.steps:
            rows.append(measure(name, steps, args))
            print(rows[-1], flush=True)
    print(table(rows, [("flow", "flow", ""), ("steps", "steps", ""), ("t", "t", ".3g"),
                       ("L_end", "L", ".5f"), ("dL_dalpha_end", "dL/dalpha", ".3e"),
                       ("fd_rel_diff", "vs FD", ".1e"),
                       ("dL_dalpha_windows", "windows: dL/dalpha", ".3e"),
                       ("dL_dalpha_truncated", "truncated: dL/dalpha", ".3e"),
                       ("status", "status", ""), ("wall_s", "wall s", ".1f")]))
    path = write_json(args.name, {"machine": machine(), "args": vars(args), "rows": rows})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
