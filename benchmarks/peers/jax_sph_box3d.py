"""JAX-SPH (PyPI jax-sph 0.1.0) on the 3-D periodic box of ``benchmarks/bench_box3d.py``.

Run in its own venv (``install_jax_sph.sh``) by ``benchmarks/peers/box3d.py``. n^3 particles
on a cell-centred lattice of the unit box, the cubic spline (M4, JAX-SPH's "CSK", support
2h) with h = 1.2 dx, at rest plus random velocities (5 % of the reference sound speed).
JAX-SPH is weakly compressible (Tait equation of state, no energy equation): its standard
"SPH" solver with density summation, its jax-md cell-list neighbour list and its
semi-implicit Euler step, wired as ``jax_sph.simulate`` wires them, the steps in one
compiled ``lax.scan`` (as jaxsph runs them). jax-sph 0.1.0 ignores ``h_factor`` (its WCSPH
takes h = dx), so the kernel's h = 1.2 dx is passed as WCSPH's ``dx``. ``--dr-threshold`` is
its list's skin (``simulate`` uses 0: a rebuild every step).

Usage: python jax_sph_box3d.py [--n 32] [--steps 10] [--repeats 5] [--f32] [--json PATH]
"""

import argparse
import json
import time

ap = argparse.ArgumentParser()
ap.add_argument("--n", type=int, default=32)
ap.add_argument("--steps", type=int, default=10, help="steps per timed chunk")
ap.add_argument("--repeats", type=int, default=5)
ap.add_argument("--f32", action="store_true")
ap.add_argument("--dr-threshold", type=float, default=0.0)
ap.add_argument("--noise", type=float, default=0.05, help="velocity noise / c_ref")
ap.add_argument("--json", default=None)
args = ap.parse_args()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", not args.f32)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax_sph import partition  # noqa: E402
from jax_sph.eos import TaitEoS  # noqa: E402
from jax_sph.integrator import si_euler  # noqa: E402
from jax_sph.jax_md import space  # noqa: E402
from jax_sph.jax_md.partition import Sparse  # noqa: E402
from jax_sph.solver import WCSPH  # noqa: E402
from jax_sph.utils import Tag, pos_init_cartesian_3d  # noqa: E402

n, dim = args.n, 3
dx = 1.0 / n
h = 1.2 * dx
rho_ref, c_ref, gamma = 1.0, 10.0, 1.0
dt = 0.25 * h / (c_ref + 1.0)
box = np.ones(dim)
displacement_fn, shift_fn = space.periodic(side=box)
r = pos_init_cartesian_3d(box, dx)
N = r.shape[0]
u0 = jnp.asarray(args.noise * c_ref * np.random.default_rng(123).standard_normal((N, dim)))
eos = TaitEoS(rho_ref * c_ref**2 / gamma, rho_ref, 0.0, gamma)
zeros = jnp.zeros(N)
state = {"r": r, "tag": jnp.full(N, Tag.FLUID, dtype=int), "u": u0, "v": u0,
         "dudt": jnp.zeros_like(u0), "dvdt": jnp.zeros_like(u0), "drhodt": zeros,
         "rho": jnp.full(N, rho_ref), "p": eos.p_fn(jnp.full(N, rho_ref)),
         "mass": jnp.full(N, rho_ref * dx**3), "eta": zeros, "dTdt": zeros, "T": jnp.ones(N),
         "kappa": zeros, "Cp": zeros, "nw": jnp.zeros_like(u0)}
if args.f32:
    state = {k: (v.astype(jnp.float32) if jnp.issubdtype(v.dtype, jnp.floating) else v)
             for k, v in state.items()}
solver = WCSPH(displacement_fn, eos, lambda r: jnp.zeros_like(r), h, dim, dt, c_ref,
               eta_limiter=3, solver="SPH", kernel="CSK", is_bc_trick=False,
               is_rho_evol=False, artificial_alpha=0.0)
assert abs(solver._kernel_fn.cutoff - 2.0 * h) < 1e-12
neighbor_fn = partition.neighbor_list(
    displacement_fn, box, r_cutoff=solver._kernel_fn.cutoff, backend="jaxmd_vmap",
    dr_threshold=args.dr_threshold, capacity_multiplier=1.25, mask_self=False,
    format=Sparse, num_particles_max=N, num_partitions=1, pbc=np.array([True] * 3))
neighbors = neighbor_fn.allocate(state["r"], num_particles=N)
advance = si_euler(0.0, solver.forward_wrapper(), shift_fn, lambda s: s, None)


@jax.jit
def chunk(state, neighbors):
    def body(carry, _):
        return advance(dt, *carry), None
    return jax.lax.scan(body, (state, neighbors), None, length=args.steps)[0]


t0 = time.perf_counter()
state, neighbors = jax.block_until_ready(chunk(state, neighbors))
compile_s = time.perf_counter() - t0
times = []
for _ in range(args.repeats):
    t0 = time.perf_counter()
    state, neighbors = jax.block_until_ready(chunk(state, neighbors))
    times.append((time.perf_counter() - t0) / args.steps)
    assert not bool(neighbors.did_buffer_overflow), "neighbour buffer overflow"
pairs = int((neighbors.idx[0] < N).sum())  # the list holds each particle's self pair
out = {"code": f"JAX-SPH 0.1.0 (jax {jax.__version__})", "precision": "f32" if args.f32
       else "f64", "particles": N, "neighbours": pairs / N, "s_per_step": float(np.median(times)),
       "runs_s_per_step": times, "compile_and_first_s": compile_s,
       "rho_range": [float(state["rho"].min()), float(state["rho"].max())]}
print(json.dumps(out))
if args.json:
    with open(args.json, "w") as f:
        json.dump(out, f, indent=2)
