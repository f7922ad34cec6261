"""PySPH (PyPI pysph 1.0b2) on the 3-D periodic box of ``benchmarks/bench_box3d.py``.

Run in its own venv (``install_pysph.sh``) by ``benchmarks/peers/box3d.py``. n^3 particles
on a cell-centred lattice of the unit box, the cubic spline (M4, ``CubicSpline``, support
2h), h = 1.2 dx, an ideal gas at rest (rho = 1, p = 1, gamma = 5/3) plus random velocities
(5 % of the sound speed), periodic on every axis through a ``DomainManager`` (ghost
particles, ``--layers`` of them in units of the support; PySPH's default is 2).

The scheme is ``GasDScheme`` (Price's MPM: grad-h SPH, adaptive h by iterated summation
density, h = 1.2 (m/rho)^(1/3), Monaghan's viscosity alpha 1, beta 2, conductivity 0.1, the
switches off) with its predictor-corrector integrator, two force evaluations a step (jaxsph's
leapfrog takes one). OpenMP threads: ``--openmp`` with ``OMP_NUM_THREADS``.

s/step is the median interval between steps after ``--warmup`` steps (the first step also
compiles the generated code, cached in ~/.pysph between runs).

Usage: python pysph_box3d.py [--n 32] [--steps 10] [--warmup 3] [--layers 2] [--json PATH]
       [--openmp]
"""

import argparse
import json
import os
import tempfile
import time

import numpy as np

my = argparse.ArgumentParser(add_help=False)
my.add_argument("--n", type=int, default=32)
my.add_argument("--steps", type=int, default=10)
my.add_argument("--warmup", type=int, default=3)
my.add_argument("--layers", type=float, default=2.0)
my.add_argument("--noise", type=float, default=0.05, help="velocity noise / sound speed")
my.add_argument("--json", default=None)
ARGS, REST = my.parse_known_args()

from pysph.base.kernels import CubicSpline  # noqa: E402
from pysph.base.nnps import DomainManager  # noqa: E402
from pysph.base.utils import get_particle_array_gasd  # noqa: E402
from pysph.solver.application import Application  # noqa: E402
from pysph.sph.scheme import GasDScheme  # noqa: E402


class Box3D(Application):
    def initialize(self):
        self.n = ARGS.n
        self.dx = 1.0 / self.n
        self.gamma = 5.0 / 3.0
        self.c0 = np.sqrt(self.gamma)
        self.dt = 0.25 * 1.2 * self.dx / (self.c0 * (1 + 4 * ARGS.noise))
        self.stamps = []

    def create_domain(self):
        return DomainManager(xmin=0.0, xmax=1.0, ymin=0.0, ymax=1.0, zmin=0.0, zmax=1.0,
                             periodic_in_x=True, periodic_in_y=True, periodic_in_z=True,
                             n_layers=ARGS.layers)

    def create_particles(self):
        g = (np.arange(self.n) + 0.5) * self.dx
        x, y, z = (a.ravel() for a in np.meshgrid(g, g, g, indexing="ij"))
        vel = ARGS.noise * self.c0 * np.random.default_rng(123).standard_normal((x.size, 3))
        h = 1.2 * self.dx
        fluid = get_particle_array_gasd(
            name="fluid", x=x, y=y, z=z, u=vel[:, 0], v=vel[:, 1], w=vel[:, 2], rho=1.0,
            p=1.0, e=1.0 / (self.gamma - 1.0), m=self.dx**3, h=h, h0=h, alpha1=1.0,
            alpha2=0.1)
        self.scheme.setup_properties([fluid])
        fluid.alpha1[:] = 1.0
        fluid.alpha2[:] = 0.1
        return [fluid]

    def create_scheme(self):
        return GasDScheme(fluids=["fluid"], solids=[], dim=3, gamma=self.gamma,
                          kernel_factor=1.2, alpha1=1.0, alpha2=0.1, beta=2.0,
                          update_alpha1=False, update_alpha2=False, has_ghosts=True)

    def configure_scheme(self):
        self.scheme.configure_solver(kernel=CubicSpline(dim=3), dt=self.dt, tf=1e9,
                                     adaptive_timestep=False, pfreq=10**9)

    def post_step(self, solver):
        self.stamps.append(time.perf_counter())


if __name__ == "__main__":
    out_dir = tempfile.mkdtemp(prefix="pysph_box3d_")
    total = ARGS.warmup + ARGS.steps
    app = Box3D()
    app.setup(["--disable-output", "--max-steps", str(total), "-d", out_dir, "-q"] + REST)
    t0 = time.perf_counter()
    app.solver.solve(show_progress=False)
    per = np.diff(np.array(app.stamps)[ARGS.warmup - 1:])
    pa = app.particles[0]
    real = pa.tag == 0
    threads = os.environ.get("OMP_NUM_THREADS", "all") if "--openmp" in REST else "1"
    out = {"code": "PySPH 1.0b2 GasDScheme", "precision": "f64", "particles": int(real.sum()),
           "with_ghosts": int(pa.get_number_of_particles()), "layers": ARGS.layers,
           "threads": threads, "h_over_dx": float(pa.h[real].mean() * ARGS.n),
           "s_per_step": float(np.median(per)), "runs_s_per_step": per.tolist(),
           "first_step_s": float(app.stamps[0] - t0)}
    print(json.dumps(out))
    if ARGS.json:
        with open(ARGS.json, "w") as f:
            json.dump(out, f, indent=2)
