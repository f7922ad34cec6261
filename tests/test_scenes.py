"""The validation scenes at small sizes: each against its exact reference, and conserving.

Every bound here was set from the method's measured behaviour with room for round-off and
platform noise, never from the code's own output at the asserted size: a regression of the
physics (a wrong force, a wrong boundary, a wrong reference) moves the figure well past it.
"""

import numpy as np
import pytest
from helpers import total_energy, total_momentum

import jaxsph
from jaxsph.metrics import observed_order
from jaxsph.reference.sedov import shock_radius


def _conserves(res, energy_tol=1e-3, momentum_tol=1e-10):
    first, last = res.frames[0], res.frames[-1]
    assert float(np.sum(last["mass"])) == pytest.approx(float(np.sum(first["mass"])), rel=1e-14)
    scale = float(np.sum(first["mass"] * np.linalg.norm(first["velocity"], axis=1))) or 1.0
    dp = np.abs(total_momentum(last) - total_momentum(first)).max() / scale
    assert dp < momentum_tol, dp
    de = abs(total_energy(last) - total_energy(first)) / abs(total_energy(first))
    assert de < energy_tol, de


def test_scenes_lists_every_validation_scene():
    for name in ("sound_wave", "sedov", "noh", "gresho", "kelvin_helmholtz", "square",
                 "blast_wave"):
        assert name in jaxsph.SCENES


def test_sound_wave_1d_converges_at_second_order():
    """Without viscosity the linear wave's error after one period falls as dx^2."""
    ns, errs = [16, 32, 64], []
    for n in ns:
        res = jaxsph.run("sound_wave", dim=1, n=n)
        errs.append(res.summary["metrics"]["l1_v"])
        _conserves(res, energy_tol=1e-10, momentum_tol=1e-10)
    order = observed_order(ns, errs)
    assert order > 1.8, (errs, order)
    # At 64 per wavelength the wave keeps its amplitude and phase to about 1 %.
    assert res.summary["metrics"]["l1_v_relative"] < 0.02


@pytest.mark.parametrize("dim", [2, pytest.param(3, marks=pytest.mark.slow)])
def test_sound_wave_travels_in_2d_and_3d(dim):
    """The plane wave crosses the periodic box once and returns: its velocity error is a
    small fraction of the amplitude (a wave that stood still or reversed would be off by
    about 100 % of it; with M4 and the kernel gradient the error levels off near 9 % in
    2-D), and nothing moves across the wave."""
    res = jaxsph.run("sound_wave", dim=dim, n=32)  # M6, IAD, h = 1.4 dx by default here
    rel = res.summary["metrics"]["l1_v_relative"]
    assert rel < 0.04, rel
    v = res.frames[-1]["velocity"]
    assert np.max(np.abs(v[:, 1:])) < 1e-3 * 1e-4
    _conserves(res, energy_tol=1e-10, momentum_tol=1e-10)


@pytest.mark.slow
def test_sound_wave_2d_with_a_wide_kernel_converges_at_second_order():
    """With the kernel gradient at h = 1.2 dx the 2-D wave's error levels off (a fixed phase
    error from the lattice sums: 4.7e-7 at 128, 4.0e-7 at 256); at h = 2.4 dx that error is
    below the resolution's own and the error falls as dx^2 (measured orders 1.76 / 1.95 /
    2.03 from 32 to 256)."""
    ns, errs = [64, 128], []
    for n in ns:
        res = jaxsph.run("sound_wave", dim=2, n=n, eta_h=2.4, gradient="kernel")
        errs.append(res.summary["metrics"]["l1_v"])
    order = observed_order(ns, errs)
    assert order > 1.8, (errs, order)
    _conserves(res, energy_tol=1e-10, momentum_tol=1e-10)


@pytest.mark.slow
def test_sedov_2d_shock_radius_and_profile():
    """A 32^2 blast: the shock within 6 % of the similarity radius (with R = xi0
    (E t^2 / rho0)^(1/4), xi0 = 1.15379 for gamma 5/3 in 2-D), the density behind it within
    40 % in L1 (the lattice smears the thin shell at this size), energy conserved."""
    res = jaxsph.run("sedov", dim=2, n=32)
    m = res.summary["metrics"]
    R = 1.15379 * (1.0 * 0.1**2 / 1.0) ** 0.25
    assert m["shock_radius_exact"] == pytest.approx(R, rel=1e-4)
    assert abs(m["shock_radius"] / R - 1.0) < 0.06, m
    assert m["l1_rel_rho"] < 0.4, m
    assert 1.8 < m["peak_density"] < 4.2, m
    _conserves(res, energy_tol=2e-3)
    # The physics passes run on compacted pairs: at most twice the pairs inside a support
    # (1.85 here), where the list itself, with its skin and padding, holds over four times.
    nb = res.summary["neighbors"]
    assert nb["compact"] > 0 and nb["force_slots_over_real"] <= 2.0, nb
    assert nb["slots"] > 2.0 * nb["force_slots"], nb


