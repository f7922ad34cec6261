"""Tests for the exact Riemann solver :mod:`jaxsph.reference.riemann`.

Expected numbers come from E. F. Toro, *Riemann Solvers and Numerical Methods for Fluid
Dynamics* (3rd ed.), chapter 4: the five test problems of Table 4.1 and the published
star-region values of Table 4.3. The remaining checks use relations derived independently
in the test (Rankine-Hugoniot jump conditions, isentropic law and Riemann invariants in a
fan, mirror symmetry, Galilean invariance).
"""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from jaxsph.reference.riemann import (
    RiemannState,
    exact_riemann,
    star_densities,
    star_state,
    wave_speeds,
)

GAMMA = 1.4

SOD_L = RiemannState(1.0, 0.0, 1.0)
SOD_R = RiemannState(0.125, 0.0, 0.1)

# Toro Table 4.1 (initial data) and Table 4.3 (p*, u*, rho*_L, rho*_R), kept as the printed
# strings so that the tolerance can follow the number of printed digits.
TORO_TESTS = [
    ((1.0, 0.0, 1.0), (0.125, 0.0, 0.1), ("0.30313", "0.92745", "0.42632", "0.26557")),
    ((1.0, -2.0, 0.4), (1.0, 2.0, 0.4), ("0.00189", "0.00000", "0.02185", "0.02185")),
    ((1.0, 0.0, 1000.0), (1.0, 0.0, 0.01), ("460.894", "19.5975", "0.57506", "5.99924")),
    ((1.0, 0.0, 0.01), (1.0, 0.0, 100.0), ("46.0950", "-6.19633", "5.99242", "0.57511")),
    (
        (5.99924, 19.5975, 460.894),
        (5.99242, -6.19633, 46.0950),
        ("1691.64", "8.68975", "14.2823", "31.0426"),
    ),
]


def _close_to_printed(value: float, printed: str) -> bool:
    """Agreement with a printed table entry.

    Within half a unit of the last printed digit, or within a relative 1e-5 (test 5's
    input data are themselves 6-digit roundings, which shifts its 6th digit slightly).
    """
    ref = float(printed)
    decimals = len(printed.split(".")[1]) if "." in printed else 0
    tol = max(0.5 * 10.0 ** (-decimals), 1e-5 * abs(ref))
    return abs(value - ref) <= tol


@pytest.mark.parametrize("number", range(1, 6))
def test_toro_table_4_3_star_values(number: int) -> None:
    lft, rgt, printed = TORO_TESTS[number - 1]
    left, right = RiemannState(*lft), RiemannState(*rgt)
    p_star, u_star = star_state(left, right, GAMMA)
    rho_sl, rho_sr = star_densities(left, right, GAMMA)
    got = (p_star, u_star, rho_sl, rho_sr)
    for name, value, ref in zip(("p*", "u*", "rho*L", "rho*R"), got, printed, strict=True):
        assert _close_to_printed(value, ref), f"test {number}: {name} = {value!r} vs {ref}"


def test_star_values_are_a_root_of_the_sampled_solution() -> None:
    # The sampled solution just either side of the contact must reproduce star_* values.
    left, right = RiemannState(1.0, 0.0, 1000.0), RiemannState(1.0, 0.0, 0.01)
    p_star, u_star = star_state(left, right, GAMMA)
    rho_sl, rho_sr = star_densities(left, right, GAMMA)
    t = 0.012
    x = np.array([u_star * t - 1e-6, u_star * t + 1e-6])
    sol = exact_riemann(x, t, left, right, GAMMA)
    np.testing.assert_allclose(sol["p"], [p_star, p_star], rtol=1e-13)
    np.testing.assert_allclose(sol["v"], [u_star, u_star], rtol=1e-13)
    np.testing.assert_allclose(sol["rho"], [rho_sl, rho_sr], rtol=1e-13)


