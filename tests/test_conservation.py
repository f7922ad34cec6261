"""Invariants of SPEC.md section 9: momentum, energy, rest, permutation."""

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import total_energy, total_momentum

import jaxsph
from jaxsph.metrics import observed_order


@pytest.mark.parametrize("formulation", ["gradh", "averaged"])
def test_sod_conserves_linear_momentum_to_round_off(formulation):
    # Moving states: the default Sod box is mirror-symmetric, so its total momentum would
    # stay zero even for a non-conservative force; these states break the symmetry.
    res = jaxsph.run("sod", n=180, t_end=0.1, formulation=formulation, chunk_steps=25,
                     v_left=0.3, v_right=-0.1)
    frames = res.frames
    scale = max(np.sum(f["mass"] * np.abs(f["velocity"][:, 0])) for f in frames)
    assert scale > 0.05  # the flow does move
    p0 = total_momentum(frames[0])
    drift = max(np.linalg.norm(total_momentum(f) - p0) for f in frames)
    assert drift / scale < 1e-12
    assert res.summary["conservation"]["momentum"]["relative_change"] < 1e-12


def test_noisy_2d_lattice_conserves_linear_momentum_to_round_off():
    res = jaxsph.run("uniform", dim=2, n=16, t_end=0.1, velocity_noise=0.3, seed=3,
                     chunk_steps=20)
    frames = res.frames
    scale = max(np.sum(f["mass"] * np.linalg.norm(f["velocity"], axis=1)) for f in frames)
    p0 = total_momentum(frames[0])
    drift = max(np.linalg.norm(total_momentum(f) - p0) for f in frames)
    assert drift / scale < 1e-12
    # The flow is not trivially symmetric: momentum of the left half changes.
    left0 = frames[0]["position"][:, 0] < 0.5
    half0 = total_momentum({k: v[left0] for k, v in frames[0].items() if k in ("mass",
                                                                                "velocity")})
    half1 = total_momentum({k: v[left0] for k, v in frames[-1].items() if k in ("mass",
                                                                                 "velocity")})
    assert np.linalg.norm(half1 - half0) > 1e3 * drift


def _energy_error(dt, n=180, t_end=0.06, **kw):
    res = jaxsph.run("sod", n=n, t_end=t_end, fixed_dt=dt, chunk_steps=50, **kw)
    e0 = total_energy(res.frames[0])
    return max(abs(total_energy(f) - e0) / e0 for f in res.frames)


def test_sod_energy_error_is_bounded_and_shrinks_with_dt():
    dts = [4e-4, 2e-4, 1e-4]
    errs = [_energy_error(dt) for dt in dts]
    assert all(e < 1e-3 for e in errs)  # bounded
    assert errs[0] > errs[1] > errs[2]  # shrinks with dt
    order = observed_order([1 / dt for dt in dts], errs)
    assert order > 1.7, f"energy error order {order:.2f} (errors {errs})"


def test_smooth_flow_energy_error_is_second_order():
    """A smooth flow (random subsonic velocities on a 2-D lattice): error ~ dt^2."""
    errs = []
    dts = [2e-3, 1e-3, 5e-4]
    for dt in dts:
        res = jaxsph.run("uniform", dim=2, n=16, t_end=0.08, velocity_noise=0.05,
                         fixed_dt=dt, chunk_steps=20, viscosity=None)
        e0 = total_energy(res.frames[0])
        errs.append(max(abs(total_energy(f) - e0) / e0 for f in res.frames))
    order = observed_order([1 / dt for dt in dts], errs)
    assert 1.8 < order < 2.3, f"order {order:.2f}, errors {errs}"


