"""The initial h solve on the host (jaxsph.physics.host_h) against the device's solve."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsph
from jaxsph.pairs import make_pairs
from jaxsph.physics import host_h
from jaxsph.physics.density import solve_smoothing_length


def _jittered_box(dim, n, boundary, seed=0, **physics_options):
    """A lattice of n^dim in the unit box, jittered by 0.2 dx, with h 1.3x the solved one."""
    rng = np.random.default_rng(seed)
    dx = 1.0 / n
    ax = (np.arange(n) + 0.5) * dx
    pos = np.stack(np.meshgrid(*([ax] * dim), indexing="ij"), -1).reshape(-1, dim)
    pos = np.clip(pos + rng.uniform(-0.2, 0.2, pos.shape) * dx, 1e-3 * dx, 1.0 - 1e-3 * dx)
    count = pos.shape[0]
    physics = jaxsph.Physics(dim=dim, box=(1.0,) * dim, boundary=boundary, **physics_options)
    p = jaxsph.Particles(jnp.asarray(pos), jnp.zeros((count, dim)), jnp.ones(count),
                         jnp.asarray(rng.uniform(0.8, 1.2, count) * dx**dim),
                         jnp.full(count, 1.3 * 1.2 * dx))
    return p, physics


def _sod(**kw):
    sc = jaxsph.make_scene("sod", **kw)
    return sc.particles, sc.physics


def _f32(p, physics):
    return p, physics.replace(precision="f32")


CASES = {
    "sod mirror": lambda: _sod(n=300),
    "sod walls": lambda: _sod(n=200, boundary="walls"),
    "sod open": lambda: _sod(n=200, boundary="open"),
    "2-D walls and corners": lambda: _jittered_box(2, 14, "walls"),
    "2-D wall below, periodic x": lambda: _jittered_box(2, 14, ("periodic", ("wall", "open"))),
    "3-D periodic": lambda: _jittered_box(3, 10, None),
    "2-D periodic, m6": lambda: _jittered_box(2, 24, None, kernel="m6"),
    "sod f32": lambda: _f32(*_sod(n=200)),
}


@pytest.mark.parametrize("case", list(CASES))
def test_the_host_solve_gives_the_device_s_h(case, monkeypatch):
    """prepare's host solve and its device solve (with HOST_PAIRS just below the system's
    estimate) reach the same
    h to round-off, and the device's own sums on the host's list find its residual within
    h_tol, the mirror ghosts of the walls included."""
    p, physics = CASES[case]()
    params = jaxsph.Params.create()
    calls = []
    solve = host_h.solve_h_host
    monkeypatch.setattr(host_h, "solve_h_host", lambda *a, **k: calls.append(1) or solve(*a, **k))
    p_host, search, nbrs = jaxsph.prepare(p, params, physics)
    assert calls == [1]
    est = host_h.expected_pairs(physics, p.n, search.radius(1.0, search.settings.cutoff_margin))
    assert est <= host_h.HOST_PAIRS
    monkeypatch.setattr(host_h, "HOST_PAIRS", int(est) - 1)  # one pair past the bound
    p_dev, _, _ = jaxsph.prepare(p, params, physics)
    assert calls == [1]  # the device solved this one
    h_host = np.asarray(p_host.smoothing_length)
    f64 = physics.precision == "f64"
    assert h_host.dtype == (np.float64 if f64 else np.float32)
    np.testing.assert_allclose(h_host, np.asarray(p_dev.smoothing_length),
                               rtol=1e-12 if f64 else 1e-5)
    h0 = np.asarray(p.smoothing_length)
    assert np.max(np.abs(h_host / h0 - 1.0)) > 0.05  # the guess was off: the solve moved h
    @jax.jit
    def residual(p, nbrs):
        blocks, bits = make_pairs(p.position, nbrs, search)
        return solve_smoothing_length(blocks, p.mass, p.smoothing_length, physics,
                                      iterations=1)[3], bits

    res, bits = residual(p_host, nbrs)
    assert int(bits) == 0
    assert float(res) <= physics.h_tolerance


def test_the_pair_estimate_follows_a_lattice_s_count():
    """expected_pairs (which picks the host or the device solve) is within 15 % of the
    pairs a 3-D and a 2-D lattice have within the reach."""
    from jaxsph.neighbors import _host_pairs

    for dim, n in ((3, 12), (2, 40)):
        p, physics = _jittered_box(dim, n, None)
        dx = 1.0 / n
        reach = 2.5
        a, _ = _host_pairs(physics, np.asarray(p.position),
                           np.full(n**dim, reach * physics.eta_h * dx))
        est = host_h.expected_pairs(physics, n**dim, reach)
        assert abs(est / a.size - 1.0) < 0.15, (dim, est, a.size)


def test_a_solve_whose_h_grows_without_end_stops_with_a_message():
    """A particle alone has no density to meet (its own term falls as fast as the target):
    h doubles at every Newton step, and the solve gives up after its searches, saying why."""
    physics = jaxsph.Physics(dim=1, box=(100.0,), boundary="open")
    with pytest.raises(ValueError, match="needed more than 20 neighbour searches"):
        host_h.solve_h_host(physics, np.array([[1.0]]), np.ones(1), np.full(1, 0.1), 2.5)


def test_a_run_from_the_host_s_h_ends_where_one_from_the_device_s_does(monkeypatch):
    """Sod with walls (its ghosts in the solve) run from each solve's h: the same steps, and
    final fields equal to round-off (the solves differ in their last bits, and 150 steps
    through a shock carry that little further)."""
    runs = []
    for bound in (host_h.HOST_PAIRS, 0):
        monkeypatch.setattr(host_h, "HOST_PAIRS", bound)
        runs.append(jaxsph.run("sod", n=200, boundary="walls", t_end=0.05))
    host, dev = runs
    assert host.stats.steps == dev.stats.steps > 100
    for key in ("position", "velocity", "internal_energy", "density", "smoothing_length"):
        a, b = host.frames[-1][key], dev.frames[-1][key]
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-11 * np.max(np.abs(b)), err_msg=key)
