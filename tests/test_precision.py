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


def test_f32_run_lands_on_an_end_time_that_float32_rounds_down():
    """float32(0.35) < 0.35: the run must stop there instead of looping on no-op chunks."""
    assert float(np.float32(0.35)) < 0.35
    res = jaxsph.run("uniform", dim=1, n=16, t_end=0.35, precision="f32", chunk_steps=50)
    assert float(res.final.time) == float(np.float32(0.35))


def test_frames_report_density_and_pressure_at_their_own_time():
    res = jaxsph.run("sod", n=180, t_end=0.05)
    f = res.frames[-1]
    gamma = res.summary["gamma"]
    np.testing.assert_allclose(f["pressure"], (gamma - 1) * f["density"] * f["internal_energy"],
                               rtol=1e-12)
    eta = res.scene.physics.eta_h
    np.testing.assert_allclose(f["smoothing_length"], eta * f["mass"] / f["density"], rtol=1e-7)