def test_sod_rankine_hugoniot_at_shock() -> None:
    t = 0.2
    x = np.linspace(-0.5, 0.5, 20001)
    dx = x[1] - x[0]
    sol = exact_riemann(x, t, SOD_L, SOD_R, GAMMA)
    rho, u, p = sol["rho"], sol["v"], sol["p"]

    # The shock is the right-most jump in density.
    jumps = np.flatnonzero(np.abs(np.diff(rho)) > 1e-3)
    i = int(jumps[-1])
    x_shock = 0.5 * (x[i] + x[i + 1])
    # Toro's shock speed for test 1, S = 1.75216.
    assert abs(x_shock - t * 1.75216) < 1e-3

    # States a few samples behind (2) and ahead (1) of the shock, in constant regions.
    r2, u2, p2 = rho[i - 5], u[i - 5], p[i - 5]
    r1, u1, p1 = rho[i + 6], u[i + 6], p[i + 6]
    assert rho[i] == r2 and rho[i + 1] == r1
    assert (r1, u1, p1) == (SOD_R.rho, SOD_R.v, SOD_R.p)

    # Shock speed from the mass jump condition, S [rho] = [rho u].
    s = (r2 * u2 - r1 * u1) / (r2 - r1)
    assert abs(s - 1.75216) < 1e-5
    assert abs(s - x_shock / t) <= dx / t
    assert s == pytest.approx(wave_speeds(SOD_L, SOD_R, GAMMA)["right_head"], rel=1e-12)

    # Momentum: S [rho u] = [rho u^2 + p]; energy: S [E] = [(E + p) u].
    mom_flux = (r2 * u2**2 + p2) - (r1 * u1**2 + p1)
    assert mom_flux == pytest.approx(s * (r2 * u2 - r1 * u1), rel=1e-12)
    e2 = p2 / (GAMMA - 1.0) + 0.5 * r2 * u2**2
    e1 = p1 / (GAMMA - 1.0) + 0.5 * r1 * u1**2
    assert (e2 + p2) * u2 - (e1 + p1) * u1 == pytest.approx(s * (e2 - e1), rel=1e-12)
    # Entropy condition: the shock compresses the gas it overruns.
    assert r2 > r1 and p2 > p1


def test_sod_contact_is_pressure_and_velocity_continuous() -> None:
    t = 0.2
    x = np.linspace(-0.5, 0.5, 20001)
    sol = exact_riemann(x, t, SOD_L, SOD_R, GAMMA)
    star = (x > 0.0) & (x < 0.34)  # between fan tail (~-0.014) and shock (~0.350)
    mid = (x > 0.01) & (x < 0.33)
    assert np.ptp(sol["p"][mid]) == 0.0 and np.ptp(sol["v"][mid]) == 0.0
    assert _close_to_printed(float(sol["p"][mid][0]), "0.30313")
    assert _close_to_printed(float(sol["v"][mid][0]), "0.92745")
    # Exactly one density jump (the contact) inside the star region, at x = u* t.
    jumps = np.flatnonzero(np.abs(np.diff(sol["rho"][star])) > 1e-3)
    assert jumps.size == 1
    x_c = x[star][jumps[0]]
    assert abs(x_c - t * 0.92745) < 1e-4


@pytest.mark.parametrize(
    ("left", "right", "side", "s_range"),
    [
        # Sod left fan: head u_L - c_L = -1.18322, tail u* - c*_L = -0.07027.
        (SOD_L, SOD_R, "left", (-1.18, -0.075)),
        # 123 problem: fans on both sides, heads -/+ 2.74833, tails -/+ 0.34833.
        (RiemannState(1.0, -2.0, 0.4), RiemannState(1.0, 2.0, 0.4), "left", (-2.74, -0.36)),
        (RiemannState(1.0, -2.0, 0.4), RiemannState(1.0, 2.0, 0.4), "right", (0.36, 2.74)),
        # Toro test 3 left fan: head -37.4166, tail about -13.8996.
        (
            RiemannState(1.0, 0.0, 1000.0),
            RiemannState(1.0, 0.0, 0.01),
            "left",
            (-37.4, -13.9),
        ),
    ],
)
def test_rarefaction_fan_invariants(
    left: RiemannState, right: RiemannState, side: str, s_range: tuple[float, float]
) -> None:
    t = 0.05
    s = np.linspace(s_range[0], s_range[1], 257)
    sol = exact_riemann(s * t, t, left, right, GAMMA)
    rho, u, p = sol["rho"], sol["v"], sol["p"]
    c = np.sqrt(GAMMA * p / rho)
    ref = left if side == "left" else right
    c_ref = math.sqrt(GAMMA * ref.p / ref.rho)

    # Isentropic: p / rho^gamma constant, equal to the undisturbed side's value.
    entropy = ref.p / ref.rho**GAMMA
    np.testing.assert_allclose(p / rho**GAMMA, entropy, rtol=1e-10)
    assert np.all(np.isfinite(rho)) and np.all(rho > 0.0)
    if side == "left":
        # Left fan (1-wave): u + 2c/(gamma-1) constant; C- characteristic dx/dt = u - c.
        np.testing.assert_allclose(
            u + 2.0 * c / (GAMMA - 1.0), ref.v + 2.0 * c_ref / (GAMMA - 1.0), rtol=1e-10
        )
        np.testing.assert_allclose(u - c, s, rtol=1e-10, atol=1e-10)
    else:
        # Right fan (3-wave): u - 2c/(gamma-1) constant; C+ characteristic dx/dt = u + c.
        np.testing.assert_allclose(
            u - 2.0 * c / (GAMMA - 1.0), ref.v - 2.0 * c_ref / (GAMMA - 1.0), rtol=1e-10
        )
        np.testing.assert_allclose(u + c, s, rtol=1e-10, atol=1e-10)
    # Genuinely inside the fan: the state varies strictly monotonically.
    d = np.diff(rho)
    assert np.all(d < 0.0) if side == "left" else np.all(d > 0.0)


