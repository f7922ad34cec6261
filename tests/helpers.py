"""Small shared helpers for the tests (no expected values live here)."""

import numpy as np

import jaxsph


def sod_l1(n, **kw):
    """L1(rho) of a Sod run against the exact solution, mean over particles in [-0.45, 0.45]."""
    res = jaxsph.run("sod", n=n, **kw)
    f = res.frames[-1]
    x = f["position"][:, 0]
    ref = res.scene.reference(f["position"], f["time"])
    sel = (x >= -0.45) & (x <= 0.45)
    return float(np.mean(np.abs(f["density"][sel] - ref["rho"][sel]))), res


def total_energy(frame):
    m, v, e = frame["mass"], frame["velocity"], frame["internal_energy"]
    return float(np.sum(m * (0.5 * np.sum(v * v, axis=1) + e)))


def total_momentum(frame):
    return (frame["mass"][:, None] * frame["velocity"]).sum(axis=0)
