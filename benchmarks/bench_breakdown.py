"""Where a 3-D step's time goes: the pieces of the production step, each timed on its own.

On the periodic box of ``bench_box3d.py`` (M4, h = 1.2 dx, default physics: grad-h with
adaptive h) at each ``--n`` and precision, medians of ``--repeats`` calls of each piece,
compiled on its own (``jax.jit``):

- ``density``: the pair geometry and the h solve with its density sums (three Newton
  passes), on a fixed list;
- ``calcforce``: the whole force evaluation (density, equation of state, forces and the
  time step criteria); ``forces`` is calcforce minus density;
- ``step``: one leapfrog step (the list update's check, no rebuild) outside any loop;
- ``chunk``: the production chunk (``make_chunk``, as the driver runs it, with its status
  checks and the freeze on trouble) per step, on a lattice at rest: no rebuild in it;
- ``build``: one list build (``NeighborSearch.build``), cell list and candidate tests;
- ``production``: the chunk per step with 5 % velocity noise (the box of bench_box3d),
  consecutive chunks of one run, list builds included, and the builds it made (a chunk
  that overflows its list is re-run untimed on a re-allocated one, as in bench_box3d).

Each with the ``jax.numpy`` passes (``Physics.pair_kernels="xla"``) and the native ones
(``"native"``, :mod:`jaxsph.native`; ``--pair-kernels``).

``scan overhead`` is chunk minus step; ``builds share`` the builds' estimated part of the
production step (builds x build / steps / production). (XLA's ``cost_analysis`` was tried
for a flop rate and left out: it counts one pass of each loop body, so it undercounts the
row chunks' ``lax.map`` by their number.) Prints a table and writes
``results/breakdown.json``. Usage::

    python benchmarks/bench_breakdown.py [--n 32 48] [--precision f64 f32] [--repeats 5]
        [--steps 10] [--pair-kernels xla native]
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np
from _common import compiled_chunk, machine, median, table, time_chunks, timed, write_json

import jaxsph
from jaxsph import native
from jaxsph.integrate import make_step
from jaxsph.neighbors import list_stats
from jaxsph.pairs import make_pairs
from jaxsph.physics.density import compute_density
from jaxsph.physics.forces import calcforce


def _setup(n: int, precision: str, noise: float, steps: int, pair_kernels: str):
    scene = jaxsph.make_scene("uniform", dim=3, n=n, velocity_noise=noise)
    physics = scene.physics.replace(precision=precision, pair_kernels=pair_kernels)
    params = scene.params.astype(physics.dtype)
    p, search, nbrs = jaxsph.prepare(scene.particles, params, physics)
    compiled, state, nb0, t_end, dt_min, _ = compiled_chunk(p, params, physics, steps,
                                                             search, nbrs)
    return p, params, physics, search, nbrs, compiled, state, nb0, t_end, dt_min


def at_rest(n: int, precision: str, repeats: int, steps: int, pair_kernels: str) -> dict:
    """The pieces on a lattice at rest (a fixed list: no rebuild anywhere)."""
    p, params, physics, search, nbrs, compiled, state, nb0, t_end, dt_min = _setup(
        n, precision, 0.0, steps, pair_kernels)
    x, v, e, m, h = p.position, p.velocity, p.internal_energy, p.mass, p.smoothing_length

    def dens(x, m, h, nb):
        if pair_kernels == "native":  # the native h solve (no extra rows on this box)
            idx = nb.idx.astype(jnp.int32)
            none = jnp.full(idx.shape[0], -1, jnp.int32)
            return native.density(x, m, h, idx, none, jnp.full((1, 1), idx.shape[0],
                                                                jnp.int32),
                                  jnp.asarray(physics.box, m.dtype), physics)[1]
        blocks, _ = make_pairs(x, nb, search)
        return compute_density(blocks, m, h, physics).density

    dens_j = jax.jit(dens)
    force_j = jax.jit(lambda x, v, e, m, h, nb, prm: calcforce(
        x, v, e, m, h, nb, prm, physics, search).accel)
    step_j = jax.jit(make_step(physics, search))
    build_j = jax.jit(lambda x, h, nb: search.build(x, h, nb).idx)
    info = list_stats(search, nbrs, h)
    return {
        "particles": p.n, "neighbours": info["real_mean"], "slots": info["slots"],
        "density_s": timed(lambda: dens_j(x, m, h, nbrs), repeats=repeats),
        "calcforce_s": timed(lambda: force_j(x, v, e, m, h, nbrs, params), repeats=repeats),
        "step_s": timed(lambda: step_j(state, nb0, params, t_end)[0], repeats=repeats),
        "build_s": timed(lambda: build_j(x, h, nbrs), repeats=repeats),
        "chunk_step_s": timed(lambda: compiled(state, nb0, params, t_end, dt_min)[0],
                              repeats=repeats) / steps}


def production(n: int, precision: str, repeats: int, steps: int, pair_kernels: str) -> dict:
    """The chunk per step on the box with 5 % velocity noise, consecutive chunks of one run
    (list builds included), and the builds per step."""
    _, params, physics, search, _, compiled, s, nb, t_end, dt_min = _setup(
        n, precision, 0.05, steps, pair_kernels)
    builds: list = []
    times, _, _, grown = time_chunks(compiled, s, nb, params, t_end, dt_min, repeats, steps,
                                     physics, search, builds)
    return {"production_s": median(times) / steps,
            "builds_per_step": float(np.sum(builds)) / (steps * repeats),
            "reallocations": grown}


def measure(n: int, precision: str, repeats: int, steps: int, pair_kernels: str) -> dict:
    row = {"n_side": n, "pair_kernels": pair_kernels, "precision": precision,
           **at_rest(n, precision, repeats, steps, pair_kernels),
           **production(n, precision, repeats, steps, pair_kernels)}
    pairs = row["particles"] * row["neighbours"]
    row["forces_s"] = row["calcforce_s"] - row["density_s"]
    row["scan_overhead_s"] = row["chunk_step_s"] - row["step_s"]
    row["builds_share"] = row["builds_per_step"] * row["build_s"] / row["production_s"]
    row["calcforce_pairs_per_s"] = pairs / row["calcforce_s"]
    row["production_pairs_per_s"] = pairs / row["production_s"]
    row["build_us_per_particle"] = 1e6 * row["build_s"] / row["particles"]
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, nargs="+", default=[32])
    ap.add_argument("--precision", nargs="+", default=["f64", "f32"])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--pair-kernels", nargs="+", default=["xla", "native"],
                    choices=["xla", "native"])
    args = ap.parse_args()
    rows = []
    for n in args.n:
        for pk in args.pair_kernels:
            for precision in args.precision:
                rows.append(measure(n, precision, args.repeats, args.steps, pk))
                print(f"done: {n}^3 {pk} {precision}", flush=True)
            write_json("breakdown", {"machine": machine(), "args": vars(args), "rows": rows})
    cols = [("n_side", "n", "d"), ("pair_kernels", "pairs", ""), ("precision", "prec", ""),
            ("slots", "slots", ".0f"),
            ("density_s", "density s", ".4f"), ("forces_s", "forces s", ".4f"),
            ("calcforce_s", "calcforce s", ".4f"), ("step_s", "step s", ".4f"),
            ("chunk_step_s", "chunk s/step", ".4f"), ("scan_overhead_s", "scan ovh s", ".4f"),
            ("build_s", "build s", ".3f"), ("builds_per_step", "builds/step", ".3f"),
            ("production_s", "production s/step", ".4f"),
            ("builds_share", "builds share", ".2f"),
            ("calcforce_pairs_per_s", "calcforce pairs/s", ".3e"),
            ("production_pairs_per_s", "production pairs/s", ".3e")]
    print(table(rows, cols))
    path = write_json("breakdown", {"machine": machine(), "args": vars(args), "rows": rows})
    print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