def _mirror(state_l: RiemannState, state_r: RiemannState) -> tuple[RiemannState, RiemannState]:
    return (
        RiemannState(state_r.rho, -state_r.v, state_r.p),
        RiemannState(state_l.rho, -state_l.v, state_l.p),
    )


@pytest.mark.parametrize("number", [1, 3, 5])
def test_mirror_symmetry(number: int) -> None:
    lft, rgt, _ = TORO_TESTS[number - 1]
    left, right = RiemannState(*lft), RiemannState(*rgt)
    m_left, m_right = _mirror(left, right)

    p_star, u_star = star_state(left, right, GAMMA)
    mp_star, mu_star = star_state(m_left, m_right, GAMMA)
    assert mp_star == pytest.approx(p_star, rel=1e-13)
    assert mu_star == pytest.approx(-u_star, rel=1e-13, abs=1e-13)
    rl, rr = star_densities(left, right, GAMMA)
    mrl, mrr = star_densities(m_left, m_right, GAMMA)
    assert (mrl, mrr) == pytest.approx((rr, rl), rel=1e-13)

    ws = wave_speeds(left, right, GAMMA)
    mws = wave_speeds(m_left, m_right, GAMMA)
    for a, b in (
        ("left_head", "right_head"),
        ("left_tail", "right_tail"),
        ("contact", "contact"),
    ):
        assert mws[a] == pytest.approx(-ws[b], rel=1e-12, abs=1e-12)
        assert mws[b] == pytest.approx(-ws[a], rel=1e-12, abs=1e-12)

    t = 0.01
    # Generic (non-symmetric-lattice) sample points, so none sits exactly on a wave.
    x = np.linspace(-0.45, 0.45, 1501) + 1.234567e-5
    sol = exact_riemann(x, t, left, right, GAMMA)
    msol = exact_riemann(-x, t, m_left, m_right, GAMMA)
    np.testing.assert_allclose(msol["rho"], sol["rho"], rtol=1e-11)
    np.testing.assert_allclose(msol["p"], sol["p"], rtol=1e-11)
    np.testing.assert_allclose(msol["v"], -sol["v"], rtol=1e-11, atol=1e-11)


def test_galilean_invariance_and_x0_shift() -> None:
    w, x0, t = 0.7, 0.3, 0.15
    x = np.linspace(-0.5, 0.5, 2001) + 3.1e-5
    base = exact_riemann(x, t, SOD_L, SOD_R, GAMMA)
    boosted = exact_riemann(
        x + w * t + x0,
        t,
        RiemannState(SOD_L.rho, SOD_L.v + w, SOD_L.p),
        RiemannState(SOD_R.rho, SOD_R.v + w, SOD_R.p),
        GAMMA,
        x0=x0,
    )
    np.testing.assert_allclose(boosted["rho"], base["rho"], rtol=1e-10)
    np.testing.assert_allclose(boosted["p"], base["p"], rtol=1e-10)
    np.testing.assert_allclose(boosted["v"], base["v"] + w, rtol=1e-10, atol=1e-10)


def test_far_field_initial_state_and_energy() -> None:
    x = np.array([-2.0, -0.5, 0.0, 0.5, 2.0])
    sol0 = exact_riemann(x, 0.0, SOD_L, SOD_R, GAMMA)
    np.testing.assert_array_equal(sol0["rho"], [1.0, 1.0, 0.125, 0.125, 0.125])
    np.testing.assert_array_equal(sol0["p"], [1.0, 1.0, 0.1, 0.1, 0.1])
    np.testing.assert_array_equal(sol0["v"], np.zeros(5))
    # Beyond the outermost waves (|x| > 1.76 t) the data are undisturbed.
    sol = exact_riemann(x, 0.2, SOD_L, SOD_R, GAMMA)
    assert (sol["rho"][0], sol["p"][0], sol["v"][0]) == (1.0, 1.0, 0.0)
    assert (sol["rho"][-1], sol["p"][-1], sol["v"][-1]) == (0.125, 0.1, 0.0)
    for s in (sol0, sol):
        assert all(arr.dtype == np.float64 and arr.shape == x.shape for arr in s.values())
        np.testing.assert_allclose(s["e"], s["p"] / ((GAMMA - 1.0) * s["rho"]), rtol=1e-15)
    # Left state e = 1 / (0.4 * 1) = 2.5, right e = 0.1 / (0.4 * 0.125) = 2.0.
    np.testing.assert_allclose(sol0["e"], [2.5, 2.5, 2.0, 2.0, 2.0], rtol=1e-15)


