"""Sod's shock tube in clawpack's pyclaw: a second-order Godunov finite-volume code.

Runs in a venv of its own that holds clawpack (see ``install_pyclaw.sh``); it does not
import jaxsph. The method: the wave-propagation scheme of pyclaw's ``ClawSolver1D`` (second
order, Lax-Wendroff with limited waves) with the HLLC Riemann solver
(``riemann.euler_1D_py.euler_hllc_1D``) and the monotonised-central (MC) limiter, extrapolating
boundaries, Courant number 0.9 (pyclaw's default). The tube ``x in [-0.5, 0.5]`` with
Sod's states (1, 0, 1) | (0.125, 0, 0.1), gamma 1.4, to t = 0.2 (the SPH runs' set-up).

Writes one ``.npz`` per resolution: cell centres, rho, v, p and the wall time of the
solve. ``benchmarks/godunov_sod.py`` runs this and scores it. Usage::

    python pyclaw_sod.py OUT_DIR N [N ...]
"""

import sys
import time
from pathlib import Path

import numpy as np
from clawpack import pyclaw, riemann
from clawpack.riemann.euler_with_efix_1D_constants import density, energy, momentum

GAMMA = 1.4


def solve(n: int, t_end: float = 0.2):
    solver = pyclaw.ClawSolver1D(riemann.euler_1D_py.euler_hllc_1D)
    solver.kernel_language = "Python"
    solver.limiters = pyclaw.limiters.tvd.MC
    solver.bc_lower[0] = pyclaw.BC.extrap
    solver.bc_upper[0] = pyclaw.BC.extrap
    domain = pyclaw.Domain([pyclaw.Dimension(-0.5, 0.5, n, name="x")])
    state = pyclaw.State(domain, 3)
    state.problem_data["gamma"] = GAMMA
    state.problem_data["gamma1"] = GAMMA - 1.0
    state.problem_data["efix"] = False
    x = state.grid.x.centers
    left = x < 0.0
    rho = np.where(left, 1.0, 0.125)
    p = np.where(left, 1.0, 0.1)
    state.q[density, :] = rho
    state.q[momentum, :] = 0.0
    state.q[energy, :] = p / (GAMMA - 1.0)
    claw = pyclaw.Controller()
    claw.tfinal = t_end
    claw.solution = pyclaw.Solution(state, domain)
    claw.solver = solver
    claw.num_output_times = 1
    claw.output_format = None
    claw.keep_copy = True
    claw.verbosity = 0
    t0 = time.perf_counter()
    claw.run()
    wall = time.perf_counter() - t0
    q = claw.frames[-1].q
    rho = q[density]
    v = q[momentum] / rho
    p = (GAMMA - 1.0) * (q[energy] - 0.5 * rho * v * v)
    return x, rho, v, p, wall, float(claw.frames[-1].t)


def main() -> None:
    out = Path(sys.argv[1])
    out.mkdir(parents=True, exist_ok=True)
    for n in map(int, sys.argv[2:]):
        x, rho, v, p, wall, t = solve(n)
        np.savez(out / f"pyclaw_sod_{n}.npz", x=x, rho=rho, v=v, p=p, wall_s=wall, t=t,
                 version=np.array(pyclaw.__version__ if hasattr(pyclaw, "__version__")
                                  else "unknown"))
        print(f"pyclaw sod n={n}: t={t:.6f} wall {wall:.2f} s", flush=True)


if __name__ == "__main__":
    main()
