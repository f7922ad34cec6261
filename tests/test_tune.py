"""Tuning by gradient (jaxsph.tune, jaxsph tune): the loss, its gradient, the files, the errors."""

import json
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsph
from jaxsph import driver, tuning
from jaxsph.io.hdf5 import write_snapshot
from jaxsph.scenes import make_scene


def test_parse_loss_forms_and_errors():
    spec = tuning.parse_loss("l1:rho", None, 0.2)
    assert spec == tuning.LossSpec("l1", (("rho", 1.0),), (0.2,))
    spec = tuning.parse_loss("l2: rho=1, v=0.5", "0.2,0.1", 0.2)
    assert spec.norm == "l2" and spec.weights == (("rho", 1.0), ("v", 0.5))
    assert spec.times == (0.1, 0.2)
    for bad, times, words in (("rho", None, "look like"), ("l3:rho", None, "norm"),
                              ("l1:density", None, "field"), ("l1:rho=-1", None, "> 0"),
                              ("l1:rho=x", None, "number"), ("l1:rho,rho", None, "twice"),
                              ("l1:", None, "no field"), ("l1:rho", "0.3", "outside"),
                              ("l1:rho", "0", "outside"), ("l1:rho", "a", "numbers")):
        with pytest.raises(ValueError, match=words):
            tuning.parse_loss(bad, times, 0.2)


def test_norm_loss_against_numpy():
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=50), rng.normal(size=50)
    mask = rng.random(50) < 0.6
    d = (a - b)[mask]
    assert float(tuning.norm_loss(a, b, mask, "l1")) == pytest.approx(np.abs(d).mean(), 1e-14)
    assert float(tuning.norm_loss(a, b, mask, "l2")) == pytest.approx(
        np.sqrt((d * d).mean()), 1e-14)
    # zero difference: a finite gradient (the root's guard)
    g = jax.grad(lambda x: tuning.norm_loss(x, x * 1.0, jnp.ones(3, bool), "l2"))(jnp.ones(3))
    assert np.all(np.isfinite(np.asarray(g)))


def _setup(n=40, t_end=0.05, loss="l1:rho", **scene_kw):
    sc = make_scene("sod", n=n, t_end=t_end, **scene_kw)
    spec = tuning.parse_loss(loss, None, t_end)
    particles, search, nbrs = driver.prepare(sc.particles, sc.params, sc.physics)
    return sc, spec, particles, search, nbrs


def test_loss_is_the_run_metric_at_the_same_step():
    """The tuning loss at the starting values equals the L1(rho) of a checked run
    (jaxsph.run, its end-of-step frame) with the same fixed step."""
    sc, spec, particles, search, nbrs = _setup()
    dt = 0.05 / 100
    fn = tuning.make_loss(sc, particles, search, nbrs, sc.params, spec,
                          tuning.ExactTarget(sc, spec.times), dt)
    value = float(jax.jit(lambda u: fn(u)[0])(tuning.from_params(sc.params, ("alpha",))))
    checked = jaxsph.run("sod", n=40, t_end=0.05, fixed_dt=dt, chunk_steps=100)
    assert checked.summary["steps"] == 100
    assert value == pytest.approx(checked.summary["l1"]["rho"], rel=1e-9)
    # a weighted mix is the weighted sum of the single-field losses
    mix = tuning.parse_loss("l1:rho=2,v=0.5", None, 0.05)
    fn2 = tuning.make_loss(sc, particles, search, nbrs, sc.params, mix,
                           tuning.ExactTarget(sc, mix.times), dt)
    v2 = float(jax.jit(lambda u: fn2(u)[0])(tuning.from_params(sc.params, ("alpha",))))
    l1 = checked.summary["l1"]
    assert v2 == pytest.approx(2 * l1["rho"] + 0.5 * l1["v"], rel=1e-9)


