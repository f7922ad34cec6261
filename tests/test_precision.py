"""float32 is a working speed option; its error against float64 is measured."""

import numpy as np

import jaxsph


def test_f32_run_tracks_f64():
    a = jaxsph.run("sod", n=180, t_end=0.1, precision="f64")
    b = jaxsph.run("sod", n=180, t_end=0.1, precision="f32")
    assert b.final.particles.position.dtype == np.float32
    assert b.final.derivs.density.dtype == np.float32
    ra = np.asarray(a.frames[-1]["density"])
    rb = np.asarray(b.frames[-1]["density"], dtype=np.float64)
    diff = np.max(np.abs(ra - rb))
    print(f"max |rho_f32 - rho_f64| = {diff:.3e}; L1(rho) f64 "
          f"{a.summary['l1']['rho']:.4e}, f32 {b.summary['l1']['rho']:.4e}")
    assert diff < 2e-3  # f32 round-off (1e-7) amplified at the shock, not a blow-up
    assert abs(a.summary["l1"]["rho"] - b.summary["l1"]["rho"]) < 0.05 * a.summary["l1"]["rho"]
    assert a.summary["conservation"]["momentum"]["relative_change"] < 1e-12
    assert b.summary["conservation"]["momentum"]["relative_change"] < 1e-5
