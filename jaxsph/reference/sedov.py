"""Exact Sedov-Taylor point-blast similarity solution for a uniform, cold ambient gas.

Host-side numpy/scipy reference used to validate SPH blast-wave runs. An energy ``E`` is
released instantaneously at the origin (a plane, a line or a point) of an ideal gas with
adiabatic index ``gamma``, uniform density ``rho0``, zero pressure and zero velocity. The
flow is self-similar: a strong shock at

    R(t) = xi0 * (E t**2 / rho0) ** (1 / (dim + 2)),

moves into the gas and the profiles behind it depend on ``r / R(t)`` only.

Sources
-------
* L. I. Sedov, *Similarity and Dimensional Methods in Mechanics*, Academic Press (1959),
  ch. IV: the closed-form (parametric) solution of the point-blast problem.
* J. R. Kamm and F. X. Timmes, "On efficient generation of numerically robust Sedov
  solutions", Los Alamos report LA-UR-07-2849 (2007), sect. 2: the notation used here
  (the parameter ``V``, the factors ``x1..x4`` and exponents ``alpha0..alpha5``) for the
  standard case with uniform ambient density (``omega = 0``, ``V0 < V < V2``).

The implementation is written from the equations in those references.

Solution in brief
-----------------
With ``j = dim``, the similarity variable ``lambda = r / R`` and the post-shock state of a
strong shock of speed ``Rdot = 2 R / ((j + 2) t)``,

    rho2 = rho0 (gamma + 1) / (gamma - 1),   v2 = 2 Rdot / (gamma + 1),
    p2 = 2 rho0 Rdot**2 / (gamma + 1),

the profiles are ``rho = rho2 g``, ``v = v2 f``, ``p = p2 h``, where ``lambda, f, g, h``
are explicit products of powers of four linear functions ``x1..x4`` of a parameter
``V = v t / r`` that runs from ``V0 = 2 / ((j + 2) gamma)`` at the centre to
``V2 = 4 / ((j + 2)(gamma + 1))`` at the shock (Kamm & Timmes eqs. for the standard case).
``xi0`` follows from the energy integral (below).

Numerics
--------
* The curve is parametrised by ``s = ln x2`` (``x2 = 0`` at the centre), so that the centre
  ``s -> -inf`` is resolved without cancellation; there ``lambda ~ x2**(-alpha2)`` with
  ``-alpha2 = (gamma - 1) / (2 gamma + j - 2)``, so ``rho -> 0`` like
  ``r**(j / (gamma - 1))``, ``v -> 0`` linearly and ``p`` tends to a finite value.
* In the Kamm & Timmes form the exponents ``alpha4`` and ``alpha5`` of the density and
  pressure both have a pole at ``gamma = 2`` (where ``x3`` and ``x4`` become proportional)
  that cancels in the product ``x3**alpha4 * x4**alpha5``. That product is evaluated here as
  ``exp(k L + S ln x4)`` with ``k = alpha4 (2 - gamma)``, ``S = alpha4 + alpha5`` written as
  a pole-free rational function and ``L = ln(x3 / x4) / (2 - gamma)`` computed with
  ``log1p``, which is smooth through ``gamma = 2``.
* For ``dim = 3`` the factor ``x3`` degenerates at ``gamma = 7``. This module supports
  ``1 < gamma <= 5`` (all geometries), where the solution was verified.
* Radii are inverted to ``s`` by a table-seeded, vectorised Newton iteration on
  ``ln lambda(s)`` (quadratically convergent, to machine precision), so 10**5 radii cost a
  few milliseconds; the table and ``xi0`` are cached per ``(gamma, dim)``.

Energy convention
-----------------
``E`` is the total energy (kinetic plus internal) of the blast,

    E = int_0^R (rho v**2 / 2 + p / (gamma - 1)) sigma_j r**(j - 1) dr,

with ``sigma_1 = 2``, ``sigma_2 = 2 pi``, ``sigma_3 = 4 pi``: for ``dim = 3`` the energy of
the point blast, for ``dim = 2`` the energy per unit length of the line blast, and for
``dim = 1`` the energy per unit area of the plane blast, counting BOTH sides ``x < 0`` and
``x > 0`` (the slab ``-R < x < R``). Kamm & Timmes use ``sigma_1 = 1`` (one half-space),
so their planar ``alpha`` is half of ``xi0**-3`` here.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "GAMMA_MAX",
    "sedov_constant",
    "sedov_profiles",
    "shock_radius",
]

#: Largest adiabatic index accepted: the implementation is verified for ``1 < gamma <= 5``.
GAMMA_MAX = 5.0

# s = ln x2 is tabulated on a uniform grid in ln(lambda) for s in [_S_TAB, 0]; below
# _S_TAB, x2 < 5e-18 and ln lambda is linear in s to double precision, which is used for
# extrapolation and for the analytic tail of the energy integral.
_S_TAB = -40.0
_N_TAB = 20001
_NEWTON_MAXITER = 30
_NEWTON_RTOL = 1e-13  # on ln(lambda), i.e. relative accuracy of the radius


# ---------------------------------------------------------------------------------------
# Validation
# ---------------------------------------------------------------------------------------


def _check_positive(name: str, value: float) -> float:
    if isinstance(value, bool):
        raise ValueError(f"{name} must be a real number, got {value!r}")
    try:
        val = float(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a real number, got {value!r}") from exc
    if not math.isfinite(val):
        raise ValueError(f"{name} must be finite, got {val!r}")
    if val <= 0.0:
        raise ValueError(f"{name} must be > 0, got {val!r}")
    return val


def _check_gamma(gamma: float) -> float:
    if isinstance(gamma, bool):
        raise ValueError(f"gamma must be a real number, got {gamma!r}")
    try:
        val = float(gamma)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"gamma must be a real number, got {gamma!r}") from exc
    if not math.isfinite(val):
        raise ValueError(f"gamma must be finite, got {val!r}")
    if val <= 1.0:
        raise ValueError(f"gamma must be > 1, got {val!r}")
    if val > GAMMA_MAX:
        raise ValueError(
            f"gamma = {val!r} is not supported: this Sedov solution is implemented for "
            f"1 < gamma <= {GAMMA_MAX}"
        )
    return val


def _check_dim(dim: int) -> int:
    if isinstance(dim, bool) or not isinstance(dim, int | np.integer):
        raise ValueError(f"dim must be the integer 1, 2 or 3, got {dim!r}")
    if int(dim) not in (1, 2, 3):
        raise ValueError(f"dim must be 1 (planar), 2 (cylindrical) or 3 (spherical), got {dim}")
    return int(dim)


def _check_radii(r: np.ndarray | float) -> np.ndarray:
    try:
        arr = np.asarray(r)
        if np.iscomplexobj(arr) or arr.dtype == object:
            raise TypeError
        arr = arr.astype(np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError("r must be an array of real numbers") from exc
    if not np.all(np.isfinite(arr)):
        raise ValueError("r must be finite")
    if np.any(arr < 0.0):
        raise ValueError(f"r must be >= 0, got min(r) = {float(arr.min())!r}")
    return arr


# ---------------------------------------------------------------------------------------
# Similarity solution in the parameter s = ln x2
# ---------------------------------------------------------------------------------------


def _log1p_ratio(k: float | np.ndarray, eps: float) -> float | np.ndarray:
    """``log1p(k eps) / eps``, continued by its limit ``k`` at ``eps = 0``."""
    if eps == 0.0:
        return k
    return np.log1p(np.multiply(k, eps)) / eps


@dataclass(frozen=True)
class _Solution:
    """Coefficients (Kamm & Timmes notation, omega = 0), table and constant for one case."""

    gamma: float
    dim: int
    a: float
    b: float
    c: float
    d: float
    e: float
    alpha0: float
    alpha1: float
    alpha2: float
    alpha3: float
    k4: float  # alpha4 * (2 - gamma), finite at gamma = 2
    s45: float  # alpha4 + alpha5, finite at gamma = 2
    eps: float  # 2 - gamma
    ld: float  # ln(d / b) / (2 - gamma), finite at gamma = 2
    y_lo: float  # ln lambda at s = _S_TAB
    dy: float  # spacing of the uniform ln(lambda) grid of the table
    s_of_y: np.ndarray  # s at ln lambda = y_lo + i dy
    xi0: float

    # -- profile functions ------------------------------------------------------------

    def _core(self, s: np.ndarray) -> tuple[np.ndarray, ...]:
        """``x2``, ``V``, ``ln x1``, ``ln x3``, ``ln lambda`` and ``d ln lambda / ds``."""
        x2 = np.exp(s)
        v = (1.0 + x2 / self.b) / self.c
        x1 = self.a * v
        x3 = self.d * (1.0 - self.e * v)
        lx1 = np.log(x1)
        lx3 = np.log(x3)
        loglam = -self.alpha0 * lx1 - self.alpha2 * s - self.alpha1 * lx3
        dloglam = -self.alpha2 + x2 / (self.b * self.c) * (
            self.alpha1 * self.d * self.e / x3 - self.alpha0 * self.a / x1
        )
        return x2, v, lx1, lx3, loglam, dloglam

    def loglam(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``ln lambda(s)`` and its derivative ``d ln lambda / ds`` (> 0)."""
        _, _, _, _, loglam, dloglam = self._core(s)
        return loglam, dloglam

    def state(self, s: np.ndarray) -> tuple[np.ndarray, ...]:
        """``ln lambda``, ``d ln lambda / ds``, ``f``, ``ln g`` and ``ln h`` at ``s``.

        ``f = v / v2``, ``g = rho / rho2`` and ``h = p / p2``; ``s = -inf`` gives the
        centre (``f = 0``, ``ln g = -inf``, finite ``ln h``).
        """
        _, v, lx1, lx3, loglam, dloglam = self._core(s)
        j = self.dim
        x4_over_b = 1.0 - self.c * v / self.gamma  # > 0 on the solution curve
        lx4 = np.log(self.b * x4_over_b)
        with np.errstate(under="ignore"):
            f = np.exp(lx1 + loglam)  # f = x1 lambda
        # ell = ln(x3 / x4) / eps = ln(d / b) / eps + ln(1 + eps j V / (2 x4 / b)) / eps,
        # eps = 2 - gamma (x3 / x4 -> 1 as gamma -> 2)
        ell = self.ld + _log1p_ratio(0.5 * j * v / x4_over_b, self.eps)
        common = self.k4 * ell + self.s45 * lx4  # = alpha4 ln x3 + alpha5 ln x4
        logg = self.alpha3 * s + common
        logh = self.alpha0 * j * lx1 - 2.0 * self.alpha1 * lx3 + lx4 + common
        return loglam, dloglam, f, logg, logh

    # -- inversion lambda -> s --------------------------------------------------------

    def solve(self, loglam_target: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``f``, ``ln g``, ``ln h`` where ``ln lambda = loglam_target`` (finite, <= 0)."""
        # Seed from the table (linear extrapolation below it, where ln lambda is linear in
        # s to double precision), one cheap Newton step, then Newton steps that evaluate the
        # full state until the residual in ln lambda is at round-off level.
        pos = (loglam_target - self.y_lo) / self.dy
        i = np.clip(pos.astype(np.int64), 0, self.s_of_y.size - 2)
        s_i = self.s_of_y[i]
        s = s_i + (pos - i) * (self.s_of_y[i + 1] - s_i)
        s = np.where(pos < 0.0, self.s_of_y[0] + (loglam_target - self.y_lo) / -self.alpha2, s)
        val, der = self.loglam(s)
        s = np.minimum(s - (val - loglam_target) / der, 0.0)
        scale = _NEWTON_RTOL * np.maximum(1.0, np.abs(loglam_target))
        for _ in range(_NEWTON_MAXITER):
            loglam, dloglam, f, logg, logh = self.state(s)
            res = loglam - loglam_target
            if np.all(np.abs(res) <= scale):
                return f, logg, logh
            s = np.minimum(s - res / dloglam, 0.0)
        raise RuntimeError("Sedov: Newton inversion of lambda(V) did not converge")


def _coefficients(gamma: float, dim: int) -> dict[str, float]:
    g = gamma
    j = float(dim)
    eps = 2.0 - g
    d1 = 2.0 + j * (g - 1.0)  # 2 + j (gamma - 1)
    d2 = 2.0 * g + j - 2.0  # 2 (gamma - 1) + j
    den = j * (3.0 - g) + 2.0 * (g - 1.0)  # (j + 2)(gamma + 1) - 2 (2 + j (gamma - 1))
    a = (j + 2.0) * (g + 1.0) / 4.0
    b = (g + 1.0) / (g - 1.0)
    c = (j + 2.0) * g / 2.0
    d = (j + 2.0) * (g + 1.0) / den
    e = d1 / 2.0
    alpha0 = 2.0 / (j + 2.0)
    alpha2 = -(g - 1.0) / d2
    alpha1 = (j + 2.0) * g / d1 * (2.0 * j * eps / (g * (j + 2.0) ** 2) - alpha2)
    alpha3 = j / d2
    # alpha4 = (j + 2) alpha1 / (2 - gamma), alpha5 = -2 / (2 - gamma): both have a pole at
    # gamma = 2; only alpha4 (2 - gamma) and alpha4 + alpha5 (pole-free) are needed.
    k4 = (j + 2.0) * alpha1
    s45 = (j - 2.0) * den / (d2 * d1)
    # d / b = 1 - 2 j (2 - gamma) / den
    ld = float(_log1p_ratio(-2.0 * j / den, eps))
    return {
        "a": a,
        "b": b,
        "c": c,
        "d": d,
        "e": e,
        "alpha0": alpha0,
        "alpha1": alpha1,
        "alpha2": alpha2,
        "alpha3": alpha3,
        "k4": k4,
        "s45": s45,
        "eps": eps,
        "ld": ld,
    }


def _surface(dim: int) -> float:
    return (2.0, 2.0 * math.pi, 4.0 * math.pi)[dim - 1]


def _energy_integral(sol: _Solution) -> float:
    """``I = int_0^1 (g f**2 + h) lambda**(j - 1) d lambda`` (dimensionless energy)."""
    from scipy import integrate  # here: scipy.integrate costs 0.3 s of every import

    j = sol.dim

    def integrand(s: float) -> float:
        loglam, dloglam, f, logg, logh = sol.state(np.array([s]))
        val = (np.exp(logg) * f**2 + np.exp(logh)) * np.exp(j * loglam) * dloglam
        return float(val[0])

    body, _ = integrate.quad(integrand, _S_TAB, 0.0, epsabs=0.0, epsrel=1e-12, limit=400)
    # Below _S_TAB the parameter x2 < 5e-18, and every factor is an exact exponential in s
    # to double precision: lambda**j ~ exp(j (-alpha2) s), g f**2 lambda**j ~
    # exp((alpha3 - (j + 2) alpha2) s), h -> const, d ln lambda / ds -> -alpha2.
    loglam, _, f, logg, logh = sol.state(np.array([_S_TAB]))
    lam_j = float(np.exp(j * loglam[0]))
    slope = -sol.alpha2
    tail_h = float(np.exp(logh[0])) * lam_j * slope / (j * slope)
    tail_g = float(np.exp(logg[0]) * f[0] ** 2) * lam_j * slope / (sol.alpha3 + (j + 2) * slope)
    return body + tail_h + tail_g


def _newton_s(sol: _Solution, target: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Newton iteration for ``ln lambda(s) = target`` from the guess ``s``."""
    scale = _NEWTON_RTOL * np.maximum(1.0, np.abs(target))
    for _ in range(_NEWTON_MAXITER):
        val, der = sol.loglam(s)
        res = val - target
        if np.all(np.abs(res) <= scale):
            return s
        s = np.minimum(s - res / der, 0.0)
    raise RuntimeError("Sedov: Newton inversion of lambda(V) did not converge")


@functools.lru_cache(maxsize=64)
def _solution(gamma: float, dim: int) -> _Solution:
    coef = _coefficients(gamma, dim)
    proto = _Solution(
        gamma=gamma,
        dim=dim,
        **coef,
        y_lo=math.nan,
        dy=math.nan,
        s_of_y=np.zeros(0),
        xi0=math.nan,
    )
    # ln lambda(s) on a fine grid: check monotonicity, then invert it on a uniform grid in
    # ln lambda (seeded by interpolation, refined by Newton).
    s_fine = np.linspace(_S_TAB, 0.0, 4 * _N_TAB)
    y_fine, dy_fine = proto.loglam(s_fine)
    if not (np.all(np.isfinite(y_fine)) and np.all(dy_fine > 0.0)):
        raise RuntimeError(f"Sedov: lambda(V) is not monotonic for gamma={gamma}, dim={dim}")
    y_lo = float(y_fine[0])
    y_tab = np.linspace(y_lo, 0.0, _N_TAB)
    s_of_y = _newton_s(proto, y_tab, np.interp(y_tab, y_fine, s_fine))
    s_of_y.setflags(write=False)
    proto = dataclasses.replace(proto, y_lo=y_lo, dy=float(y_tab[1] - y_tab[0]), s_of_y=s_of_y)
    energy = _energy_integral(proto)
    # E = sigma_j * 8 xi0**-(j+2) E / ((gamma**2 - 1)(j + 2)**2) * I
    alpha = 8.0 * _surface(dim) * energy / ((gamma * gamma - 1.0) * (dim + 2.0) ** 2)
    return dataclasses.replace(proto, xi0=alpha ** (-1.0 / (dim + 2.0)))


# ---------------------------------------------------------------------------------------
# Public API
# ---------------------------------------------------------------------------------------


def sedov_constant(gamma: float, dim: int) -> float:
    """Dimensionless shock-radius constant ``xi0`` of the Sedov-Taylor blast wave.

    Parameters
    ----------
    gamma : float
        Adiabatic index, ``1 < gamma <= GAMMA_MAX`` (= 5).
    dim : int
        Geometry: 1 (planar), 2 (cylindrical) or 3 (spherical).

    Returns
    -------
    float
        ``xi0`` such that ``R(t) = xi0 (E t**2 / rho0)**(1 / (dim + 2))``, where ``E`` is
        the total blast energy (``dim = 3``), the energy per unit length (``dim = 2``) or
        the energy per unit area counting both sides of the plane (``dim = 1``). It is
        obtained from the energy integral of the similarity profiles,
        ``xi0**-(dim+2) = 8 sigma I / ((gamma**2 - 1)(dim + 2)**2)`` with
        ``I = int_0^1 (g f**2 + h) lambda**(dim-1) d lambda``, ``sigma = 2, 2 pi, 4 pi``.
        Results are cached.

    Raises
    ------
    ValueError
        If ``gamma`` or ``dim`` is out of range.
    """
    return _solution(_check_gamma(gamma), _check_dim(dim)).xi0


def shock_radius(t: float, energy: float, rho0: float, gamma: float, dim: int) -> float:
    """Shock radius ``R(t) = xi0 (E t**2 / rho0)**(1 / (dim + 2))``.

    Parameters
    ----------
    t : float
        Time since the explosion, > 0.
    energy : float
        Blast energy ``E`` > 0 (see :func:`sedov_constant` for its meaning per geometry).
    rho0 : float
        Ambient density, > 0.
    gamma : float
        Adiabatic index, ``1 < gamma <= GAMMA_MAX``.
    dim : int
        Geometry: 1, 2 or 3.

    Returns
    -------
    float
        The shock radius (distance from the plane, axis or point of the explosion).

    Raises
    ------
    ValueError
        On invalid input.
    """
    t = _check_positive("t", t)
    energy = _check_positive("energy", energy)
    rho0 = _check_positive("rho0", rho0)
    xi0 = sedov_constant(gamma, dim)
    return xi0 * (energy * t * t / rho0) ** (1.0 / (_check_dim(dim) + 2.0))


def sedov_profiles(
    r: np.ndarray | float,
    t: float,
    energy: float,
    rho0: float,
    gamma: float,
    dim: int,
) -> dict[str, np.ndarray]:
    """Density, radial velocity, pressure and specific internal energy of the blast.

    Parameters
    ----------
    r : array_like
        Radii (distance from the plane, axis or point of the explosion), any shape,
        finite and >= 0.
    t : float
        Time since the explosion, > 0.
    energy : float
        Blast energy ``E`` > 0 (see :func:`sedov_constant` for its meaning per geometry).
    rho0 : float
        Ambient density, > 0 (the ambient pressure is zero).
    gamma : float
        Adiabatic index, ``1 < gamma <= GAMMA_MAX``.
    dim : int
        Geometry: 1 (planar), 2 (cylindrical) or 3 (spherical).

    Returns
    -------
    dict of str to numpy.ndarray
        float64 arrays of the shape of ``r``: ``"rho"`` (density), ``"v"`` (radial
        velocity, directed away from the origin; for ``dim = 1`` the velocity of the gas at
        ``|x| = r`` away from the plane), ``"p"`` (pressure) and ``"e"`` (specific internal
        energy ``p / ((gamma - 1) rho)``). Points with ``r <= R(t)`` carry the post-shock
        flow (``r = R`` gives the strong-shock Rankine-Hugoniot state), points with
        ``r > R(t)`` the ambient state ``(rho0, 0, 0, 0)``. At the centre ``rho -> 0``,
        ``v -> 0`` and ``p`` tends to a finite value, all returned exactly at ``r = 0``;
        ``e`` diverges there like ``r**(-dim / (gamma - 1))`` and is ``+inf`` at ``r = 0``
        (and where it overflows float64 very close to it). No NaN is produced.

    Raises
    ------
    ValueError
        On invalid input.
    """
    t = _check_positive("t", t)
    energy = _check_positive("energy", energy)
    rho0 = _check_positive("rho0", rho0)
    gamma = _check_gamma(gamma)
    dim = _check_dim(dim)
    r = _check_radii(r)

    sol = _solution(gamma, dim)
    big_r = sol.xi0 * (energy * t * t / rho0) ** (1.0 / (dim + 2.0))
    rdot = 2.0 * big_r / ((dim + 2.0) * t)
    rho2 = rho0 * (gamma + 1.0) / (gamma - 1.0)
    v2 = 2.0 * rdot / (gamma + 1.0)
    p2 = 2.0 * rho0 * rdot * rdot / (gamma + 1.0)
    e2 = p2 / ((gamma - 1.0) * rho2)

    flat = r.ravel()
    rho = np.full(flat.shape, rho0)
    v = np.zeros(flat.shape)
    p = np.zeros(flat.shape)
    e = np.zeros(flat.shape)

    inside = flat <= big_r
    if np.any(inside):
        lam = flat[inside] / big_r
        f = np.zeros(lam.shape)
        logg = np.full(lam.shape, -np.inf)
        logh = np.empty(lam.shape)
        pos = lam > 0.0
        if np.any(pos):
            f[pos], logg[pos], logh[pos] = sol.solve(np.log(lam[pos]))
        if not np.all(pos):
            logh[~pos] = sol.state(np.array([-np.inf]))[4][0]  # finite central pressure
        with np.errstate(over="ignore", under="ignore"):
            rho[inside] = rho2 * np.exp(logg)
            v[inside] = v2 * f
            p[inside] = p2 * np.exp(logh)
            e[inside] = e2 * np.exp(logh - logg)
    shape = r.shape
    return {
        "rho": rho.reshape(shape),
        "v": v.reshape(shape),
        "p": p.reshape(shape),
        "e": e.reshape(shape),
    }