@pytest.mark.parametrize("dim,n", [(1, 32), (2, 12), (3, 8)])
def test_uniform_medium_stays_at_rest(dim, n):
    """A lattice at rest: |a| <= 1e-12 at the start and no motion over 100 steps."""
    scene = jaxsph.make_scene("uniform", dim=dim, n=n)
    p, search, nbrs = jaxsph.prepare(scene.particles, scene.params, scene.physics)
    state0 = jaxsph.bootstrap(p, nbrs, scene.params, scene.physics, search)
    assert float(jnp.max(jnp.abs(state0.derivs.accel))) <= 1e-12
    final, nb = jaxsph.simulate(p, scene.params, scene.physics, search, nbrs, 100)
    assert int(final.step) == 100
    assert float(final.time) > 0
    assert float(jnp.max(jnp.abs(final.particles.velocity))) <= 1e-12
    assert float(jnp.max(jnp.abs(final.derivs.accel))) <= 1e-12
    assert float(jnp.max(jnp.abs(final.particles.position - p.position))) <= 1e-12
    np.testing.assert_allclose(final.derivs.density, state0.derivs.density, rtol=1e-12)
    assert float(jnp.max(jnp.abs(final.particles.internal_energy
                                 - p.internal_energy))) <= 1e-12


def test_permuting_particles_gives_the_same_result():
    scene = jaxsph.make_scene("sod", n=180)
    p = scene.particles
    perm = np.random.default_rng(7).permutation(p.n)
    q = jaxsph.Particles(*(jnp.asarray(x)[perm] for x in (
        p.position, p.velocity, p.internal_energy, p.mass, p.smoothing_length)))
    a = jaxsph.run_particles(p, scene.params, scene.physics, 0.05).final
    b = jaxsph.run_particles(q, scene.params, scene.physics, 0.05).final
    assert int(a.step) == int(b.step) > 10
    for field in ("position", "velocity", "internal_energy", "smoothing_length"):
        x = np.asarray(getattr(a.particles, field))[perm]
        y = np.asarray(getattr(b.particles, field))
        # Summation order differs, so agreement is to round-off of the field's scale.
        np.testing.assert_allclose(y, x, rtol=1e-11, atol=1e-11 * np.max(np.abs(x)),
                                   err_msg=field)
    np.testing.assert_allclose(np.asarray(b.derivs.density), np.asarray(a.derivs.density)[perm],
                               rtol=1e-11)


@pytest.mark.slow
def test_sedov_3d_conserves_energy_to_2e4_and_momentum_to_round_off():
    # 16^3, the blast's energy in the central particles. The energy error falls as dt^2
    # (measured 1.4e-3 at the default C_cfl = 0.3, 3.9e-4 at 0.15), so the bound holds at
    # C_cfl = 0.1, the step trusted codes use for this check.
    res = jaxsph.run("sedov", dim=3, n=16, cfl=0.1, force_cfl=0.25 / 3)
    cons = res.summary["conservation"]
    assert res.summary["steps"] > 100
    assert cons["energy"]["max_relative_change"] < 2e-4, cons["energy"]
    assert cons["momentum"]["relative_change"] < 1e-14, cons["momentum"]
    # The blast did expand: the shock left the centre.
    f = res.frames[-1]
    r = np.linalg.norm(f["position"], axis=1)
    assert r[np.argmax(f["density"])] > 0.15


@pytest.mark.parametrize("dim,n", [(1, 32), (2, 12), (3, 8)])
def test_uniform_flow_gives_exactly_zero_force_and_heating(dim, n):
    """A lattice moving as a whole: the accelerations are those at rest bit for bit (pairs
    see v_ab = 0 exactly), de/dt is exactly zero, and both are zero to round-off."""
    scene = jaxsph.make_scene("uniform", dim=dim, n=n)
    p, search, nbrs = jaxsph.prepare(scene.particles, scene.params, scene.physics)
    rest = jaxsph.bootstrap(p, nbrs, scene.params, scene.physics, search)
    v = jnp.broadcast_to(jnp.asarray([0.7, -1.3, 2.1][:dim]), p.velocity.shape)
    moving = jaxsph.bootstrap(eqx.tree_at(lambda q: q.velocity, p, v), nbrs, scene.params,
                              scene.physics, search)
    np.testing.assert_array_equal(np.asarray(moving.derivs.accel),
                                  np.asarray(rest.derivs.accel))
    np.testing.assert_array_equal(np.asarray(moving.derivs.dedt), 0.0)
    scale = float(jnp.max(rest.derivs.pressure / (rest.derivs.density
                                                  * p.smoothing_length)))
    assert float(jnp.max(jnp.abs(moving.derivs.accel))) <= 1e-14 * scale


