"""Shared helpers for the benchmarks: machine description, tables, JSON output."""

from __future__ import annotations

import json
import os
import platform
import statistics
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


def machine() -> dict:
    import jax

    return {"platform": platform.platform(), "python": platform.python_version(),
            "cpus": os.cpu_count(), "jax": jax.__version__,
            "device": str(jax.devices()[0]), "processor": platform.processor()}


def median(xs):
    return statistics.median(xs)


def table(rows: list[dict], columns: list[tuple[str, str, str]]) -> str:
    """Format ``rows`` with ``columns`` = [(key, header, format)] ("-" where a row has no
    value)."""
    heads = [h for _, h, _ in columns]
    cells = [["-" if r.get(k) is None else format(r[k], f) if f else str(r[k])
              for k, _, f in columns] for r in rows]
    widths = [max(len(h), *(len(c[i]) for c in cells)) for i, h in enumerate(heads)]
    line = "  ".join(h.rjust(w) for h, w in zip(heads, widths, strict=True))
    sep = "  ".join("-" * w for w in widths)
    body = ["  ".join(c.rjust(w) for c, w in zip(row, widths, strict=True)) for row in cells]
    return "\n".join([line, sep, *body])


def write_json(name: str, payload: dict) -> Path:
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{name}.json"
    path.write_text(json.dumps(payload, indent=2, default=float))
    return path


def timed(fn, *args, repeats: int) -> float:
    """Median wall seconds of ``fn(*args)`` over ``repeats`` calls, after one call that
    compiles and warms it (each call waited for with ``block_until_ready``)."""
    import time

    import jax

    jax.block_until_ready(fn(*args))
    walls = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        walls.append(time.perf_counter() - t0)
    return median(walls)


def compiled_chunk(particles, params, physics, steps: int, search=None, nbrs=None,
                   place=None, dispatch=None):
    """A production chunk of ``steps`` steps (no observation), compiled at ``particles``
    as the driver runs it (:func:`jaxsph.integrate.compile_chunk`; ``dispatch`` as there):
    ``(compiled, state, nbrs, t_end, dt_min, compile_s)``;
    ``compiled(state, nbrs, params, t_end, dt_min)`` runs it. Prepares (allocates the list)
    unless ``search, nbrs`` given; ``place`` (:func:`jaxsph.shard.placer`) puts the
    particles, list and state on a mesh."""
    import time

    import jax
    import jax.numpy as jnp

    import jaxsph
    from jaxsph.integrate import bootstrap, compile_chunk

    if search is None:
        particles, search, nbrs = jaxsph.prepare(particles, params, physics)
    place = place or (lambda tree: tree)
    particles, nbrs = place(particles), place(nbrs)
    state = place(jax.jit(bootstrap, static_argnames=("physics", "search"))(
        particles, nbrs, params, physics=physics, search=search))
    t_end = jnp.asarray(1e9, physics.dtype)
    dt_min = jnp.asarray(0.0, physics.dtype)
    t0 = time.perf_counter()
    compiled = compile_chunk(physics, search, steps, state, nbrs, params, t_end, dt_min,
                             with_observe=False, dispatch=dispatch)
    return compiled, state, nbrs, t_end, dt_min, time.perf_counter() - t0


def time_chunks(compiled, state, nbrs, params, t_end, dt_min, repeats: int,
                steps: int = 0, physics=None, search=None, builds: list | None = None,
                dispatch=None):
    """Run a :func:`compiled_chunk` ``repeats`` times from ``state``: ``(wall seconds of each
    run, final state, final list, re-allocations)``. A run that overflows the neighbour
    list is re-run, untimed for the new compilation, on a list re-allocated as the driver
    does (when ``steps``, the chunk's, ``physics`` and ``search`` are given); any other
    status is an error. ``builds``, if given, gets each timed run's list builds."""
    import time

    import jax

    from jaxsph.integrate import NEIGHBOR_OVERFLOW, compile_chunk
    from jaxsph.neighbors import allocate

    times, s, nb, grown = [], state, nbrs, 0
    while len(times) < repeats:
        t0 = time.perf_counter()
        out = compiled(s, nb, params, t_end, dt_min)
        jax.block_until_ready(out[0])
        wall = time.perf_counter() - t0
        status, detail = int(out[2]), int(out[5])
        if status == NEIGHBOR_OVERFLOW and search is not None and grown < 3:
            p = out[0].particles  # the last good state of the chunk
            search, nb = allocate(physics, p.position, p.smoothing_length, search.settings,
                                  previous=search, grow=detail)
            s = out[0]
            compiled = compile_chunk(physics, search, steps, s, nb, params, t_end, dt_min,
                                     with_observe=False, dispatch=dispatch)
            grown += 1
            continue
        if status != 0:
            raise RuntimeError(f"benchmark run raised status {status}")
        times.append(wall)
        if builds is not None:
            builds.append(int(out[1].builds) - int(nb.builds))
        s, nb = out[0], out[1]
    return times, s, nb, grown
