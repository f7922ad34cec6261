"""Walls, open ends and any shock tube (SPEC.md section 8; issue: every flow a user brings)."""

import math

import numpy as np
import pytest
from helpers import total_energy, total_momentum

import jaxsph
from jaxsph.driver import SimulationError


def _piston_state(rho, u, p, gamma):
    """Gas (rho, u > 0, p) stopped by a wall: the reflected shock's state, from the
    Rankine-Hugoniot relations written out here (shock speed S < 0, gas at rest behind).

    Mass: rho (u - S) = rho2 (-S); momentum: rho (u - S)^2 + p = rho2 S^2 + p2;
    energy: (u - S) [e + p/rho + (u - S)^2/2] = -S [e2 + p2/rho2 + S^2/2] per unit mass flux.
    Solved by bisection on S.
    """
    e = p / ((gamma - 1) * rho)

    def residual(S):
        j = rho * (u - S)
        rho2 = j / (-S)
        p2 = p + j * (u - S) - j * (-S)
        e2 = p2 / ((gamma - 1) * rho2)
        return (e + p / rho + 0.5 * (u - S) ** 2) - (e2 + p2 / rho2 + 0.5 * S * S)

    lo, hi = -50.0, -1e-9
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if residual(lo) * residual(mid) <= 0:
            hi = mid
        else:
            lo = mid
    S = 0.5 * (lo + hi)
    j = rho * (u - S)
    return j / (-S), p + j * u, S


def test_a_wall_reflects_a_stream_with_the_exact_reflected_shock():
    """Uniform gas running into the right wall at u = 1: the plateau between the reflected
    shock and the wall has the Rankine-Hugoniot state (gas at rest), the shock is where it
    should be, and no particle crosses the wall."""
    gamma, t = 1.4, 0.15
    res = jaxsph.run("sod", n=400, rho_left=1.0, v_left=1.0, p_left=1.0, rho_right=1.0,
                     v_right=1.0, p_right=1.0, gamma=gamma, t_end=t, boundary="walls")
    rho2, p2, S = _piston_state(1.0, 1.0, 1.0, gamma)
    f = res.frames[-1]
    x = f["position"][:, 0]
    shock = 0.5 + S * t
    plateau = (x > shock + 0.04) & (x < 0.5 - 0.02)
    assert plateau.sum() > 20
    np.testing.assert_allclose(np.median(f["density"][plateau]), rho2, rtol=5e-3)
    np.testing.assert_allclose(np.median(f["pressure"][plateau]), p2, rtol=5e-3)
    assert abs(np.median(f["velocity"][plateau, 0])) < 5e-3
    # The shock: where the density crosses the middle of its jump.
    order = np.argsort(x)
    xs, rho = x[order], f["density"][order]
    i = np.argmax((xs > 0.0) & (rho > 0.5 * (1.0 + rho2)))
    assert abs(xs[i] - shock) < 0.01
    # Nothing crossed the walls (the run would have stopped), and the last particle keeps
    # about half the compressed spacing from the wall, as on a lattice.
    spacing = (1.0 / 400) / rho2
    assert x.min() > -0.5 and 0.5 - x.max() > 0.3 * spacing


@pytest.mark.slow
def test_walls_take_the_pressure_difference_and_conserve_energy():
    """Sod between walls: before any wave reaches a wall, the walls' impulse on the gas is
    (p_left - p_right) t, and total energy is conserved (walls do no work)."""
    res = jaxsph.run("sod", n=720, boundary="walls", t_end=0.2, chunk_steps=50)
    frames = res.frames
    p0 = total_momentum(frames[0])[0]
    for f in frames[1:]:
        expected = (1.0 - 0.1) * f["time"]
        got = total_momentum(f)[0] - p0
        assert abs(got - expected) < 2e-3 * expected + 1e-12, (f["time"], got, expected)
    e0 = total_energy(frames[0])
    assert max(abs(total_energy(f) - e0) / e0 for f in frames) < 1e-5
    # The L1 error is the mirrored box's: walls at rest change nothing before t = 0.285.
    assert res.summary["l1"]["rho"] < 2.0e-3


@pytest.mark.slow
def test_a_particle_that_goes_through_a_wall_stops_the_run_with_the_cause():
    """Cold gas without viscosity feels no wall force (zero pressure): it must be stopped."""
    with pytest.raises(SimulationError) as info:
        jaxsph.run("sod", n=100, rho_left=1.0, v_left=1.0, p_left=0.0, rho_right=1.0,
                   v_right=1.0, p_right=0.0, boundary="walls", viscosity=None, t_end=0.2,
                   fixed_dt=1e-3)
    err = info.value
    assert err.cause == "penetration"
    assert "wall" in str(err)
    assert err.particle is not None and err.particle >= 0
    assert float(err.last_good.particles.position.max()) <= 1.0  # the last good state is inside