def _fd_check(steps, n=40, t_end=0.1, rtol=1e-6, names=("alpha", "beta", "gamma"),
              p_left=True, **scene_kw):
    """``names`` of the Params and an initial-state component (the left pressure, which
    sets the left particles' internal energy)."""
    sc, spec, particles, search, nbrs = _setup(n, t_end, "l2:rho=1,v=1,P=1", **scene_kw)
    fn = tuning.make_loss(sc, particles, search, nbrs, sc.params, spec,
                          tuning.ExactTarget(sc, spec.times), t_end / steps)
    u0 = tuning.from_params(sc.params, names)
    if p_left:
        u0["p_left"] = tuning.unconstrained(0.9)
    grad = jax.jit(jax.grad(lambda u: fn(u)[0]))(u0)
    value = jax.jit(lambda u: fn(u)[0])
    # forward mode (one tangent per value) gives the same gradient and value
    (v_fwd, aux), g_fwd = jax.jit(tuning.forward_value_and_grad(fn, has_aux=True))(u0)
    assert float(v_fwd) == pytest.approx(float(value(u0)), rel=1e-13)
    assert aux["state"].particles.position.shape == particles.position.shape
    for k in u0:
        eps = 1e-5
        up, um = dict(u0), dict(u0)
        up[k], um[k] = u0[k] + eps, u0[k] - eps
        fd = (float(value(up)) - float(value(um))) / (2 * eps)
        assert np.isfinite(float(grad[k]))
        assert float(grad[k]) == pytest.approx(fd, rel=rtol), k
        assert float(g_fwd[k]) == pytest.approx(float(grad[k]), rel=1e-9), k


def test_tuning_gradient_matches_finite_differences():
    """d(loss)/d(alpha, beta, gamma, p_left) against central differences (float64, 300
    fixed steps of Sod through the shock's formation, the target's slope included)."""
    _fd_check(300, rtol=2e-6)


@pytest.mark.slow
def test_gradients_of_the_options_constants_match_finite_differences():
    """The conductivity's alpha_u and the mm97 switch's alpha_min and sigma (its per-particle
    alpha is state carried through the scan), 300 fixed steps of Sod. (alpha_min's
    derivative met central differences to 3.2e-6, hence 5e-6 here; forward and reverse mode
    agree to 1e-9.) Slow: 30 s; the default run keeps alpha and beta's check."""
    _fd_check(300, rtol=5e-6, names=("alpha", "alpha_u", "alpha_min", "sigma"),
              p_left=False, conductivity="price2008", viscosity_switch="mm97")


@pytest.mark.slow
def test_gradients_of_the_cd10_switch_constants_match_finite_differences():
    """The Cullen & Dehnen switch's alpha (its ceiling), alpha_min and sigma through its
    jump (a max) and its exponential decay, 300 fixed steps of Sod."""
    _fd_check(300, rtol=5e-6, names=("alpha", "alpha_min", "sigma"), p_left=False,
              viscosity_switch="cd10")


@pytest.mark.slow
def test_tuning_gradient_matches_finite_differences_over_1000_steps():
    _fd_check(1000, t_end=0.2, rtol=2e-6)


def test_snapshot_target_is_the_kernel_interpolation(tmp_path):
    """SnapshotTarget against the formula written out in numpy (M4 in 1-D, minimum image)."""
    fine = jaxsph.run("sod", n=30, t_end=0.02, out=tmp_path / "fine")
    snap = tmp_path / "fine" / "final.h5"
    sc = make_scene("sod", n=20, t_end=0.02)
    tgt = tuning.SnapshotTarget(snap, sc, sc.physics, (0.02,))
    f = fine.final_frame
    xb = np.asarray(f["position"])[:, 0] + sc.origin[0]
    vol = np.asarray(f["mass"]) / np.asarray(f["density"])
    hb = np.asarray(f["smoothing_length"])
    xa = np.linspace(-0.49, 1.49, 17)
    period = sc.physics.box[0]

    def m4(q):
        return np.where(q < 1, 1 - 1.5 * q**2 + 0.75 * q**3,
                        np.where(q < 2, 0.25 * (2 - q) ** 3, 0.0))

    d = xa[:, None] - xb[None, :]
    d = d - period * np.round(d / period)
    w = vol[None, :] * (2.0 / 3.0) / hb[None, :] * m4(np.abs(d) / hb[None, :])
    expect_rho = (w * np.asarray(f["density"])[None, :]).sum(1) / w.sum(1)
    expect_p = (w * np.asarray(f["pressure"])[None, :]).sum(1) / w.sum(1)
    out = tgt(jnp.asarray(xa[:, None]), 0.02)
    np.testing.assert_allclose(np.asarray(out["rho"]), expect_rho, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(out["P"]), expect_p, rtol=1e-12)
    assert np.all(np.asarray(out["valid"]))


