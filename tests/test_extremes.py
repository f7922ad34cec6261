"""The stability map's cases (jaxsph.stability): each runs to the end within its stated
bounds or stops with a named cause, never with a non-finite number, in float64 and float32.

The bounds (:data:`jaxsph.stability.BOUNDS`) are stated for the map's resolution; these
tests run the tubes at n = 200, half of it, and hold them to :data:`FACTOR` times the
bound on L1 (a first-order error at the shocks doubles). The full sweep is
``benchmarks/stability_map.py``.
"""

import numpy as np
import pytest

import jaxsph
from jaxsph.api import precision_warnings
from jaxsph.io.hdf5 import write_snapshot
from jaxsph.stability import BOUNDS, cases, find, momentum_bound, run_case

N = 200
FACTOR = 2.0


def check_ran(o):
    """A case that ran: finite, within its family's bounds, conserving momentum."""
    assert o["outcome"] == "ran", o["message"]
    assert o["finite"]
    assert o["t"] == pytest.approx(o["t_end"], rel=1e-6)
    b = BOUNDS[o["family"]]
    if "rho" in b:
        assert o["l1"] is not None and o["particles_in_region"] > 10
        assert o["l1"]["rho"] < FACTOR * b["rho"], o["l1"]
        assert np.isfinite(o["l1"]["P"]) and np.isfinite(o["l1"]["v"])
    assert o["energy"] < b["energy"], o["energy"]
    assert o["momentum"] < momentum_bound(o["family"], o["precision"]), o["momentum"]


FAST = [c.name for c in cases() if c.fast and c.family not in ("cfl",)]
# The map finds float32 within 2 % of float64 on every short case; two are rerun here.
F32 = ["collide M1000", "contact 1e4"]


def test_the_largest_pressure_ratio_runs_within_its_bounds():
    check_ran(run_case(find("pressure 1e10"), "f64", n=N))


@pytest.mark.slow
@pytest.mark.parametrize("name", [c for c in FAST if c.split()[0] in ("recede", "near_vacuum",
                                                                      "contact")])
def test_fast_cases_run_within_their_bounds_f64(name):
    check_ran(run_case(find(name), "f64", n=N))


@pytest.mark.slow
@pytest.mark.parametrize("name", F32)
def test_fast_cases_run_within_their_bounds_f32(name):
    check_ran(run_case(find(name), "f32", n=N))


def test_a_long_inviscid_run_at_half_the_courant_factor_conserves_energy():
    o = run_case(find("long M4 C=0.15"), "f64")
    check_ran(o)
    assert o["steps"] == 100_000


@pytest.mark.slow
def test_a_step_past_the_stable_limit_stops_with_its_cause_and_a_finite_last_state():
    o = run_case(find("cfl 2"), "f64", n=N)
    assert o["outcome"] == "stopped"
    assert o["cause"] == "h_solve"
    assert "cfl = 2" in o["message"] and "stable limit" in o["message"]
    assert o["finite"]
    assert 0 < o["steps"] < 50


def test_a_float32_stop_says_that_float32_may_be_the_cause():
    # A fixed step far above the Courant limit: e < 0 within a few steps, in both precisions.
    for precision in ("f32", "f64"):
        with pytest.raises(jaxsph.SimulationError) as info:
            jaxsph.run("sod", n=90, fixed_dt=0.02, precision=precision)
        assert info.value.cause == "negative_energy"
        said = "float32" in str(info.value) and "rerun in f64" in str(info.value)
        assert said == (precision == "f32"), str(info.value)


@pytest.mark.slow
def test_nearly_cold_gas_in_float32_warns_that_heat_is_below_its_resolution():
    o = run_case(find("cold 1e-10"), "f32", n=N)
    check_ran(o)
    assert any("thermal energy falls to" in w for w in o["warnings"]), o["warnings"]
    # The same gas at 1e-2 of the kinetic energy is within float32's reach.
    warm = run_case(find("cold 1e-02"), "f32", n=N)
    assert not any("thermal energy" in w for w in warm["warnings"]), warm["warnings"]


@pytest.mark.slow
def test_float32_energy_at_its_round_off_floor_is_reported():
    # Sod at a small Courant factor: f64's energy error falls as dt^2, float32's cannot.
    small = jaxsph.run("sod", n=400, precision="f32", cfl=0.05, force_cfl=0.04)
    floor = [w for w in small.summary["warnings"] if "round-off floor" in w]
    assert floor, small.summary["warnings"]
    f64 = jaxsph.run("sod", n=400, precision="f64", cfl=0.05, force_cfl=0.04)
    assert f64.summary["warnings"] == []
    e32 = small.summary["conservation"]["energy"]["max_relative_change"]
    e64 = f64.summary["conservation"]["energy"]["max_relative_change"]
    assert e32 > 3 * e64


def test_energy_change_beyond_a_thousandth_is_reported_in_any_precision():
    def cons(de):
        return {"energy": {"max_relative_change": de}}

    assert precision_warnings(cons(2e-3), 100, "f64", []) != []
    assert precision_warnings(cons(5e-4), 100, "f64", []) == []


def test_no_file_ever_holds_a_non_finite_number(tmp_path):
    res = jaxsph.run("sod", n=40, t_end=0.01)
    frame = dict(res.final_frame)
    write_snapshot(tmp_path / "ok.h5", frame, box=(2.0,), origin=(-0.5,), gamma=1.4)
    bad = dict(frame, pressure=np.asarray(frame["pressure"]).copy())
    bad["pressure"][7] = np.nan
    with pytest.raises(ValueError, match="pressure holds 1 non-finite values .*particle 7"):
        write_snapshot(tmp_path / "bad.h5", bad, box=(2.0,), origin=(-0.5,), gamma=1.4)
    assert not (tmp_path / "bad.h5").exists() and not (tmp_path / "bad.h5.tmp").exists()


@pytest.mark.slow
def test_the_long_inviscid_run_at_the_default_courant_factor_stops_as_unstable():
    # The map's finding: the leapfrog with its predicted e and v grows a lattice mode on an
    # inviscid wave at C = 0.3 (not at 0.15 over 10^5 steps); the run says so.
    o = run_case(find("long M4 C=0.3"), "f64")
    assert o["outcome"] == "stopped", o
    assert o["cause"] == "unstable", o["message"]
    assert "a different step" in o["message"]
    assert o["finite"]
    assert 5_000 < o["steps"] < 20_000


def test_the_command_line_prints_a_runs_warnings(capsys, tmp_path):
    from jaxsph.cli import main

    # Cold streams in float32: the thermal energy is below float32's resolution of the total.
    assert main(["run", "sod", "--precision", "f32", "--set", "n=60", "--set", "t_end=0.02",
                 "--set", "v_left=1", "--set", "v_right=-1", "--set", "rho_right=1",
                 "--set", "p_left=1e-10", "--set", "p_right=1e-10", "--quiet",
                 "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "warning: float32: the thermal energy falls to" in out
