"""Exact Riemann solver for the 1-D Euler equations of an ideal (gamma-law) gas.

Host-side numpy reference used to validate the SPH engine against shock-tube problems.
The implementation follows E. F. Toro, *Riemann Solvers and Numerical Methods for Fluid
Dynamics*, 3rd ed., Springer (2009), chapter 4:

* Sect. 4.2, eqs. (4.5)-(4.9): the pressure function ``f(p) = f_L(p) + f_R(p) + du`` whose
  root is the star pressure ``p*``, with ``f_K`` given by the shock branch (4.6)/(4.8) or the
  rarefaction branch (4.7)/(4.8), and the star velocity ``u*`` from eq. (4.9).
* Sect. 4.3, eqs. (4.37)-(4.48): Newton-Raphson iteration for ``p*`` with the derivatives
  (4.37), the pressure-positivity condition (4.40) and the two-rarefaction (4.46),
  primitive-variable (PVRS, 4.47) and two-shock (4.48) starting guesses.
* Sect. 4.4-4.5, eqs. (4.50)-(4.63): star densities, wave speeds and sampling of the
  complete self-similar solution, including the interior of rarefaction fans.
* Sect. 4.6, eq. (4.82): the vacuum-generation condition; vacuum is *not* handled here.

Notation: ``c`` is the sound speed ``sqrt(gamma p / rho)``; ``du = u_R - u_L``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "RiemannState",
    "exact_riemann",
    "star_densities",
    "star_state",
    "wave_speeds",
]


@dataclass(frozen=True)
class RiemannState:
    """Primitive state on one side of the initial discontinuity.

    Attributes
    ----------
    rho : float
        Density, must be finite and > 0.
    v : float
        Velocity, must be finite.
    p : float
        Pressure, must be finite and > 0.

    Notes
    -----
    Values are validated by the solver functions (which know which side a state belongs
    to and can therefore name it in error messages), not at construction time.
    """

    rho: float
    v: float
    p: float


# ---------------------------------------------------------------------------------------
# Validation
# ---------------------------------------------------------------------------------------


def _check_finite(name: str, value: float) -> float:
    try:
        val = float(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a real number, got {value!r}") from exc
    if not math.isfinite(val):
        raise ValueError(f"{name} must be finite, got {val!r}")
    return val


def _check_state(state: RiemannState, side: str) -> tuple[float, float, float]:
    if not isinstance(state, RiemannState):
        raise TypeError(f"{side} state must be a RiemannState, got {type(state).__name__}")
    rho = _check_finite(f"rho_{side}", state.rho)
    v = _check_finite(f"v_{side}", state.v)
    p = _check_finite(f"p_{side}", state.p)
    if rho <= 0.0:
        raise ValueError(f"rho_{side} must be > 0, got {rho!r}")
    if p <= 0.0:
        raise ValueError(f"p_{side} must be > 0, got {p!r}")
    return rho, v, p


def _check_gamma(gamma: float) -> float:
    g = _check_finite("gamma", gamma)
    if g <= 1.0:
        raise ValueError(f"gamma must be > 1, got {g!r}")
    return g


def _validate(
    left: RiemannState, right: RiemannState, gamma: float
) -> tuple[tuple[float, float, float], tuple[float, float, float], float]:
    """Validate both states and gamma, then the pressure-positivity condition.

    Raises ``ValueError`` if the data would generate vacuum, i.e. if Toro's
    pressure-positivity condition, eq. (4.40),
    ``(du)_crit = 2 c_L/(gamma-1) + 2 c_R/(gamma-1) > u_R - u_L``, is violated; this is the
    vacuum-generation condition ``(du)_crit <= u_R - u_L`` of eq. (4.82).
    """
    lstate = _check_state(left, "left")
    rstate = _check_state(right, "right")
    g = _check_gamma(gamma)
    c_l = math.sqrt(g * lstate[2] / lstate[0])
    c_r = math.sqrt(g * rstate[2] / rstate[0])
    du_crit = 2.0 * (c_l + c_r) / (g - 1.0)
    du = rstate[1] - lstate[1]
    if du >= du_crit:
        raise ValueError(
            "initial data generate vacuum (pressure-positivity condition, Toro eq. 4.82, "
            f"violated: v_right - v_left = {du!r} >= 2 (c_left + c_right)/(gamma - 1) = "
            f"{du_crit!r}); this exact solver does not handle vacuum"
        )
    return lstate, rstate, g


# ---------------------------------------------------------------------------------------
# Pressure function and star region
# ---------------------------------------------------------------------------------------


def _f_and_df(p: float, rho_k: float, p_k: float, c_k: float, g: float) -> tuple[float, float]:
    """Toro eqs. (4.6)-(4.8) and derivative (4.37) for one side K."""
    if p > p_k:  # shock branch, eq. (4.6) with A_K, B_K from eq. (4.8)
        a_k = 2.0 / ((g + 1.0) * rho_k)
        b_k = (g - 1.0) / (g + 1.0) * p_k
        q = math.sqrt(a_k / (b_k + p))
        f = (p - p_k) * q
        df = q * (1.0 - 0.5 * (p - p_k) / (b_k + p))
    else:  # rarefaction branch, eq. (4.7)
        ratio = p / p_k
        f = 2.0 * c_k / (g - 1.0) * (ratio ** ((g - 1.0) / (2.0 * g)) - 1.0)
        df = 1.0 / (rho_k * c_k) * ratio ** (-(g + 1.0) / (2.0 * g))
    return f, df


def _initial_guess(
    lstate: tuple[float, float, float],
    rstate: tuple[float, float, float],
    c_l: float,
    c_r: float,
    g: float,
) -> float:
    """Adaptive starting value for Newton-Raphson (Toro Sect. 4.3.2, eqs. 4.46-4.48).

    Uses the PVRS value (4.47) when it lies between ``p_L`` and ``p_R`` and the pressure
    ratio is modest, the two-rarefaction value (4.46) when PVRS predicts ``p* < min(p_L,
    p_R)`` and the two-shock value (4.48) otherwise.
    """
    rho_l, u_l, p_l = lstate
    rho_r, u_r, p_r = rstate
    du = u_r - u_l
    p_min = min(p_l, p_r)
    p_max = max(p_l, p_r)
    p_pv = 0.5 * (p_l + p_r) - 0.125 * du * (rho_l + rho_r) * (c_l + c_r)  # eq. (4.47)
    p_pv = max(p_pv, 0.0)
    if p_max / p_min < 2.0 and p_min <= p_pv <= p_max:
        guess = p_pv
    elif p_pv < p_min:
        z = (g - 1.0) / (2.0 * g)  # two-rarefaction value, eq. (4.46)
        num = c_l + c_r - 0.5 * (g - 1.0) * du
        den = c_l / p_l**z + c_r / p_r**z
        guess = (num / den) ** (1.0 / z)
    else:
        p0 = max(p_pv, p_min)  # two-shock value, eq. (4.48), evaluated at p0 = PVRS
        g_l = math.sqrt(2.0 / ((g + 1.0) * rho_l) / ((g - 1.0) / (g + 1.0) * p_l + p0))
        g_r = math.sqrt(2.0 / ((g + 1.0) * rho_r) / ((g - 1.0) / (g + 1.0) * p_r + p0))
        guess = (g_l * p_l + g_r * p_r - du) / (g_l + g_r)
    if not (guess > 0.0 and math.isfinite(guess)):
        guess = 0.5 * p_min
    return guess


def star_state(
    left: RiemannState,
    right: RiemannState,
    gamma: float,
    tol: float = 1e-14,
    max_iter: int = 100,
) -> tuple[float, float]:
    """Pressure and velocity in the star region between the left and right waves.

    Solves ``f(p) = f_L(p) + f_R(p) + (u_R - u_L) = 0`` (Toro eq. 4.5) by Newton-Raphson
    (Toro Sect. 4.3.2, eq. 4.44) and evaluates ``u*`` from eq. (4.9).

    Parameters
    ----------
    left, right : RiemannState
        States to the left and right of the initial discontinuity.
    gamma : float
        Ratio of specific heats, > 1.
    tol : float, optional
        Convergence threshold on the relative pressure change
        ``2 |p_k - p_{k-1}| / (p_k + p_{k-1})`` (Toro eq. 4.45).
    max_iter : int, optional
        Maximum number of Newton iterations.

    Returns
    -------
    p_star, u_star : float
        Star-region pressure and velocity.

    Raises
    ------
    ValueError
        On invalid input (non-positive or non-finite density/pressure, non-finite
        velocity, ``gamma <= 1``, bad ``tol``/``max_iter``) or if the data generate vacuum
        (Toro eq. 4.82).
    RuntimeError
        If Newton-Raphson does not converge within ``max_iter`` iterations.
    """
    lstate, rstate, g = _validate(left, right, gamma)
    tol_f = _check_finite("tol", tol)
    if tol_f <= 0.0:
        raise ValueError(f"tol must be > 0, got {tol_f!r}")
    if isinstance(max_iter, bool) or int(max_iter) != max_iter or max_iter < 1:
        raise ValueError(f"max_iter must be a positive integer, got {max_iter!r}")
    return _star_state(lstate, rstate, g, tol_f, int(max_iter))


def _star_state(
    lstate: tuple[float, float, float],
    rstate: tuple[float, float, float],
    g: float,
    tol: float,
    max_iter: int,
) -> tuple[float, float]:
    rho_l, u_l, p_l = lstate
    rho_r, u_r, p_r = rstate
    c_l = math.sqrt(g * p_l / rho_l)
    c_r = math.sqrt(g * p_r / rho_r)
    du = u_r - u_l
    p_old = _initial_guess(lstate, rstate, c_l, c_r, g)
    change = math.inf
    for _ in range(max_iter):
        f_l, df_l = _f_and_df(p_old, rho_l, p_l, c_l, g)
        f_r, df_r = _f_and_df(p_old, rho_r, p_r, c_r, g)
        p_new = p_old - (f_l + f_r + du) / (df_l + df_r)  # eq. (4.44)
        if not p_new > 0.0:
            # Newton overshot into p <= 0 (possible near vacuum): f is monotone increasing
            # and concave, so the root lies in (0, p_old); step back towards zero instead.
            p_new = 0.1 * p_old
        change = 2.0 * abs(p_new - p_old) / (p_new + p_old)  # eq. (4.45)
        p_old = p_new
        if change < tol:
            f_l, _ = _f_and_df(p_old, rho_l, p_l, c_l, g)
            f_r, _ = _f_and_df(p_old, rho_r, p_r, c_r, g)
            u_star = 0.5 * (u_l + u_r) + 0.5 * (f_r - f_l)  # eq. (4.9)
            return p_old, u_star
    raise RuntimeError(
        f"Newton-Raphson for p* did not converge in {max_iter} iterations "
        f"(last relative change {change:.3e} >= tol {tol:.3e})"
    )


def _star_densities(
    lstate: tuple[float, float, float],
    rstate: tuple[float, float, float],
    g: float,
    p_star: float,
) -> tuple[float, float]:
    gm = (g - 1.0) / (g + 1.0)
    out = []
    for rho_k, _, p_k in (lstate, rstate):
        ratio = p_star / p_k
        if p_star > p_k:  # shock, eqs. (4.50)/(4.57)
            out.append(rho_k * (ratio + gm) / (gm * ratio + 1.0))
        else:  # rarefaction, isentropic, eqs. (4.53)/(4.60)
            out.append(rho_k * ratio ** (1.0 / g))
    return out[0], out[1]


def star_densities(left: RiemannState, right: RiemannState, gamma: float) -> tuple[float, float]:
    """Densities on either side of the contact discontinuity.

    Shock-adjacent values come from the shock relation (Toro eqs. 4.50 / 4.57),
    rarefaction-adjacent values from the isentropic law (eqs. 4.53 / 4.60).

    Parameters
    ----------
    left, right : RiemannState
        Initial states.
    gamma : float
        Ratio of specific heats, > 1.

    Returns
    -------
    rho_star_left, rho_star_right : float
        Densities in the star region left and right of the contact.

    Raises
    ------
    ValueError
        On invalid input or vacuum generation (see :func:`star_state`).
    """
    lstate, rstate, g = _validate(left, right, gamma)
    p_star, _ = _star_state(lstate, rstate, g, 1e-14, 100)
    return _star_densities(lstate, rstate, g, p_star)


def _wave_speeds(
    lstate: tuple[float, float, float],
    rstate: tuple[float, float, float],
    g: float,
    p_star: float,
    u_star: float,
) -> dict[str, float]:
    rho_l, u_l, p_l = lstate
    rho_r, u_r, p_r = rstate
    c_l = math.sqrt(g * p_l / rho_l)
    c_r = math.sqrt(g * p_r / rho_r)
    a = (g + 1.0) / (2.0 * g)
    b = (g - 1.0) / (2.0 * g)
    if p_star > p_l:  # left shock speed, eq. (4.52)
        s = u_l - c_l * math.sqrt(a * p_star / p_l + b)
        left_head = left_tail = s
    else:  # left fan head and tail, eq. (4.55), with c*L from eq. (4.54)
        left_head = u_l - c_l
        left_tail = u_star - c_l * (p_star / p_l) ** b
    if p_star > p_r:  # right shock speed, eq. (4.59)
        s = u_r + c_r * math.sqrt(a * p_star / p_r + b)
        right_head = right_tail = s
    else:  # right fan head and tail, eqs. (4.61)-(4.62)
        right_head = u_r + c_r
        right_tail = u_star + c_r * (p_star / p_r) ** b
    return {
        "left_head": left_head,
        "left_tail": left_tail,
        "contact": u_star,
        "right_tail": right_tail,
        "right_head": right_head,
    }


def wave_speeds(left: RiemannState, right: RiemannState, gamma: float) -> dict[str, float]:
    """Signal speeds of the three-wave pattern (Toro Sect. 4.4, eqs. 4.52-4.62).

    Parameters
    ----------
    left, right : RiemannState
        Initial states.
    gamma : float
        Ratio of specific heats, > 1.

    Returns
    -------
    dict[str, float]
        Keys ``"left_head"``, ``"left_tail"``, ``"contact"``, ``"right_tail"``,
        ``"right_head"``, ordered from left to right. For a rarefaction, head and tail are
        the fan edges (head ``u_K -/+ c_K`` faces the undisturbed state); for a shock, head
        and tail are both equal to the shock speed (eqs. 4.52 / 4.59). The undisturbed left
        state occupies ``(x - x0)/t < left_head`` and the right state
        ``(x - x0)/t > right_head``.

    Raises
    ------
    ValueError
        On invalid input or vacuum generation (see :func:`star_state`).
    """
    lstate, rstate, g = _validate(left, right, gamma)
    p_star, u_star = _star_state(lstate, rstate, g, 1e-14, 100)
    return _wave_speeds(lstate, rstate, g, p_star, u_star)


# ---------------------------------------------------------------------------------------
# Sampling
# ---------------------------------------------------------------------------------------


def exact_riemann(
    x: np.ndarray,
    t: float,
    left: RiemannState,
    right: RiemannState,
    gamma: float,
    x0: float = 0.0,
) -> dict[str, np.ndarray]:
    """Sample the exact solution of the Riemann problem at positions ``x`` and time ``t``.

    The solution is self-similar in ``s = (x - x0)/t`` and is sampled following Toro
    Sect. 4.5 (Fig. 4.14 flow chart): undisturbed states, shocks (eqs. 4.50-4.52,
    4.57-4.59), rarefaction fans sampled inside the fan (eqs. 4.56 and 4.63), and the
    star region on either side of the contact.

    Parameters
    ----------
    x : array_like
        Sample positions (any shape, finite).
    t : float
        Time, >= 0. At ``t == 0`` the initial discontinuous data are returned
        (``x < x0`` left, ``x >= x0`` right).
    left, right : RiemannState
        Initial states for ``x < x0`` and ``x > x0``.
    gamma : float
        Ratio of specific heats, > 1.
    x0 : float, optional
        Position of the initial discontinuity.

    Returns
    -------
    dict[str, numpy.ndarray]
        ``"rho"`` (density), ``"v"`` (velocity), ``"p"`` (pressure) and ``"e"`` (specific
        internal energy ``p / ((gamma - 1) rho)``), float64 arrays with the shape of ``x``.
        A point lying exactly on a discontinuity takes the state on its left, except at
        ``t == 0``.

    Raises
    ------
    ValueError
        On invalid input (including ``t < 0`` and non-finite ``x``, ``t`` or ``x0``) or
        vacuum generation (Toro eq. 4.82).
    RuntimeError
        If the star-pressure iteration does not converge.
    """
    lstate, rstate, g = _validate(left, right, gamma)
    t_f = _check_finite("t", t)
    if t_f < 0.0:
        raise ValueError(f"t must be >= 0, got {t_f!r}")
    x0_f = _check_finite("x0", x0)
    xa = np.asarray(x, dtype=np.float64)
    if not np.all(np.isfinite(xa)):
        raise ValueError("x must contain only finite values")

    rho_l, u_l, p_l = lstate
    rho_r, u_r, p_r = rstate
    rho = np.empty_like(xa)
    u = np.empty_like(xa)
    p = np.empty_like(xa)

    if t_f == 0.0:
        is_left = xa < x0_f
        rho[...] = np.where(is_left, rho_l, rho_r)
        u[...] = np.where(is_left, u_l, u_r)
        p[...] = np.where(is_left, p_l, p_r)
        return {"rho": rho, "v": u, "p": p, "e": p / ((g - 1.0) * rho)}

    p_star, u_star = _star_state(lstate, rstate, g, 1e-14, 100)
    rho_sl, rho_sr = _star_densities(lstate, rstate, g, p_star)
    ws = _wave_speeds(lstate, rstate, g, p_star, u_star)
    c_l = math.sqrt(g * p_l / rho_l)
    c_r = math.sqrt(g * p_r / rho_r)
    s = (xa - x0_f) / t_f

    g1 = 2.0 / (g + 1.0)
    g2 = (g - 1.0) / (g + 1.0)
    exp_rho = 2.0 / (g - 1.0)
    exp_p = 2.0 * g / (g - 1.0)

    # Left of the contact (s <= u*): left state | left wave | left star state.
    m_l = s <= ws["left_head"]
    m_sl = (s > ws["left_tail"]) & (s <= u_star)
    m_fl = (s > ws["left_head"]) & (s <= ws["left_tail"])  # empty for a shock
    # Right of the contact (s > u*): right star state | right wave | right state.
    m_r = s > ws["right_head"]
    m_sr = (s > u_star) & (s <= ws["right_tail"])
    m_fr = (s > ws["right_tail"]) & (s <= ws["right_head"])  # empty for a shock

    for mask, (rk, uk, pk) in (
        (m_l, (rho_l, u_l, p_l)),
        (m_sl, (rho_sl, u_star, p_star)),
        (m_sr, (rho_sr, u_star, p_star)),
        (m_r, (rho_r, u_r, p_r)),
    ):
        rho[mask] = rk
        u[mask] = uk
        p[mask] = pk

    if np.any(m_fl):  # left fan interior, Toro eq. (4.56)
        sf = s[m_fl]
        base = g1 + g2 / c_l * (u_l - sf)
        rho[m_fl] = rho_l * base**exp_rho
        u[m_fl] = g1 * (c_l + 0.5 * (g - 1.0) * u_l + sf)
        p[m_fl] = p_l * base**exp_p
    if np.any(m_fr):  # right fan interior, Toro eq. (4.63)
        sf = s[m_fr]
        base = g1 - g2 / c_r * (u_r - sf)
        rho[m_fr] = rho_r * base**exp_rho
        u[m_fr] = g1 * (-c_r + 0.5 * (g - 1.0) * u_r + sf)
        p[m_fr] = p_r * base**exp_p

    return {"rho": rho, "v": u, "p": p, "e": p / ((g - 1.0) * rho)}
