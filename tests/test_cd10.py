"""The Cullen & Dehnen (2010) switch (``viscosity_switch="cd10"``, Phantom's form): the local
alpha ``clip(10 h^2 xi max(-d(div v)/dt, 0) / c^2, alpha_min, alpha)`` with ``d(div v)/dt =
div a - tr(grad v . grad v)`` from the last evaluation's accelerations and the limiter
``xi = max(-div v, 0)^2 / (max(-div v, 0)^2 + |curl v|^2)``; alpha jumps up to it at once and
decays towards it as ``exp(-sigma c dt / h)``.

- A uniform compression with a known deceleration gives the formula's alpha_loc.
- A rigid rotation (div v = 0, and d(div v)/dt = 0 with its centripetal acceleration)
  gives alpha_min: the limiter and the rate each hold it at the floor.
- At rest alpha decays to the floor as the exact exponential.
- On Sod it rises at the shock only; the gas ahead keeps the floor.
- The Gresho vortex keeps more of its kinetic energy than with mm97 [slow].
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import open_lattice, sod_switch_alpha

import jaxsph
from jaxsph import driver
from jaxsph.integrate import bootstrap, make_step
from jaxsph.neighbors import allocate
from jaxsph.physics.forces import calcforce
from jaxsph.scenes import make_scene
from jaxsph.state import Params, Particles, Physics


def _lattice(n=24):
    pos, inner, m, h, e = open_lattice(n)
    physics = Physics(dim=2, box=(1.0, 1.0), boundary="open", adaptive_h=False,
                      formulation="averaged", viscosity_switch="cd10")
    search, nbrs = allocate(physics, jnp.asarray(pos), jnp.asarray(h))
    return pos, inner, m, h, e, physics, search, nbrs


def _alpha_loc(v, a, alpha, params, lattice):
    pos, _, m, h, e, physics, search, nbrs = lattice
    d = calcforce(jnp.asarray(pos), jnp.asarray(v), jnp.asarray(e), jnp.asarray(m),
                  jnp.asarray(h), nbrs, params, physics, search, jnp.asarray(alpha),
                  jnp.asarray(a))
    return np.asarray(d.alpha_loc)


def test_alpha_loc_in_a_uniform_compression():
    lat = _lattice()
    pos, inner, h = lat[0], lat[1], lat[3]
    k, q = 0.3, 16.0
    params = Params.create(alpha=1.5, beta=3.0, alpha_min=0.1, sigma=0.1)
    # v = -k (x - x0), a = -q (x - x0): div v = -2k, tr(grad v . grad v) = 2k^2, div a = -2q.
    loc = _alpha_loc(-k * (pos - 0.5), -q * (pos - 0.5), np.full(len(pos), 0.1), params, lat)
    c2 = 5.0 / 3.0 * 2.0 / 3.0 * 1.5
    expected = 10.0 * h**2 * (2 * q + 2 * k * k) / c2  # 0.48
    np.testing.assert_allclose(loc[inner], expected[inner], rtol=0.03)
    # an expansion (the rate of opposite sign) leaves the floor
    loc = _alpha_loc(k * (pos - 0.5), q * (pos - 0.5), np.full(len(pos), 0.1), params, lat)
    np.testing.assert_array_equal(loc[inner], 0.1)
    # a stronger compression is capped at the ceiling
    loc = _alpha_loc(-k * (pos - 0.5), -10 * q * (pos - 0.5), np.full(len(pos), 0.1), params,
                     lat)
    np.testing.assert_array_equal(loc[inner], 1.5)
    with pytest.raises(ValueError, match="needs the particles' alpha"):
        calcforce(jnp.asarray(pos), jnp.zeros_like(jnp.asarray(pos)), jnp.asarray(lat[4]),
                  jnp.asarray(lat[2]), jnp.asarray(h), lat[7], params, lat[5], lat[6])


def test_a_rigid_rotation_stays_at_the_floor():
    lat = _lattice()
    pos, inner = lat[0], lat[1]
    w = 3.0
    r = pos - 0.5
    v = w * np.stack([-r[:, 1], r[:, 0]], -1)
    params = Params.create(alpha=1.5, beta=3.0, alpha_min=0.05)
    # with its centripetal acceleration d(div v)/dt = -2 w^2 + 2 w^2 = 0; with a
    # converging acceleration on top the rate is negative, but div v = 0 makes xi = 0
    for a in (-w * w * r, -w * w * r - 20.0 * r):
        loc = _alpha_loc(v, a, np.full(len(pos), 0.05), params, lat)
        assert np.max(np.abs(loc[inner] - 0.05)) < 1e-6
    # the same converging acceleration without the rotation's shear does raise it
    loc = _alpha_loc(-0.1 * r, -w * w * r - 20.0 * r, np.full(len(pos), 0.05), params, lat)
    assert loc[inner].min() > 0.2


def test_alpha_decays_at_rest_as_the_exact_exponential():
    sc = make_scene("uniform", dim=1, n=64, viscosity_switch="cd10", sigma=0.2,
                    alpha_min=0.05)
    p0 = sc.particles
    p0 = Particles(p0.position, p0.velocity, p0.internal_energy, p0.mass,
                   p0.smoothing_length, jnp.ones_like(p0.internal_energy))
    particles, search, nbrs = driver.prepare(p0, sc.params, sc.physics)
    dt, steps = 1e-2, 40
    state = bootstrap(particles, nbrs, sc.params, sc.physics, search)
    np.testing.assert_array_equal(np.asarray(state.particles.alpha), 1.0)
    step = jax.jit(make_step(sc.physics, search, fixed_dt=dt))
    for _ in range(steps):
        state, nbrs = step(state, nbrs, sc.params, jnp.asarray(np.inf))
    gamma = float(sc.params.gamma)
    e, h = np.asarray(state.particles.internal_energy), np.asarray(state.derivs.smoothing_length)
    rate = 0.2 * np.sqrt(gamma * (gamma - 1.0) * e) / h
    exact = 0.05 + 0.95 * np.exp(-rate * dt * steps)
    np.testing.assert_allclose(np.asarray(state.particles.alpha), exact, rtol=1e-10)
    assert exact.max() < 0.5  # it has decayed well away from the start


def test_sod_raises_alpha_at_the_shock_only(tmp_path):
    res, x, alpha = sod_switch_alpha(tmp_path, "cd10")
    shock = 0.3504  # the exact shock position at t = 0.2
    assert alpha[np.abs(x - shock) < 0.02].max() > 0.5
    # the gas ahead of the shock (beyond its precursor) is at rest and was never raised:
    # the floor, exactly
    ahead = (x > shock + 0.1) & (x < 0.5)
    np.testing.assert_allclose(alpha[ahead], 0.1, rtol=1e-12)
    # behind the shock, in the plateau it has left, alpha has decayed
    behind = (x > 0.05) & (x < shock - 0.08)
    assert alpha[behind].max() < 0.5 * alpha[np.abs(x - shock) < 0.02].max()
    l1 = res.summary["l1"]
    assert l1["rho"] < 5e-3 and l1["v"] < 1e-2
    assert res.summary["conservation"]["energy"]["relative_change"] < 1e-4


@pytest.mark.slow
def test_the_switch_keeps_a_shear_flows_energy():
    # Measured (benchmarks/options.py, Gresho n = 64, t = 1): 85.6 % of the kinetic energy
    # kept with cd10 (L1(v_phi) 0.036), 75.3 % with mm97 (0.060). The test runs n = 32
    # (41 s -> 6 s): measured 74.1 % kept, L1(v_phi) 0.066 (mm97 there: 48.4 %, 0.130; no
    # switch: 16.5 %, 0.230).
    m = jaxsph.run("gresho", n=32, viscosity_switch="cd10").summary["metrics"]
    assert m["kinetic_energy_kept"] > 0.7
    assert m["l1_v_phi"] < 0.08