def test_open_ends_conserve_mass_momentum_and_energy():
    """Sod with open ends: the gas expands into vacuum at both ends; mass, momentum and
    energy are conserved, and the free surfaces move out."""
    res = jaxsph.run("sod", n=360, boundary="open", t_end=0.15, chunk_steps=50,
                     v_left=0.2, v_right=-0.1)
    frames = res.frames
    m0 = frames[0]["mass"].sum()
    assert all(f["mass"].sum() == m0 for f in frames)
    scale = max(np.sum(f["mass"] * np.abs(f["velocity"][:, 0])) for f in frames)
    drift = max(abs(total_momentum(f)[0] - total_momentum(frames[0])[0]) for f in frames)
    assert drift / scale < 1e-12
    e0 = total_energy(frames[0])
    assert max(abs(total_energy(f) - e0) / e0 for f in frames) < 2e-5
    x = frames[-1]["position"][:, 0]
    assert x.min() < -0.5 - 0.05 and x.max() > 0.5 + 0.05  # expanded past the tube's ends
    assert res.summary["l1"]["rho"] < 0.02


@pytest.mark.slow
def test_any_n_gives_exact_densities_with_per_side_masses():
    """n = 401 does not split 8 : 1; the nearest split with per-side masses still gives each
    undisturbed state exactly its density."""
    scene = jaxsph.make_scene("sod", n=401)
    nl, nr = scene.values["n_left"], scene.values["n_right"]
    assert nl + nr == 401 and nl / nr != 8.0
    assert scene.values["mass_ratio"] != 1.0
    p, search, nbrs = jaxsph.prepare(scene.particles, scene.params, scene.physics)
    state = jaxsph.bootstrap(p, nbrs, scene.params, scene.physics, search)
    x = np.asarray(p.position[:, 0]) - 0.5
    rho = np.asarray(state.derivs.density)
    far_left = (x > -0.4) & (x < -0.1)
    far_right = (x > 0.1) & (x < 0.4)
    np.testing.assert_allclose(rho[far_left], 1.0, rtol=1e-9)
    np.testing.assert_allclose(rho[far_right], 0.125, rtol=1e-9)


@pytest.mark.slow
def test_a_density_ratio_of_no_small_integers_runs():
    """Toro's test 5 states (5.99924 : 5.99242), as a user would type them, run to the end."""
    res = jaxsph.run("sod", n=300, rho_left=5.99924, v_left=19.5975, p_left=460.894,
                     rho_right=5.99242, v_right=-6.19633, p_right=46.095, t_end=0.012,
                     boundary="mirror")
    assert res.summary["time"] == 0.012
    assert res.summary["l1"] is not None
    # The star plateau (Toro Table 4.3: p* = 1691.64) between the contact and the shocks.
    f = res.frames[-1]
    x = f["position"][:, 0]
    u_star = 8.68975
    star = np.abs(x - u_star * 0.012) < 0.02
    np.testing.assert_allclose(np.median(f["pressure"][star]), 1691.64, rtol=0.02)


@pytest.mark.slow
def test_vacuum_side_expands_with_the_exact_front():
    """Gas against vacuum: the rarefaction fan and its front, u_L + 2 c_L / (gamma - 1)."""
    gamma, t = 1.4, 0.06
    res = jaxsph.run("sod", n=400, rho_right=0.0, p_right=0.0, t_end=t, boundary="walls")
    assert res.summary["l1"] is not None
    front = 2.0 * math.sqrt(gamma) / (gamma - 1.0) * t  # c_L = sqrt(1.4), u_L = 0
    f = res.frames[-1]
    x = f["position"][:, 0]
    assert x.max() < front  # nothing overtakes the exact front
    # The leading particle is where the exact fan runs out of mass: less than about one
    # particle's mass of the exact solution lies beyond it.
    xs = np.linspace(x.max(), front, 20001)
    rho = res.scene.reference(xs[:, None], t)["rho"]
    beyond = float(np.sum(0.5 * (rho[1:] + rho[:-1]) * np.diff(xs)))
    assert beyond < 1.5 * f["mass"][0]
    assert res.summary["l1"]["rho"] < 3e-3 and res.summary["l1"]["v"] < 4e-3


@pytest.mark.slow
@pytest.mark.parametrize("boundary", ["mirror", "walls"])
def test_colliding_streams_run_and_match_the_two_shocks(boundary):
    """Streams at +-2 collide at x = 0 (two shocks); the receding far ends no longer refuse."""
    res = jaxsph.run("sod", n=400, rho_left=1.0, v_left=2.0, p_left=1.0, rho_right=1.0,
                     v_right=-2.0, p_right=1.0, t_end=0.05, boundary=boundary)
    assert res.summary["l1"] is not None
    # The star state of the symmetric collision: gas at rest at the centre.
    rho2, p2, S = _piston_state(1.0, 2.0, 1.0, 1.4)
    f = res.frames[-1]
    x = f["position"][:, 0]
    core = np.abs(x) < 0.5 * abs(S) * 0.05
    np.testing.assert_allclose(np.median(f["pressure"][core]), p2, rtol=0.02)
    assert res.summary["l1"]["rho"] < 0.05


def test_bad_tube_states_are_refused_before_compiling():
    with pytest.raises(ValueError, match="p_right must be 0 where rho_right = 0"):
        jaxsph.make_scene("sod", rho_right=0.0, p_right=0.1)
    with pytest.raises(ValueError, match="both 0"):
        jaxsph.make_scene("sod", rho_left=0.0, p_left=0.0, rho_right=0.0, p_right=0.0)
    with pytest.raises(ValueError, match="boundary must be one of"):
        jaxsph.make_scene("sod", boundary="reflecting")
    with pytest.raises(ValueError, match="n must be an integer >= 20"):
        jaxsph.make_scene("sod", n=19)
