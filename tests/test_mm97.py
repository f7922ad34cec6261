"""The Morris & Monaghan (1997) switch (SPEC.md section 10): a per-particle alpha_a with
``d alpha_a/dt = -(alpha_a - alpha_min) sigma c_a / h_a + max(-div v_a, 0) (alpha - alpha_a)``.

- At rest, alpha decays to its floor as the exact exponential of rate sigma c / h.
- In a uniform compression (div v = -2k in 2-D) the rate is the formula's with that div v.
- On Sod the switch raises alpha at the shock, lets it decay in the gas the shock has not
  reached (alpha starts at the ceiling), and keeps the errors near the plain viscosity's.
"""

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import open_lattice, sod_switch_alpha

import jaxsph
from jaxsph.neighbors import allocate
from jaxsph.physics.forces import calcforce
from jaxsph.state import Params, Physics


def test_alpha_decays_at_rest_as_the_exact_exponential():
    # The leapfrog's predictor and kick update alpha by the midpoint rule: second order in dt.
    sigma, alpha_min = 0.2, 0.05
    worst = {}
    for dt in (2e-3, 1e-3):
        res = jaxsph.run("uniform", dim=1, n=64, t_end=0.4, viscosity_switch="mm97",
                         sigma=sigma, alpha_min=alpha_min, fixed_dt=dt, save_every=0.1)
        gamma = res.summary["gamma"]
        errs = []
        for f in res.frames:
            e, h = np.asarray(f["internal_energy"]), np.asarray(f["smoothing_length"])
            rate = sigma * np.sqrt(gamma * (gamma - 1.0) * e) / h
            exact = alpha_min + (1.0 - alpha_min) * np.exp(-rate * f["time"])
            errs.append(np.max(np.abs(f["alpha"] - exact) / exact))
        worst[dt] = max(errs)
        assert res.frames[-1]["alpha"].max() < 0.06  # several decay times: near the floor
    assert worst[1e-3] < 2e-4
    assert 3.5 < worst[2e-3] / worst[1e-3] < 4.5


def test_alpha_rate_in_a_uniform_compression():
    k = 0.3
    pos, inner, m, h, e = open_lattice(24)
    physics = Physics(dim=2, box=(1.0, 1.0), boundary="open", adaptive_h=False,
                      formulation="averaged", viscosity_switch="mm97")
    search, nbrs = allocate(physics, jnp.asarray(pos), jnp.asarray(h))
    params = Params.create(alpha=1.5, beta=3.0, alpha_min=0.1, sigma=0.15)
    alpha = np.linspace(0.2, 1.2, len(pos))
    d = calcforce(jnp.asarray(pos), jnp.asarray(-k * (pos - 0.5)), jnp.asarray(e),
                  jnp.asarray(m), jnp.asarray(h), nbrs, params, physics, search,
                  jnp.asarray(alpha))
    c = np.sqrt(5.0 / 3.0 * 2.0 / 3.0 * 1.5)
    expected = -(alpha - 0.1) * 0.15 * c / h + 2 * k * (1.5 - alpha)
    np.testing.assert_allclose(np.asarray(d.dalpha_dt)[inner], expected[inner],
                               atol=0.02 * 2 * k)
    with pytest.raises(ValueError, match="needs the particles' alpha"):
        calcforce(jnp.asarray(pos), jnp.zeros_like(jnp.asarray(pos)), jnp.asarray(e),
                  jnp.asarray(m), jnp.asarray(h), nbrs, params, physics, search)


