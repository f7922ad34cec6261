"""Where a 3-D step's time goes: the pieces of the production step, each timed on its own.

On the periodic box of ``bench_box3d.py`` (M4, h = 1.2 dx, default physics: grad-h with
adaptive h) at each ``--n`` and precision, medians of ``--repeats`` calls of each piece,
compiled on its own (``jax.jit``). All the cases of one ``--n`` (pair kernels x precision)
are compiled first, then timed in rounds: a round calls every piece of every case once,
the cases in an order turned by one a round, so that a change in the shared machine's speed
falls on every case alike. ``f32 / f64`` (production and calcforce) is the median over the
rounds of a float32 case's speed over the float64 case of the same pair kernels within a
round. The pieces:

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
import time

import jax
import jax.numpy as jnp
from _common import ChunkRunner, compiled_chunk, machine, median, table, write_json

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


def _once(fn):
    """A zero-argument timer of ``fn()``: the wall seconds of one call, waited for."""

    def run() -> float:
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        return time.perf_counter() - t0

    jax.block_until_ready(fn())  # compiles and warms it
    return run


def at_rest(n: int, precision: str, steps: int, pair_kernels: str) -> tuple[dict, dict]:
    """The pieces on a lattice at rest (a fixed list: no rebuild anywhere): the row's fixed
    fields, and a timer of each piece (its seconds per call; the chunk's per step)."""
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
    chunk = _once(lambda: compiled(state, nb0, params, t_end, dt_min)[0])
    pieces = {
        "density_s": _once(lambda: dens_j(x, m, h, nbrs)),
        "calcforce_s": _once(lambda: force_j(x, v, e, m, h, nbrs, params)),
        "step_s": _once(lambda: step_j(state, nb0, params, t_end)[0]),
        "build_s": _once(lambda: build_j(x, h, nbrs)),
        "chunk_step_s": lambda: chunk() / steps}
    return {"particles": p.n, "neighbours": info["real_mean"], "slots": info["slots"]}, pieces


def production(n: int, precision: str, steps: int, pair_kernels: str) -> ChunkRunner:
    """The runner of the chunk on the box with 5 % velocity noise: consecutive chunks of one
    run (list builds included; :class:`ChunkRunner`)."""
    _, params, physics, search, _, compiled, s, nb, t_end, dt_min = _setup(
        n, precision, 0.05, steps, pair_kernels)
    return ChunkRunner(compiled, s, nb, params, t_end, dt_min, steps, physics, search)


def setup(n: int, precision: str, steps: int, pair_kernels: str) -> dict:
    """One case compiled: its row's fixed fields, its pieces' timers and its runs."""
    fixed, pieces = at_rest(n, precision, steps, pair_kernels)
    runner = production(n, precision, steps, pair_kernels)
    pieces["production_s"] = lambda: runner.run() / steps
    return {"row": {"n_side": n, "pair_kernels": pair_kernels, "precision": precision,
                    **fixed},
            "pieces": pieces, "runs": {k: [] for k in pieces}, "runner": runner,
            "steps": steps}


def timed_rounds(cases: list[dict], repeats: int) -> None:
    """``repeats`` rounds, each calling every piece of every case once, the cases' order
    turned by one a round."""
    for r in range(repeats):
        k = r % len(cases)
        for case in cases[k:] + cases[:k]:
            for name, fn in case["pieces"].items():
                case["runs"][name].append(fn())


def finish(case: dict) -> dict:
    """The row of a timed case: the medians of its pieces and what follows from them."""
    row, runner = case["row"], case["runner"]
    row.update({k: median(v) for k, v in case["runs"].items()})
    row["builds_per_step"] = float(sum(runner.builds)) / (case["steps"] * len(runner.builds))
    row["reallocations"] = runner.grown
    pairs = row["particles"] * row["neighbours"]
    row["forces_s"] = row["calcforce_s"] - row["density_s"]
    row["scan_overhead_s"] = row["chunk_step_s"] - row["step_s"]
    row["builds_share"] = row["builds_per_step"] * row["build_s"] / row["production_s"]
    row["calcforce_pairs_per_s"] = pairs / row["calcforce_s"]
    row["production_pairs_per_s"] = pairs / row["production_s"]
    row["build_us_per_particle"] = 1e6 * row["build_s"] / row["particles"]
    return row


def f32_over_f64(cases: list[dict]) -> None:
    """Each float32 row's ``f32_over_f64`` and ``calcforce_f32_over_f64``: the median over
    the rounds of the float64 case's time over its own, within a round."""
    for c in cases:
        if c["row"]["precision"] != "f32":
            continue
        f64 = next((d for d in cases if d["row"]["precision"] == "f64"
                    and d["row"]["pair_kernels"] == c["row"]["pair_kernels"]), None)
        if f64 is None:
            continue
        for key, out in (("production_s", "f32_over_f64"),
                         ("calcforce_s", "calcforce_f32_over_f64")):
            c["row"][out] = median([a / b for a, b in zip(f64["runs"][key], c["runs"][key],
                                                          strict=True)])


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
        cases = []
        for pk in args.pair_kernels:
            for precision in args.precision:
                cases.append(setup(n, precision, args.steps, pk))
                print(f"compiled: {n}^3 {pk} {precision}", flush=True)
        timed_rounds(cases, args.repeats)
        rows.extend(finish(c) for c in cases)
        f32_over_f64(cases)
        print(f"done: {n}^3", flush=True)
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
            ("production_pairs_per_s", "production pairs/s", ".3e"),
            ("calcforce_f32_over_f64", "calcforce f32/f64", ".2f"),
            ("f32_over_f64", "production f32/f64", ".2f")]
    print(table(rows, cols))
    path = write_json("breakdown", {"machine": machine(), "args": vars(args), "rows": rows})
    print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