def _lattice_derivatives(dim, n, rows=None):
    """SPH a, div v and de/dt on a periodic lattice with smooth fields, and their analytic
    values: e = 1 + A sin(kx) prod cos(k x_i) (uniform rho, so P = (gamma-1) rho e),
    v_i = V sin(k x_i); a = -grad P / rho, div v = V k sum cos(k x_i), de/dt = -P/rho div v.
    ``rows``: lattice sites across (x_2, x_3) for a slab, where the fields vary along x only."""
    from jaxsph.pairs import make_pairs
    from jaxsph.physics.density import compute_density
    from jaxsph.physics.forces import calcforce, velocity_gradient

    dx = 1.0 / n
    counts = [n] + [rows or n] * (dim - 1)
    axes = [(np.arange(c) + 0.5) * dx for c in counts]
    x = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, dim)
    k, amp, vamp, gamma = 2 * np.pi, 0.01, 0.01, 1.4
    across = range(1, dim) if rows is None else ()
    shape = np.prod([np.cos(k * x[:, i]) for i in across], axis=0) if across else 1.0
    e = 1.0 + amp * np.sin(k * x[:, 0]) * shape
    vel = np.zeros_like(x)
    for i in range(dim if rows is None else 1):
        vel[:, i] = vamp * np.sin(k * x[:, i])
    physics = jaxsph.Physics(dim=dim, box=tuple(c * dx for c in counts), viscosity=None)
    h = np.full(len(x), physics.eta_h * dx)
    m = np.full(len(x), dx ** dim)
    params = jaxsph.Params.create(gamma=gamma)
    p = jaxsph.Particles(jnp.asarray(x), jnp.asarray(vel), jnp.asarray(e), jnp.asarray(m),
                         jnp.asarray(h))
    _, search, nbrs = jaxsph.prepare(p, params, physics)
    d = calcforce(p.position, p.velocity, p.internal_energy, p.mass, p.smoothing_length,
                  nbrs, params, physics, search)
    blocks, _ = make_pairs(p.position, nbrs, search)
    dens = compute_density(blocks, p.mass, d.smoothing_length, physics)
    div, _ = velocity_gradient(blocks, p.velocity, p.mass, dens.smoothing_length,
                               dens.density, physics, dens.omega)
    rho = float(np.mean(d.density))
    assert np.std(np.asarray(d.density)) < 1e-12 * rho  # a lattice: uniform density
    grad_p = np.zeros_like(x)
    grad_p[:, 0] = (gamma - 1) * rho * amp * k * np.cos(k * x[:, 0]) * shape
    for i in across:
        rest = np.prod([np.cos(k * x[:, j]) for j in across if j != i], axis=0) \
            if dim > 2 else 1.0
        grad_p[:, i] = -(gamma - 1) * rho * amp * k * np.sin(k * x[:, 0]) \
            * np.sin(k * x[:, i]) * rest
    div_exact = vamp * k * np.sum(np.cos(k * x[:, :(dim if rows is None else 1)]), axis=1)
    pressure = (gamma - 1) * rho * e

    def rel(ours, exact):
        return float(np.max(np.abs(np.asarray(ours) - exact)) / np.max(np.abs(exact)))

    return {"accel": rel(d.accel, -grad_p / rho), "div v": rel(div, div_exact),
            "de/dt": rel(d.dedt, -pressure / rho * div_exact)}


@pytest.mark.parametrize("dim,n,rows", [(1, 128, None), (2, 192, None), (3, 128, 8)])
def test_lattice_derivatives_match_the_analytic_fields(dim, n, rows):
    # The default physics (M4, h = 1.2 dx, grad-h); one wavelength across the box, so the
    # kernel's smoothing error (k h)^2 / 6 is ~5e-4 at these resolutions.
    errors = _lattice_derivatives(dim, n, rows)
    assert max(errors.values()) < 1e-3, errors