def test_tune_lowers_the_loss_and_writes_its_files(tmp_path):
    res = jaxsph.tune("sod", n=40, t_end=0.05, iterations=6, learning_rate=0.3,
                      out=tmp_path / "t")
    hist = res.history
    assert len(hist) == 6 and hist[0]["params"]["alpha"] == pytest.approx(1.0)
    assert res.summary["mode"] == "forward"  # "auto" with two values
    assert res.summary["best_loss"] < hist[0]["loss"]
    # the checked runs: the tuned values lower L1(rho) on a fresh run
    before, after = res.summary["before"]["l1"]["rho"], res.summary["after"]["l1"]["rho"]
    assert after < before
    assert after == pytest.approx(res.after.summary["l1"]["rho"])
    saved = json.loads((tmp_path / "t" / "tune.json").read_text())
    assert [h["loss"] for h in saved["iterations"]] == [h["loss"] for h in hist]
    for h in saved["iterations"]:
        assert set(h) >= {"loss", "params", "grad_norm", "wall_s"}
        assert h["params"]["alpha"] >= 0 and h["params"]["beta"] >= 0
    for name in ("tune.png", "summary.json", "final.h5", "profiles.png"):
        assert (tmp_path / "t" / name).stat().st_size > 0
    tuned = json.loads((tmp_path / "t" / "summary.json").read_text())
    assert tuned["alpha"] == pytest.approx(res.summary["tuned"]["alpha"])


@pytest.mark.slow
def test_lbfgs_runs_and_lowers_the_loss():
    res = jaxsph.tune("sod", n=20, t_end=0.03, iterations=3, optimizer="lbfgs", fit="alpha",
                      mode="reverse")
    assert res.summary["mode"] == "reverse"
    assert res.summary["best_loss"] < res.history[0]["loss"]
    assert res.summary["tuned"]["beta"] == pytest.approx(2.0)


def test_tune_errors_come_before_anything_compiles(tmp_path, monkeypatch):
    def no_run(*a, **k):
        raise AssertionError("a run started before the input was checked")

    monkeypatch.setattr(tuning.api, "run", no_run)
    cases = [(dict(fit="alpha,delta"), "unknown parameter 'delta'"),
             (dict(learning_rate=-0.1), "learning_rate must be > 0"),
             (dict(iterations=0), "iterations must be >= 1"),
             (dict(optimizer="sgd"), "optimizer must be one of"),
             (dict(loss="l1:mass"), "loss field"),
             (dict(times="0.5"), "outside"),
             (dict(target=tmp_path / "none.h5"), "does not exist"),
             (dict(fit="p_middle"), "choose from alpha, beta, gamma, alpha_u, alpha_min, sigma, "
                                       "p_left, p_right"),
             (dict(fit="sigma"), "sigma acts only with a per-particle alpha switch"),
             (dict(fit="alpha,alpha_u"), "alpha_u acts only with a conductivity"),
             (dict(fit="alpha", guess={"p_left": 0.5}), "fit does not name"),
             (dict(fit="p_left", guess={"p_left": -1.0}), "> 0"),
             (dict(fit="gamma", guess={"gamma": 1.5}), "cannot set gamma"),
             (dict(mode="backward"), "mode must be one of auto, forward, reverse")]
    for kw, words in cases:
        with pytest.raises(ValueError, match=words):
            tuning.tune("sod", n=20, **kw)
    with pytest.raises(ValueError, match="no exact reference"):
        tuning.tune("kelvin_helmholtz", n=16)
    # a target of another dimension, another box, another time
    frame = {"position": np.zeros((4, 2)), "velocity": np.zeros((4, 2)),
             "density": np.ones(4), "pressure": np.ones(4), "internal_energy": np.ones(4),
             "mass": np.ones(4), "smoothing_length": np.ones(4), "time": 0.2, "step": 1}
    write_snapshot(tmp_path / "two_d.h5", frame, box=(1.0, 1.0), origin=(0.0, 0.0), gamma=1.4)
    with pytest.raises(ValueError, match="is 2-D; scene 'sod' is 1-D"):
        tuning.tune("sod", n=20, target=tmp_path / "two_d.h5")
    one = {k: (v[:, :1] if k in ("position", "velocity") else v) for k, v in frame.items()}
    write_snapshot(tmp_path / "box.h5", one, box=(3.0,), origin=(-0.5,), gamma=1.4)
    with pytest.raises(ValueError, match="has box"):
        tuning.tune("sod", n=20, target=tmp_path / "box.h5")
    write_snapshot(tmp_path / "time.h5", one, box=(2.0,), origin=(-0.5,), gamma=1.4)
    with pytest.raises(ValueError, match="holds t = 0.2; the loss asks for t = 0.1"):
        tuning.tune("sod", n=20, t_end=0.1, target=tmp_path / "time.h5")


