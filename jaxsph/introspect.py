"""What a step compiles: its jaxpr, the equations in it and the name scopes they carry.

The optional terms of CALCFORCE (viscosity, its switch, the conductivity, the integral
gradients) are traced under name scopes of their own (:mod:`jaxsph.physics.forces`), so
:func:`scopes` of a step's jaxpr says which terms a scene compiled, and
:func:`count_equations` how large the step is (``benchmarks/bench_compile.py``).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterator

import jax

from .integrate import bootstrap, make_step
from .state import Params, Particles, Physics

# The name scopes of the optional terms, as the physics traces them.
TERM_SCOPES = ("viscosity", "viscosity_switch", "conductivity", "iad")


def _sub_jaxprs(value) -> Iterator:
    if isinstance(value, jax.extend.core.ClosedJaxpr):
        yield value.jaxpr
    elif isinstance(value, jax.extend.core.Jaxpr):
        yield value
    elif isinstance(value, tuple | list):
        for v in value:
            yield from _sub_jaxprs(v)


def equations(jaxpr) -> Iterator:
    """Every equation of ``jaxpr`` (a Jaxpr or ClosedJaxpr), those of the jaxprs nested in
    scans, conds, custom derivatives and calls included."""
    if isinstance(jaxpr, jax.extend.core.ClosedJaxpr):
        jaxpr = jaxpr.jaxpr
    for eqn in jaxpr.eqns:
        yield eqn
        for value in eqn.params.values():
            for sub in _sub_jaxprs(value):
                yield from equations(sub)


def count_equations(jaxpr) -> int:
    """The number of equations in ``jaxpr``, nested ones included."""
    return sum(1 for _ in equations(jaxpr))


def scopes(jaxpr) -> Counter:
    """How many equations sit under each name scope (every level of each name stack)."""
    out: Counter = Counter()
    for eqn in equations(jaxpr):
        for part in str(eqn.source_info.name_stack).split("/"):
            if part:
                out[part] += 1
    return out


def step_jaxpr(particles: Particles, params: Params, physics: Physics, settings=None):
    """``(closed jaxpr of one leapfrog step, the step, state, nbrs)`` at ``particles``:
    ``step(state, nbrs, params, t_end)`` is :func:`jaxsph.integrate.make_step`'s."""
    from .driver import prepare

    p, search, nbrs = prepare(particles, params, physics, settings)
    params = params.astype(physics.dtype)
    state = jax.jit(bootstrap, static_argnames=("physics", "search"))(
        p, nbrs, params, physics=physics, search=search)
    step = make_step(physics, search)
    t_end = jax.numpy.asarray(1e9, physics.dtype)
    return jax.make_jaxpr(step)(state, nbrs, params, t_end), step, state, nbrs
