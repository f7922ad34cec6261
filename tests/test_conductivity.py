"""Artificial conductivity (Price 2008; SPEC.md section 10), on fields with known answers.

- The velocity signal's term in a uniform compression ``v = -k x`` of a quadratic ``e`` is, in
  the continuum, ``de/dt = alpha_u k h^2 e'' / 2`` (M4's second moment is ``h^2/3``; derivation
  in the test), so a lattice interior must give that.
- Both signals exchange heat pair by pair: the total ``sum_a m_a de_a/dt`` of the term is zero
  to round-off on a disordered cloud, and heat flows from the hotter particle.
- The pressure signal vanishes where the pressure is uniform, whatever e does.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsph.neighbors import allocate
from jaxsph.physics.forces import calcforce
from jaxsph.state import Params, Physics

FORCES = jax.jit(calcforce, static_argnames=("physics", "search"))


def _conduction(pos, vel, e, m, h, physics, alpha_u=1.0):
    """The conductivity's share of de/dt: calcforce with it minus without."""
    search, nbrs = allocate(physics, jnp.asarray(pos), jnp.asarray(h))
    params = Params.create(alpha_u=alpha_u)
    args = (jnp.asarray(pos), jnp.asarray(vel), jnp.asarray(e), jnp.asarray(m),
            jnp.asarray(h), nbrs, params)
    on = FORCES(*args, physics, search)
    off = FORCES(*args, physics.replace(conductivity=None), search)
    np.testing.assert_array_equal(np.asarray(on.accel), np.asarray(off.accel))
    return np.asarray(on.dedt - off.dedt), on


@pytest.mark.parametrize("eta,rtol", [(2.0, 1e-9), (1.2, 0.04)])
def test_velocity_signal_matches_the_continuum_diffusion(eta, rtol):
    # Continuum: v_sig = |v_ab . rhat| = k r for every pair, e_a - e_b = e'(x_a) x_ab - x_ab^2
    # e''/2, F = dW/dr, so de/dt = alpha_u sum_b (m_b/rho) k r (e_a - e_b) F -> the odd part
    # cancels and -alpha_u k e''/2 int |x|^3 W'(|x|) dx = alpha_u k e''/2 * 3 int x^2 W dx,
    # with int x^2 W dx = h^2/3 for M4 (four unit boxes of width h convolved: 4 h^2/12).
    # At h = 2 dx the M4 lattice sums are the integrals exactly (B-spline knots on the
    # lattice); at h = 1.2 dx they are 3.0 % high.
    n, k, alpha_u = 240, 0.7, 0.8
    dx = 1.0 / n
    x = (np.arange(n) + 0.5) * dx
    h = np.full(n, eta * dx)
    physics = Physics(dim=1, box=(1.0,), boundary="open", adaptive_h=False,
                      formulation="averaged", viscosity=None, conductivity="velocity")
    e = 1.0 + 0.5 * (x - 0.5) ** 2  # e'' = 1
    de, _ = _conduction(x[:, None], (-k * (x - 0.5))[:, None], e, np.full(n, dx), h,
                        physics, alpha_u)
    inner = np.abs(x - 0.5) < 0.5 - 4 * h[0]
    expected = alpha_u * k * h[0] ** 2 / 2
    np.testing.assert_allclose(de[inner], expected, rtol=rtol)
    # Receding pairs (an expansion) carry no heat with this signal.
    de_out, _ = _conduction(x[:, None], (k * (x - 0.5))[:, None], e, np.full(n, dx), h,
                            physics, alpha_u)
    np.testing.assert_array_equal(de_out, 0.0)


@pytest.mark.parametrize("signal", ["price2008", "velocity"])
def test_heat_exchange_is_pairwise_and_conserves_energy(signal):
    rng = np.random.default_rng(3)
    side = 16
    dx = 1.0 / side
    ax = (np.arange(side) + 0.5) * dx
    pos = np.stack(np.meshgrid(ax, ax, indexing="ij"), -1).reshape(-1, 2)
    pos = np.mod(pos + rng.uniform(-0.3, 0.3, pos.shape) * dx, 1.0)
    n = len(pos)
    m = rng.uniform(0.5, 1.5, n) * dx * dx
    e = rng.uniform(0.5, 2.0, n)
    vel = rng.normal(0.0, 0.3, (n, 2))
    physics = Physics(dim=2, box=(1.0, 1.0), conductivity=signal)
    de, d = _conduction(pos, vel, e, m, np.full(n, 1.2 * dx), physics)
    assert np.max(np.abs(de)) > 1e-2  # the term acts
    total = np.sum(m * de)
    assert abs(total) < 1e-13 * np.sum(m * np.abs(de))
    # The hottest particle loses heat, the coldest gains it.
    assert de[np.argmax(e)] < 0 < de[np.argmin(e)]
    assert np.all(np.isfinite(np.asarray(d.dedt)))


