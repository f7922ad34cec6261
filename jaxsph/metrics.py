"""Errors against a reference solution and conservation diagnostics (host side, numpy).

L1 errors are means over the particles in the scene's region:
``L1(q) = (1/N_region) sum_a |q_a - q_exact(x_a)|``.

Conservation: mass and energy as relative changes from the first frame; linear momentum
as ``max_t |P(t) - P(0)| / S`` with ``S = max_t sum_a m_a |v_a|`` (the momentum scale of
the flow), or ``sum_a m_a c_a`` when nothing moves.
"""

from __future__ import annotations

import numpy as np


def physical_positions(frame: dict, origin) -> np.ndarray:
    return np.asarray(frame["position"]) + np.asarray(origin)[None, :]


def profile_of(position: np.ndarray, velocity: np.ndarray, profile: str = "x",
               center=None) -> tuple[np.ndarray, np.ndarray]:
    """``(coordinate [n], velocity [n])`` of a profile (physical positions).

    ``"x"``: x and v_x; ``"r"``: distance from ``center`` and radial velocity; ``"phi"``:
    distance from ``center`` and azimuthal velocity (2-D, counter-clockwise positive).
    """
    position = np.asarray(position, np.float64)
    velocity = np.asarray(velocity, np.float64)
    if profile == "x":
        return position[:, 0], velocity[:, 0]
    d = position - np.asarray(center, np.float64)[None, :]
    r = np.sqrt(np.sum(d * d, axis=1))
    safe = np.where(r > 0, r, 1.0)
    if profile == "r":
        return r, np.where(r > 0, np.sum(d * velocity, axis=1) / safe, 0.0)
    if profile == "phi":
        return r, np.where(r > 0, (d[:, 0] * velocity[:, 1] - d[:, 1] * velocity[:, 0]) / safe,
                           0.0)
    raise ValueError(f"unknown profile {profile!r}")


def l1_errors(frame: dict, reference, origin, region, gamma: float, profile: str = "x",
              center=None) -> dict | None:
    """L1 errors of rho, v (the profile velocity), P and e against ``reference`` in
    ``region`` (an interval of the profile coordinate)."""
    if reference is None:
        return None
    x = physical_positions(frame, origin)
    coord, vel = profile_of(x, frame["velocity"], profile, center)
    ref = reference(x, frame["time"])
    sel = np.ones(x.shape[0], bool)
    if region is not None:
        sel = (coord >= region[0]) & (coord <= region[1])
    if not sel.any():
        return None
    ours = {"rho": frame["density"], "v": vel, "P": frame["pressure"],
            "e": frame["internal_energy"]}
    theirs = {"rho": ref["rho"], "v": ref["v"], "P": ref["p"], "e": ref["e"]}
    return {k: float(np.mean(np.abs(np.asarray(ours[k])[sel] - np.asarray(theirs[k])[sel])))
            for k in ours} | {"particles": int(sel.sum())}


def totals(frame: dict) -> dict:
    m = np.asarray(frame["mass"])
    v = np.asarray(frame["velocity"])
    e = np.asarray(frame["internal_energy"])
    kinetic = 0.5 * np.sum(m * np.sum(v * v, axis=1))
    thermal = np.sum(m * e)
    return {"mass": float(np.sum(m)), "momentum": (m[:, None] * v).sum(axis=0),
            "momentum_abs": float(np.sum(m * np.linalg.norm(v, axis=1))),
            "kinetic": float(kinetic), "thermal": float(thermal),
            "energy": float(kinetic + thermal)}


def conservation(frames: list[dict], gamma: float, every: list[dict] | None = None) -> dict:
    """Mass, momentum and energy conservation over the saved frames (or over ``every``,
    the :func:`totals` of frames that were streamed to disk; ``frames`` then needs only the
    first)."""
    t = every if every is not None else [totals(f) for f in frames]
    first, last = t[0], t[-1]
    scale = max(x["momentum_abs"] for x in t)
    if scale == 0.0:
        f0 = frames[0]
        c = np.sqrt(gamma * (gamma - 1.0) * np.asarray(f0["internal_energy"]))
        scale = float(np.sum(np.asarray(f0["mass"]) * c))
    dp = max(float(np.linalg.norm(x["momentum"] - first["momentum"])) for x in t)
    de = [abs(x["energy"] - first["energy"]) / abs(first["energy"]) for x in t]
    return {
        "mass": {"initial": first["mass"], "final": last["mass"],
                 "relative_change": abs(last["mass"] - first["mass"]) / first["mass"]},
        "momentum": {"initial": first["momentum"].tolist(), "final": last["momentum"].tolist(),
                     "scale": scale, "relative_change": dp / scale if scale > 0 else 0.0},
        "energy": {"initial": first["energy"], "final": last["energy"],
                   "relative_change": abs(last["energy"] - first["energy"]) / abs(first["energy"]),
                   "max_relative_change": max(de)},
    }


def observed_order(n: list[int], err: list[float]) -> float:
    """Least-squares slope of log(err) against log(1/n)."""
    x = np.log(1.0 / np.asarray(n, float))
    y = np.log(np.asarray(err, float))
    return float(np.polyfit(x, y, 1)[0])
