"""A scene compiles only the terms it asks for (issue: model only what a scene requires).

Each optional term of CALCFORCE is traced under its own name scope; a step whose physics
switches a term off must hold no equation under that scope (and fewer equations in all),
and must not read the term's differentiable constant.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsph
from jaxsph.introspect import TERM_SCOPES, count_equations, scopes, step_jaxpr

FULL = {"conductivity": "price2008", "viscosity_switch": "balsara", "gradient": "iad"}
OFF = {"viscosity": {"viscosity": None, "viscosity_switch": None},
       "viscosity_switch": {"viscosity_switch": None},
       "conductivity": {"conductivity": None},
       "iad": {"gradient": "kernel"}}


@pytest.fixture(scope="module")
def full():
    scene = jaxsph.make_scene("square", n=16, **FULL)
    jaxpr, *_ = step_jaxpr(scene.particles, scene.params, scene.physics)
    return scene, jaxpr


def test_the_fullest_step_traces_every_term(full):
    _, jaxpr = full
    found = scopes(jaxpr)
    for term in TERM_SCOPES:
        assert found[term] > 0, term


@pytest.mark.parametrize("term", TERM_SCOPES)
def test_a_switched_off_term_leaves_no_trace(full, term):
    scene, jaxpr = full
    off = scene.physics.replace(**OFF[term])
    jaxpr_off, *_ = step_jaxpr(scene.particles, scene.params, off)
    found = scopes(jaxpr_off)
    assert found[term] == 0
    assert count_equations(jaxpr_off) < count_equations(jaxpr)
    for other in TERM_SCOPES:  # the others are still there
        if other != term and not (term == "viscosity" and other == "viscosity_switch"):
            assert found[other] > 0, other


def test_a_switched_off_term_never_reads_its_constant():
    # With the conductivity off, alpha_u = NaN changes nothing; with it on, it poisons de/dt.
    scene = jaxsph.make_scene("square", n=16)
    results = {}
    for conductivity in (None, "price2008"):
        physics = scene.physics.replace(conductivity=conductivity)
        _, step, state, nbrs = step_jaxpr(scene.particles, scene.params, physics)
        step = jax.jit(step)
        p = scene.params
        runs = [step(state, nbrs, q, jnp.asarray(1.0))[0].particles.internal_energy
                for q in (p, jaxsph.Params(p.alpha, p.beta, p.gamma, jnp.nan))]
        results[conductivity] = tuple(np.asarray(r) for r in runs)
    ok, nan = results[None]
    np.testing.assert_array_equal(ok, nan)
    assert np.isnan(results["price2008"][1]).any()
