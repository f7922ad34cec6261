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


class ChunkRunner:
    """Consecutive timed runs of a :func:`compiled_chunk`, one per :meth:`run`, from
    ``state``: each run starts where the last one ended (``state``, ``nbrs``). A run that
    overflows the neighbour list is re-run, untimed for the new compilation, on a list
    re-allocated as the driver does (when ``steps``, the chunk's, ``physics`` and ``search``
    are given; at most 3 times); any other status is an error. ``grown``: the
    re-allocations so far; ``builds``: each timed run's list builds."""

    def __init__(self, compiled, state, nbrs, params, t_end, dt_min, steps: int = 0,
                 physics=None, search=None, dispatch=None):
        self.compiled, self.state, self.nbrs = compiled, state, nbrs
        self.params, self.t_end, self.dt_min = params, t_end, dt_min
        self.steps, self.physics, self.search, self.dispatch = steps, physics, search, dispatch
        self.grown, self.builds = 0, []

    def run(self) -> float:
        """One timed run: its wall seconds."""
        import time

        import jax

        from jaxsph.integrate import NEIGHBOR_OVERFLOW, compile_chunk
        from jaxsph.neighbors import allocate

        while True:
            t0 = time.perf_counter()
            out = self.compiled(self.state, self.nbrs, self.params, self.t_end, self.dt_min)
            jax.block_until_ready(out[0])
            wall = time.perf_counter() - t0
            status, detail = int(out[2]), int(out[5])
            if (status == NEIGHBOR_OVERFLOW and self.search is not None
                    and self.grown < 3):
                p = out[0].particles  # the last good state of the chunk
                self.search, self.nbrs = allocate(
                    self.physics, p.position, p.smoothing_length, self.search.settings,
                    previous=self.search, grow=detail)
                self.state = out[0]
                self.compiled = compile_chunk(self.physics, self.search, self.steps,
                                              self.state, self.nbrs, self.params,
                                              self.t_end, self.dt_min, with_observe=False,
                                              dispatch=self.dispatch)
                self.grown += 1
                continue
            if status != 0:
                raise RuntimeError(f"benchmark run raised status {status}")
            self.builds.append(int(out[1].builds) - int(self.nbrs.builds))
            self.state, self.nbrs = out[0], out[1]
            return wall


def time_chunks(compiled, state, nbrs, params, t_end, dt_min, repeats: int,
                steps: int = 0, physics=None, search=None, builds: list | None = None,
                dispatch=None):
    """Run a :func:`compiled_chunk` ``repeats`` times from ``state`` (:class:`ChunkRunner`):
    ``(wall seconds of each run, final state, final list, re-allocations)``. ``builds``, if
    given, gets each timed run's list builds."""
    runner = ChunkRunner(compiled, state, nbrs, params, t_end, dt_min, steps, physics, search,
                         dispatch)
    times = [runner.run() for _ in range(repeats)]
    if builds is not None:
        builds.extend(runner.builds)
    return times, runner.state, runner.nbrs, runner.grown