def test_sod_switch_holds_alpha_at_the_shock_only(tmp_path):
    res, x, alpha = sod_switch_alpha(tmp_path, "mm97")
    f = res.frames[-1]
    shock = 0.3504  # the exact shock position at t = 0.2
    at_shock = alpha[np.abs(x - shock) < 0.02]
    assert at_shock.max() > 0.4
    # Gas the shock has not reached is at rest: its alpha has decayed from the start (the
    # ceiling, 1) as the exponential of rate sigma c / h.
    ahead = (x > shock + 0.05) & (x < 0.5)
    e, h = np.asarray(f["internal_energy"])[ahead], np.asarray(f["smoothing_length"])[ahead]
    rate = 0.1 * np.sqrt(1.4 * 0.4 * e) / h
    exact = 0.1 + 0.9 * np.exp(-rate * f["time"])
    np.testing.assert_allclose(alpha[ahead], exact, rtol=5e-3)
    assert alpha[ahead].max() < 0.6 * at_shock.max()
    l1 = res.summary["l1"]
    default = jaxsph.run("sod", n=360).summary["l1"]
    assert l1["v"] < default["v"]  # measured 6.92e-3 against 8.21e-3
    assert l1["rho"] < 1.2 * default["rho"]  # measured 4.09e-3 against 3.61e-3
    assert res.summary["conservation"]["energy"]["relative_change"] < 1e-4


@pytest.mark.slow
def test_the_switch_keeps_a_shear_flows_energy():
    # Measured (benchmarks/options.py, Gresho n = 64, t = 1): 75.3 % of the kinetic energy
    # kept with mm97, 35.8 % with no switch. The test runs n = 32 (8x cheaper; 92 s -> 13 s),
    # where the coarser vortex keeps less either way: measured 48.4 % and 16.5 %.
    kept = {s: jaxsph.run("gresho", n=32, viscosity_switch=s).summary["metrics"]
            ["kinetic_energy_kept"] for s in (None, "mm97")}
    assert kept[None] < 0.25
    assert kept["mm97"] > 0.4


def test_mm97_balsara_scales_the_switched_viscosity_by_balsaras_factor():
    """``mm97_balsara``: mm97's alpha and rate, and each pair's viscosity times Balsara's
    factor. A uniform compression (div v = -2k) with a rigid rotation (|curl v| = 2w) on
    top: the rotation adds no approach, so mm97's viscous force is the compression's, and
    Balsara's factor is 2k / (2k + 2w + 1e-4 c/h) everywhere in the interior."""
    k, w, dx = 0.3, 3.0, 1.0 / 24
    pos, inner, m, h, e = open_lattice(24)
    r = pos - 0.5
    v = -k * r + w * np.stack([-r[:, 1], r[:, 0]], -1)
    params = Params.create(alpha=1.5, beta=3.0, alpha_min=0.1, sigma=0.15)
    alpha = np.full(len(pos), 0.8)

    def derivs(**kw):
        physics = Physics(dim=2, box=(1.0, 1.0), boundary="open", adaptive_h=False,
                          formulation="averaged", **kw)
        search, nbrs = allocate(physics, jnp.asarray(pos), jnp.asarray(h))
        return calcforce(jnp.asarray(pos), jnp.asarray(v), jnp.asarray(e), jnp.asarray(m),
                         jnp.asarray(h), nbrs, params, physics, search,
                         jnp.asarray(alpha) if kw.get("viscosity_switch") else None)

    bare = np.asarray(derivs(viscosity=None).accel)
    mm = derivs(viscosity_switch="mm97")
    both = derivs(viscosity_switch="mm97_balsara")
    np.testing.assert_array_equal(np.asarray(both.dalpha_dt), np.asarray(mm.dalpha_dt))
    visc_mm = (np.asarray(mm.accel) - bare)[inner]
    visc_both = (np.asarray(both.accel) - bare)[inner]
    c = np.sqrt(5.0 / 3.0 * 2.0 / 3.0 * 1.5)
    f = 2 * k / (2 * k + 2 * w + 1e-4 * c / (1.2 * dx))
    big = np.linalg.norm(visc_mm, axis=1) > 0.1 * np.abs(visc_mm).max()
    ratio = np.sum(visc_both * visc_mm, axis=1)[big] / np.sum(visc_mm**2, axis=1)[big]
    np.testing.assert_allclose(ratio, f, rtol=0.03)