def test_tune_cli_error_is_one_line():
    proc = subprocess.run([sys.executable, "-m", "jaxsph.cli", "tune", "sod", "--fit",
                           "alpha,zeta", "--quiet"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "unknown parameter 'zeta'" in lines[0]
    for extra, words in ((["--fit", "p_left", "--guess", "p_left=much"], "must be a number"),
                         (["--fit", "p_left", "--horizon", "0"], "horizon must be")):
        proc = subprocess.run([sys.executable, "-m", "jaxsph.cli", "tune", "sod", *extra,
                               "--quiet"], capture_output=True, text=True, timeout=120)
        lines = proc.stderr.strip().splitlines()
        assert proc.returncode == 2 and len(lines) == 1 and words in lines[0], proc.stderr


def test_initial_quantities_of_the_scenes_rebuild_their_states():
    """Scene.initial maps give the state the builder makes at another value."""
    for name, key, kw in (("sod", "p_left", {"n": 60}), ("sod", "p_right", {"n": 60}),
                          ("sedov", "energy", {"n": 16})):
        sc = make_scene(name, **kw)
        other = make_scene(name, **kw, **{key: 0.37})
        moved = sc.initial[key](sc.particles, jnp.asarray(0.37))
        np.testing.assert_allclose(np.asarray(moved.internal_energy),
                                   np.asarray(other.particles.internal_energy), rtol=1e-14)
    assert "p_left" not in make_scene("sod", n=60, p_left=0.0).initial  # cold: nothing to fit


@pytest.mark.slow
def test_inverse_problem_recovers_the_left_pressure_of_its_own_run():
    """The initial left pressure recovered by gradient from the final density of a run at
    the true value (the same particles and step, so the minimum is the truth), from 0.5:
    secant iterations on d(mean square)/du, the derivative through the whole run."""
    sc, spec, particles, search, nbrs = _setup(60, 0.05, "l2:rho")
    dt = 0.05 / 80
    probe = tuning.make_loss(sc, particles, search, nbrs, sc.params, spec,
                             tuning.ExactTarget(sc, spec.times), dt)
    aux = jax.jit(probe)({"p_left": tuning.unconstrained(1.0)})[1]
    fields, _ = jax.jit(lambda state, nb: tuning.observed_fields(
        state, nb, sc.params, sc.physics, search, sc))(aux["state"], aux["nbrs"])
    observed = {"rho": fields["rho"], "valid": jnp.ones(fields["rho"].shape, bool)}
    fn = tuning.make_loss(sc, particles, search, nbrs, sc.params, spec,
                          lambda x, t: observed, dt)
    vg = jax.jit(jax.value_and_grad(lambda x: fn({"p_left": x})[0] ** 2))
    x0, x1 = float(tuning.unconstrained(0.5)), float(tuning.unconstrained(0.6))
    first, g0 = vg(x0)
    for _ in range(20):
        value, g1 = vg(x1)
        x0, x1, g0 = x1, x1 - float(g1) * (x1 - x0) / (float(g1) - float(g0)), g1
        if abs(x1 - x0) < 1e-12:
            break
    p = float(jax.nn.softplus(x1))
    assert float(first) > 1e-4
    assert abs(p - 1.0) < 1e-6, p


@pytest.mark.slow
def test_tune_fits_an_initial_quantity(tmp_path):
    """jaxsph.tune with fit="p_left" against the exact solution: the loss falls, the
    recovered value and its error are in tune.json, and the checked run used it."""
    res = jaxsph.tune("sod", fit="p_left", guess={"p_left": 0.5}, loss="l2:rho",
                      optimizer="lbfgs", iterations=10, n=100, t_end=0.1, out=tmp_path)
    s = json.loads((tmp_path / "tune.json").read_text())
    q = s["initial"]["p_left"]
    assert q["start"] == 0.5 and q["scene_value"] == 1.0
    assert q["recovered"] == pytest.approx(res.values["p_left"], rel=1e-12)
    assert q["relative_error"] == pytest.approx(q["recovered"] - 1.0, rel=1e-12)
    # the smeared SPH profile biases it (-8% at n = 100; benchmarks/inverse.py: by n)
    assert abs(q["relative_error"]) < 0.12
    assert s["best_loss"] < 0.5 * s["iterations"][0]["loss"]
    assert s["iterations"][0]["params"]["p_left"] == pytest.approx(0.5, rel=1e-12)
    done = json.loads((tmp_path / "summary.json").read_text())
    assert done["parameters"]["p_left"] == pytest.approx(q["recovered"], rel=1e-12)


def test_auto_mode_is_forward_for_a_few_values():
    assert tuning.resolve_mode("auto", 1) == "forward"
    assert tuning.resolve_mode("auto", tuning.FORWARD_UP_TO) == "forward"
    assert tuning.resolve_mode("auto", tuning.FORWARD_UP_TO + 1) == "reverse"
    assert tuning.resolve_mode("reverse", 1) == "reverse"


@pytest.mark.slow
def test_truncated_horizon_holds_the_earlier_state_fixed():
    """horizon: the value is unchanged, no gradient reaches the initial state behind it,
    and alpha's gradient is that of the last steps alone (not the whole run's)."""
    sc, spec, particles, search, nbrs = _setup(40, 0.05, "l2:rho")
    target = tuning.ExactTarget(sc, spec.times)
    u = tuning.from_params(sc.params, ("alpha",)) | {"p_left": tuning.unconstrained(0.9)}
    out = {}
    for h in (None, 20):
        fn = tuning.make_loss(sc, particles, search, nbrs, sc.params, spec, target,
                              0.05 / 60, horizon=h)
        out[h] = jax.jit(jax.value_and_grad(lambda x, fn=fn: fn(x)[0]))(u)
    (v, g), (vh, gh) = out[None], out[20]
    assert float(vh) == pytest.approx(float(v), rel=1e-12)
    assert float(gh["p_left"]) == 0.0 and float(g["p_left"]) != 0.0
    assert float(gh["alpha"]) != 0.0
    assert abs(float(gh["alpha"]) - float(g["alpha"])) > 1e-6 * abs(float(g["alpha"]))


def test_exact_target_gives_nan_where_a_run_blew_up():
    """A non-finite position (a run that failed at trial parameters) gives NaN targets there
    rather than an error inside the host callback; finite rows are unchanged."""
    sc = make_scene("sedov", n=16)
    tgt = tuning.ExactTarget(sc, (sc.t_end,))
    x = jnp.asarray([[0.1, 0.0], [jnp.nan, 0.0], [0.0, 0.2]])
    out = jax.jit(lambda x: tgt(x, sc.t_end))(x)
    rho = np.asarray(out["rho"])
    assert np.isnan(rho[1]) and np.all(np.isfinite(rho[[0, 2]]))
    ref = sc.reference(np.asarray(x)[[0, 2]], sc.t_end)["rho"]
    np.testing.assert_allclose(rho[[0, 2]], ref, rtol=1e-14)


@pytest.mark.slow
def test_a_tuning_run_that_blows_up_stops_with_its_cause(tmp_path):
    """A fixed step far too long: the run fails for good, and tune stops with TuneError
    naming the parameters, the iteration and the remedy (no attempt to list a blown-up
    state); tune.json records the stop."""
    with pytest.raises(tuning.TuneError, match=r"alpha = 1.*iteration 0.*fixed_dt") as err:
        jaxsph.tune("sod", fit="alpha", n=40, t_end=0.05, fixed_dt=0.02, iterations=3,
                    out=tmp_path)
    assert err.value.history == []
    saved = json.loads((tmp_path / "tune.json").read_text())
    assert saved["stopped"] == "failed"
    assert saved["recoveries"] == []  # a failed run is not re-listed and run again