@pytest.mark.slow
def test_sedov_3d_shock_radius():
    res = jaxsph.run("sedov", dim=3, n=16)
    m = res.summary["metrics"]
    R = 1.15167 * (1.0 * 0.05**2 / 1.0) ** 0.2
    assert abs(m["shock_radius"] / R - 1.0) < 0.08, m
    assert m["l1_rel_rho"] < 0.5, m
    _conserves(res, energy_tol=5e-3)


def test_sedov_reference_radius_is_the_similarity_constant():
    # gamma 5/3 in 3-D: xi0 = 1.15167 (the constant), to its printed digits.
    assert shock_radius(1.0, 1.0, 1.0, 5.0 / 3.0, 3) == pytest.approx(1.15167, abs=2e-5)


@pytest.mark.slow
def test_noh_2d_plateau_and_shock_position():
    """A 2-D Noh implosion at 30^2 per side to t = 0.6: the shocked plateau near 16 and the
    shock near r = t/3 = 0.2 (its half-height point sits about a smoothing length ahead at
    this size: +22 %, +11 % at 50^2; a shock at speed 1/2 would be +50 %); the open boundary
    loses no mass, momentum stays zero."""
    res = jaxsph.run("noh", dim=2, n=30)
    m = res.summary["metrics"]
    assert 0.0 < m["shock_radius"] / 0.2 - 1.0 < 0.35, m
    assert 9.5 < m["plateau_density"] < 18.0, m  # 12.1 at 30^2, 13.8 at 50^2
    assert m["plateau_density_exact"] == pytest.approx(16.0)
    assert m["l1_rel_rho"] < 0.6, m  # 0.42 at 30^2, 0.26 at 50^2
    f0, f1 = res.frames[0], res.frames[-1]
    assert np.sum(f1["mass"]) == pytest.approx(np.sum(f0["mass"]), rel=1e-14)
    scale = float(np.sum(f0["mass"] * np.linalg.norm(f0["velocity"], axis=1)))
    assert np.abs(total_momentum(f1)).max() / scale < 1e-10
    de = abs(total_energy(f1) - total_energy(f0)) / total_energy(f0)
    assert de < 2e-3, de
    nb = res.summary["neighbors"]  # compacted pairs: 1.40 x the real ones here
    assert nb["compact"] > 0 and nb["force_slots_over_real"] <= 2.0, nb


def test_gresho_vortex_holds_its_rotation():
    """The stationary vortex at 32^2 to t = 0.5: L1 of v_phi well below its peak 1 and
    most of the kinetic energy kept; a force or boundary error would spin it down or apart."""
    res = jaxsph.run("gresho", n=32, t_end=0.5)
    m = res.summary["metrics"]
    assert m["l1_v_phi"] < 0.12, m
    assert m["kinetic_energy_kept"] > 0.6, m
    _conserves(res, energy_tol=1e-3, momentum_tol=1e-10)


def test_square_keeps_its_pressure_and_moves_with_the_flow():
    """The dense square advected at (1, 1) for a quarter of the box: the pressure stays near
    2.5 on average (standard SPH's blip at the contact is a few per cent at this size) and
    the particles of the square stay inside the moved square."""
    res = jaxsph.run("square", n=32, t_end=0.25)
    m = res.summary["metrics"]
    assert m["l1_p_relative"] < 0.1, m
    assert m["shape_kept"] > 0.9, m
    _conserves(res, energy_tol=1e-4, momentum_tol=1e-10)


@pytest.mark.slow
def test_kelvin_helmholtz_mode_grows_at_the_linear_rate():
    res = jaxsph.run("kelvin_helmholtz", n=64, t_end=1.5)
    m = res.summary["metrics"]
    assert 0.05 < m["mode_amplitude"] < 0.3, m
    assert 1.5 < m["growth_rate"] < 4.5, m


@pytest.mark.slow
def test_blast_wave_between_walls_against_the_reference():
    """Woodward-Colella at 400 particles to t = 0.038 against the 16000-cell finite-volume
    reference: L1(rho) a small fraction of the peak density (about 6 at that time), nothing
    through the walls, energy conserved (the walls do no work)."""
    res = jaxsph.run("blast_wave", n=400)
    l1 = res.summary["l1"]["rho"]
    assert l1 < 0.2, l1  # 0.078 measured at 400
    x = res.frames[-1]["position"][:, 0]
    assert x.min() > 0.0 and x.max() < 1.0
    f0, f1 = res.frames[0], res.frames[-1]
    de = abs(total_energy(f1) - total_energy(f0)) / total_energy(f0)
    assert de < 2e-3, de


def test_scene_viscosity_defaults_apply_and_yield_to_the_user():
    """Sedov runs at alpha 0.75 and Noh at beta 1 by default (each measured better there,
    see the scenes); a user's value wins, and other scenes keep the engine's (1, 2)."""
    from jaxsph.scenes.base import make_scene

    assert float(make_scene("sedov", n=16).params.alpha) == 0.75
    assert float(make_scene("sedov", n=16).params.beta) == 2.0
    assert float(make_scene("noh", n=16).params.beta) == 1.0
    assert float(make_scene("noh", n=16, beta=2.0).params.beta) == 2.0
    assert float(make_scene("sedov", n=16, alpha=1.0).params.alpha) == 1.0
    sod = make_scene("sod")
    assert (float(sod.params.alpha), float(sod.params.beta)) == (1.0, 2.0)