def test_pressure_signal_vanishes_where_pressure_is_uniform():
    # A contact at rest: density 4 : 1 by particle mass, e 1 : 4, so P is uniform except
    # where the kernel sums straddle the contact.
    n = 200
    dx = 1.0 / n
    x = (np.arange(n) + 0.5) * dx
    left = np.abs(x - 0.5) < 0.25
    m = np.where(left, 4.0, 1.0) * dx
    e = np.where(left, 1.0, 4.0)
    physics = Physics(dim=1, box=(1.0,), viscosity=None, conductivity="price2008")
    de, d = _conduction(x[:, None], np.zeros((n, 1)), e, m, np.full(n, 1.2 * dx), physics)
    P = np.asarray(d.pressure)
    far = np.minimum(np.abs(x - 0.25), np.abs(x - 0.75)) > 6 * 1.2 * dx
    assert np.ptp(P[far & left]) < 1e-12 and np.ptp(P[far & ~left]) < 1e-12
    np.testing.assert_array_equal(de[far], 0.0)
    near = np.abs(x - 0.75) < 2 * dx
    assert np.all(de[near & ~left] < 0) and np.all(de[near & left] > 0)  # hot side loses


def test_gradients_through_the_conductivity_are_finite_where_it_vanishes():
    n = 64
    dx = 1.0 / n
    x = ((np.arange(n) + 0.5) * dx)[:, None]
    physics = Physics(dim=1, box=(1.0,), conductivity="price2008")
    search, nbrs = allocate(physics, jnp.asarray(x), jnp.full(n, 1.2 * dx))

    def total(alpha_u, e):
        params = Params(jnp.asarray(1.0), jnp.asarray(2.0), jnp.asarray(5.0 / 3.0), alpha_u)
        d = FORCES(jnp.asarray(x), jnp.zeros((n, 1)), e, jnp.full(n, dx),
                      jnp.full(n, 1.2 * dx), nbrs, params, physics, search)
        return jnp.sum(d.dedt ** 2) + jnp.sum(d.dedt)

    g_u, g_e = jax.jit(jax.grad(total, argnums=(0, 1)))(jnp.asarray(1.0), jnp.ones(n))
    assert np.isfinite(float(g_u)) and np.all(np.isfinite(np.asarray(g_e)))


def _sod_contact(**kw):
    import jaxsph
    from jaxsph.reference.riemann import RiemannState, star_state, wave_speeds

    res = jaxsph.run("sod", n=360, **kw)
    f = res.frames[-1]
    left, right = RiemannState(1.0, 0.0, 1.0), RiemannState(0.125, 0.0, 0.1)
    p_star = star_state(left, right, 1.4)[0]
    x_c = wave_speeds(left, right, 1.4)["contact"] * float(f["time"])
    near = np.abs(np.asarray(f["position"])[:, 0] - x_c) < 0.03
    blip = np.max(np.abs(np.asarray(f["pressure"])[near] - p_star)) / p_star
    return blip, res.summary


def test_price2008_flattens_the_pressure_blip_at_sods_contact():
    # Measured (benchmarks/options.py, n = 360): the blip max |P - p*|/p* near the contact
    # falls from 0.109 to 0.029, L1(P) from 4.38e-3 to 4.09e-3; energy is conserved as before.
    blip_off, s_off = _sod_contact()
    blip_on, s_on = _sod_contact(conductivity="price2008")
    assert blip_off > 0.08  # the textbook blip is there without the term
    assert blip_on < 0.4 * blip_off
    assert s_on["l1"]["P"] < s_off["l1"]["P"]
    for s in (s_off, s_on):
        assert s["conservation"]["energy"]["relative_change"] < 1e-5
    assert s_on["physics"]["conductivity"] == "price2008" and s_on["alpha_u"] == 1.0


@pytest.mark.slow
def test_price2008_flattens_the_pressure_of_the_square():
    # Measured (benchmarks/options.py, n = 64, t = 1): max |P - p|/p 0.381 -> 0.072,
    # L1(P)/p 0.036 -> 0.015. The test runs n = 32 (81 s -> 17 s): measured 0.417 -> 0.069
    # and 0.064 -> 0.018.
    import jaxsph

    m = {c: jaxsph.run("square", n=32, conductivity=c).summary["metrics"]
         for c in (None, "price2008")}
    assert m["price2008"]["max_p_deviation"] < 0.3 * m[None]["max_p_deviation"]
    assert m["price2008"]["l1_p_relative"] < 0.6 * m[None]["l1_p_relative"]
