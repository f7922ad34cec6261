"""Bad input gets a clear error before anything compiles; failing runs name the cause."""

import contextlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsph
from jaxsph.io import read_snapshot

_EVENTS: list[str] = []
jax.monitoring.register_event_duration_secs_listener(
    lambda name, *a, **k: _EVENTS.append(name))


@contextlib.contextmanager
def no_compilation():
    start = len(_EVENTS)
    yield
    compiled = [e for e in _EVENTS[start:] if "compile" in e]
    assert not compiled, f"something was compiled before the error: {compiled}"


def _good():
    n = 16
    physics = jaxsph.Physics(dim=1, box=(1.0,))
    x = (np.arange(n) + 0.5) / n
    fields = dict(position=x[:, None], velocity=np.zeros((n, 1)), internal_energy=np.ones(n),
                  mass=np.full(n, 1.0 / n), smoothing_length=np.full(n, 1.2 / n))
    return fields, physics


def _particles(**fields):
    return jaxsph.Particles(**{k: jnp.asarray(v) for k, v in fields.items()})


def _check(fields, physics, match):
    p = _particles(**fields)
    params = jaxsph.Params.create()
    with no_compilation(), pytest.raises(ValueError, match=match):
        jaxsph.run_particles(p, params, physics, 0.1)


@pytest.mark.parametrize("field,value,match", [
    ("mass", 0.0, r"mass must be > 0; particle 3 has mass = 0.0"),
    ("mass", -1.0, r"mass must be > 0; particle 3 has mass = -1.0"),
    ("smoothing_length", 0.0, r"h must be > 0; particle 3 has h = 0.0"),
    ("smoothing_length", -0.1, r"h must be > 0; particle 3 has h = -0.1"),
    ("internal_energy", np.nan, r"internal_energy must be finite; particle 3"),
    ("mass", np.inf, r"mass must be finite; particle 3"),
])
def test_bad_particle_values(field, value, match):
    fields, physics = _good()
    fields[field] = fields[field].copy()
    fields[field][3] = value
    _check(fields, physics, match)


def test_non_finite_velocity():
    fields, physics = _good()
    fields["velocity"][5, 0] = np.nan
    _check(fields, physics, r"velocity must be finite; particle 5")


@pytest.mark.parametrize("x", [1.0, 1.5, -0.01])
def test_particle_outside_the_box(x):
    fields, physics = _good()
    fields["position"][2, 0] = x
    _check(fields, physics, r"particle 2 is outside the box: position\[0\] = .* not in \[0, 1")


def test_mismatched_shapes():
    fields, physics = _good()
    fields["mass"] = fields["mass"][:-1]
    _check(fields, physics, r"mass must have shape \[16\] to match position \[16, 1\], got \[15\]")
    fields, physics = _good()
    fields["velocity"] = np.zeros((16, 2))
    _check(fields, physics, r"velocity must have shape \[16, 1\]")
    fields, _ = _good()
    _check(fields, jaxsph.Physics(dim=2, box=(1.0, 1.0)), r"position has dim 1 but physics.dim")


def test_unknown_scene_and_parameter():
    with no_compilation():
        listed = ("blast_wave, gresho, kelvin_helmholtz, noh, sedov, sod, sound_wave, square, "
                  "uniform")
        with pytest.raises(ValueError, match=rf"unknown scene 'sodd'; available: {listed}"):
            jaxsph.run("sodd")
        with pytest.raises(ValueError, match=r"unknown parameter\(s\) rho_lft for scene 'sod'"):
            jaxsph.run("sod", rho_lft=1.0)
        with pytest.raises(ValueError, match=r"kernel"):
            jaxsph.run("sod", kernel="gauss")
        with pytest.raises(ValueError, match=r"gradient must be one of \('kernel', 'iad'\), "
                                             r"got 'sideways'"):
            jaxsph.run("sod", gradient="sideways")


@pytest.mark.parametrize("kw,message", [
    (dict(rho_left=-1.0), r"rho_left must be >= 0 \(0 for vacuum\), got -1.0"),
    (dict(p_left=-0.5), r"p_left must be >= 0, got -0.5"),
    (dict(rho_right=0.0), r"p_right must be 0 where rho_right = 0 \(vacuum\), got 0.1"),
    (dict(rho_left=0.0, p_left=0.0, rho_right=0.0, p_right=0.0),
     r"both 0: the tube would be empty"),
    (dict(n=10), r"n must be an integer >= 20"),
])
def test_bad_riemann_states(kw, message):
    with no_compilation(), pytest.raises(ValueError, match=message):
        jaxsph.run("sod", **kw)


def test_a_run_that_blows_up_names_step_and_particle_and_keeps_the_last_state(tmp_path):
    # A fixed step far above the Courant limit: the run goes non-finite within a few steps.
    with pytest.raises(jaxsph.SimulationError) as info:
        jaxsph.run("sod", n=90, fixed_dt=0.02, out=tmp_path)
    err = info.value
    assert err.cause == "negative_energy"  # the first sign of trouble: e < 0 after a kick
    assert f"negative internal energy at step {err.step}" in str(err)
    assert f"particle {err.particle};" in str(err)
    assert err.step >= 1 and 0 <= err.particle < 180
    snap = read_snapshot(tmp_path / "last_good.h5")
    assert snap["step"] == err.step - 1
    for name in ("position", "velocity", "density", "internal_energy"):
        assert np.all(np.isfinite(snap[name])), name
    assert np.all(np.isfinite(np.asarray(err.last_good.particles.velocity)))


def test_non_finite_values_stop_the_run_with_step_and_particle():
    # Velocities of 1e160 sound speeds: beta mu^2 in the viscosity overflows to inf.
    with pytest.raises(jaxsph.SimulationError) as info:
        jaxsph.run("uniform", dim=1, n=16, velocity_noise=1e160, fixed_dt=1e-3)
    err = info.value
    assert err.cause == "nonfinite"
    assert f"non-finite value at step {err.step}, particle {err.particle};" in str(err)
    last = err.last_good.particles
    assert np.all(np.isfinite(np.asarray(last.position)))
    assert int(err.last_good.step) == err.step - 1


def test_collapsing_time_step_stops_with_its_cause():
    with pytest.raises(jaxsph.SimulationError, match=r"time step collapsed below dt_min") as info:
        jaxsph.run("sod", n=90, dt_min=1.0)
    assert info.value.cause == "dt_collapse"
    assert info.value.particle is not None and info.value.particle >= 0


def test_bad_run_options():
    with pytest.raises(ValueError, match="t_end must be > 0"):
        jaxsph.run("sod", t_end=-1.0)
    with pytest.raises(ValueError, match="precision must be 'f64' or 'f32'"):
        jaxsph.run("sod", precision="f16")
    with pytest.raises(ValueError, match="capacity_multiplier must be >= 1"):
        jaxsph.run("sod", capacity_multiplier=0.5)
    with pytest.raises(ValueError, match="compact must be 'auto', 'on' or 'off', got 'yes'"):
        jaxsph.run("sod", compact="yes")


def test_a_bad_blast_flag_is_refused():
    with pytest.raises(ValueError, match="blast must be true or false"):
        jaxsph.run("sod", n=40, t_end=0.01, blast="maybe")