_X = np.linspace(-0.5, 0.5, 11)


@pytest.mark.parametrize(
    ("left", "right", "gamma", "t", "message"),
    [
        (RiemannState(-1.0, 0.0, 1.0), SOD_R, GAMMA, 0.1, "rho_left must be > 0, got -1.0"),
        (SOD_L, RiemannState(0.0, 0.0, 0.1), GAMMA, 0.1, "rho_right must be > 0"),
        (RiemannState(1.0, 0.0, 0.0), SOD_R, GAMMA, 0.1, "p_left must be > 0"),
        (SOD_L, RiemannState(0.125, 0.0, -0.1), GAMMA, 0.1, "p_right must be > 0"),
        (RiemannState(1.0, math.nan, 1.0), SOD_R, GAMMA, 0.1, "v_left must be finite"),
        (SOD_L, RiemannState(math.inf, 0.0, 0.1), GAMMA, 0.1, "rho_right must be finite"),
        (RiemannState(1.0, 0.0, math.nan), SOD_R, GAMMA, 0.1, "p_left must be finite"),
        (SOD_L, RiemannState(0.125, -math.inf, 0.1), GAMMA, 0.1, "v_right must be finite"),
        (SOD_L, SOD_R, 1.0, 0.1, "gamma must be > 1"),
        (SOD_L, SOD_R, 0.5, 0.1, "gamma must be > 1"),
        (SOD_L, SOD_R, math.nan, 0.1, "gamma must be finite"),
        (SOD_L, SOD_R, GAMMA, -0.1, "t must be >= 0"),
        (SOD_L, SOD_R, GAMMA, math.inf, "t must be finite"),
        # 123 problem with |u| = 10: u_R - u_L = 20 > 2 (c_L + c_R)/(gamma - 1) = 7.483.
        (RiemannState(1.0, -10.0, 0.4), RiemannState(1.0, 10.0, 0.4), GAMMA, 0.1, "vacuum"),
    ],
)
def test_invalid_input_raises(
    left: RiemannState, right: RiemannState, gamma: float, t: float, message: str
) -> None:
    with pytest.raises(ValueError, match=re.escape(message)):
        exact_riemann(_X, t, left, right, gamma)
    if not message.startswith("t "):
        for func in (star_state, star_densities, wave_speeds):
            with pytest.raises(ValueError, match=re.escape(message)):
                func(left, right, gamma)


def test_vacuum_message_says_unsupported() -> None:
    left, right = RiemannState(1.0, -10.0, 0.4), RiemannState(1.0, 10.0, 0.4)
    with pytest.raises(ValueError, match="vacuum") as info:
        star_state(left, right, GAMMA)
    assert "does not handle" in str(info.value)
    # Threshold of Toro's condition: u_R - u_L = 4 c / (gamma - 1) for equal states.
    c = math.sqrt(GAMMA * 0.4)
    u = 1.001 * 2.0 * c / (GAMMA - 1.0)
    with pytest.raises(ValueError, match="vacuum"):
        exact_riemann(_X, 0.1, RiemannState(1.0, -u, 0.4), RiemannState(1.0, u, 0.4), GAMMA)
    # Just inside the positivity condition the solver still works (tiny p*, two fans).
    u = 0.999 * 2.0 * c / (GAMMA - 1.0)
    p_star, u_star = star_state(RiemannState(1.0, -u, 0.4), RiemannState(1.0, u, 0.4), GAMMA)
    assert 0.0 < p_star < 1e-6 and abs(u_star) < 1e-12


def test_invalid_x_and_solver_controls() -> None:
    with pytest.raises(ValueError, match="x must"):
        exact_riemann(np.array([0.0, math.nan]), 0.1, SOD_L, SOD_R, GAMMA)
    with pytest.raises(ValueError, match="tol"):
        star_state(SOD_L, SOD_R, GAMMA, tol=0.0)
    with pytest.raises(ValueError, match="max_iter"):
        star_state(SOD_L, SOD_R, GAMMA, max_iter=0)


def test_newton_non_convergence_names_iteration_count() -> None:
    left, right = RiemannState(1.0, 0.0, 1000.0), RiemannState(1.0, 0.0, 0.01)
    with pytest.raises(RuntimeError, match=r"did not converge in 2 iterations"):
        star_state(left, right, GAMMA, max_iter=2)
    # With the default budget it converges to essentially machine precision.
    p_star, _ = star_state(left, right, GAMMA)
    assert _close_to_printed(p_star, "460.894")
