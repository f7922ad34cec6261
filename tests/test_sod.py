"""Sod shock tube against the exact Riemann solution (gamma = 1.4, t = 0.2)."""

import functools

import numpy as np
import pytest
from helpers import sod_l1 as _sod_l1

from jaxsph.metrics import observed_order

# PySPH's standard SPH scheme on this machine (the peer figures).
PYSPH_L1 = {720: 3.03e-3, 1440: 1.96e-3}


@functools.cache
def sod_l1(n):
    return _sod_l1(n)


@pytest.mark.slow
def test_sod_converges_at_three_resolutions():
    ns = [180, 360, 720]
    errs = [sod_l1(n)[0] for n in ns]
    order = observed_order(ns, errs)
    print(f"L1(rho): {dict(zip(ns, errs, strict=True))}, order {order:.2f}")
    assert errs[0] > errs[1] > errs[2]
    assert order > 0.8
    assert errs[2] < PYSPH_L1[720]


def test_sod_states_match_the_exact_star_region():
    """Plateau values between the contact and the shock, and the shock position."""
    _, res = sod_l1(720)
    f = res.frames[-1]
    x = f["position"][:, 0]
    plateau = (x > 0.22) & (x < 0.32)  # between the contact (0.186) and the shock (0.350)
    # Toro (2009) Table 4.3, test 1: p* = 0.30313, u* = 0.92745, rho*_R = 0.26557.
    np.testing.assert_allclose(np.median(f["pressure"][plateau]), 0.30313, rtol=5e-3)
    np.testing.assert_allclose(np.median(f["velocity"][plateau, 0]), 0.92745, rtol=5e-3)
    np.testing.assert_allclose(np.median(f["density"][plateau]), 0.26557, rtol=5e-3)
    # Shock where the density crosses the mid value between 0.26557 and 0.125.
    order = np.argsort(x)
    xs, rho = x[order], f["density"][order]
    right = xs > 0.3
    i = np.argmax(right & (rho < 0.5 * (0.26557 + 0.125)))
    assert abs(xs[i] - 0.2 * 1.75216) < 0.01


@pytest.mark.slow
def test_sod_beats_the_pysph_figures_at_720_and_1440():
    ns = [720, 1440, 2880]
    errs = [sod_l1(n)[0] for n in ns]
    print(f"L1(rho): {dict(zip(ns, errs, strict=True))}, order {observed_order(ns, errs):.2f}")
    assert errs[0] < PYSPH_L1[720]
    assert errs[1] < PYSPH_L1[1440]
    assert observed_order(ns, errs) > 0.8
