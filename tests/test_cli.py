"""The command line: outputs, scene listing, one-line errors with exit codes."""

import json
import os
import shutil
import subprocess
import sys

import h5py
import numpy as np
import pytest

from jaxsph.cli import main


def test_the_running_hook_fires_once_after_the_programs_are_ready():
    """``jaxsph.run(on_running=...)`` (the CLI imports matplotlib from it, so that the import
    overlaps the steps rather than the set-up): called once, after the first chunk, when
    every program of the run is compiled or loaded; the run is the one without it."""
    import jaxsph
    from jaxsph import programs

    seen = []

    def hook():
        seen.append(programs.COUNTS["compiled"] + programs.COUNTS["loaded"])

    kw = dict(n=120, t_end=0.01, chunk_steps=10)
    res = jaxsph.run("sod", on_running=hook, **kw)
    assert res.stats.chunks >= 3  # several chunks, one call
    assert seen == [programs.COUNTS["compiled"] + programs.COUNTS["loaded"]]
    plain = jaxsph.run("sod", **kw)
    for k in ("position", "velocity", "internal_energy"):
        np.testing.assert_array_equal(res.frames[-1][k], plain.frames[-1][k])


def test_run_writes_summary_snapshot_and_plot(tmp_path, capsys):
    out = tmp_path / "sod"
    code = main(["run", "sod", "--n", "180", "--t-end", "0.05", "--set", "alpha=0.8",
                 "--out", str(out), "--quiet"])
    assert code == 0
    text = capsys.readouterr().out
    for word in ("L1 errors", "rho", "momentum", "energy", "steps", "import", "compile", "run"):
        assert word in text
    summary = json.loads((out / "summary.json").read_text())
    assert summary["alpha"] == 0.8
    assert summary["time"] == pytest.approx(0.05, abs=0)
    assert set(summary["l1"]) >= {"rho", "v", "P", "e"}
    assert set(summary["timings"]) >= {"import_s", "compile_s", "run_s"}
    assert summary["steps"] > 0
    with h5py.File(out / "final.h5") as f:
        for name in ("position", "velocity", "density", "pressure", "internal_energy", "mass",
                     "smoothing_length"):
            assert name in f
            assert f[name].shape[0] == 360
        assert f.attrs["time"] == pytest.approx(0.05, abs=0)
        assert f.attrs["dim"] == 1
        assert f.attrs["gamma"] == pytest.approx(1.4)
        np.testing.assert_allclose(f.attrs["box"], [2.0])
        x = f["position"][:, 0]
        assert x.min() >= -0.5 and x.max() < 1.5  # physical coordinates
    png = (out / "profiles.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000


def test_scenes_lists_parameters_and_defaults(capsys):
    assert main(["scenes"]) == 0
    text = capsys.readouterr().out
    for key in ("sod", "uniform", "rho_left", "v_left", "p_left", "rho_right", "v_right",
                "p_right", "gamma", "1.4", "0.125"):
        assert key in text


@pytest.mark.parametrize("argv,match", [
    (["run", "nosuch"], "unknown scene 'nosuch'"),
    (["run", "sod", "--set", "rho_left=-1"], "rho_left must be >= 0 (0 for vacuum)"),
    (["run", "sod", "--set", "bogus=1"], "unknown parameter(s) bogus"),
    (["run", "sod", "--set", "n=abc"], "n must be an integer"),
    (["run", "sod", "--set", "novalue"], "--set expects key=value"),
])
def test_bad_input_is_one_line_and_exit_2(argv, match, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert match in err
    assert err.count("\n") == 1 and "Traceback" not in err


def test_the_installed_command_reports_errors_without_traceback(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "jaxsph.cli", "run", "sod", "--set",
                           "p_right=-0.1", "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip() == "jaxsph: error: p_right must be >= 0, got -0.1"


def test_failed_run_exits_3_and_keeps_the_last_good_state(tmp_path, capsys):
    out = tmp_path / "blowup"
    code = main(["run", "sod", "--n", "90", "--set", "fixed_dt=0.02", "--out", str(out),
                 "--quiet"])
    assert code == 3
    err = capsys.readouterr().err
    assert ("non-finite value at step" in err or "negative internal energy at step" in err)
    assert "particle" in err
    assert err.count("\n") == 1
    with h5py.File(out / "last_good.h5") as f:
        assert np.all(np.isfinite(f["density"][...]))
        assert f.attrs["step"] >= 0


def test_viscosity_can_be_switched_off_from_the_command_line(tmp_path):
    out = tmp_path / "inviscid"
    assert main(["run", "uniform", "--set", "dim=1", "--n", "32", "--t-end", "0.01",
                 "--set", "viscosity=none", "--out", str(out), "--quiet"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["physics"]["viscosity"] is None


def _cli(args, env, timeout=300):
    return subprocess.run([sys.executable, "-m", "jaxsph.cli", *args], env=env,
                          capture_output=True, text=True, timeout=timeout)


def test_the_command_keeps_compiled_programs_in_the_user_cache(tmp_path):
    """On by default under $XDG_CACHE_HOME/jaxsph: JAX's cache in xla/ (a second run adds
    no entry; the run's own programs are not written there, see test_programs), the
    run's programs kept whole in programs/, which a second run loads all of, printing none
    of the CPU loader's warnings and ending in the same state; --no-compile-cache keeps
    nothing, and errors still reach stderr."""
    env = {**os.environ, "XDG_CACHE_HOME": str(tmp_path / "xdg")}
    env.pop("JAXSPH_COMPILE_CACHE", None)
    env.pop("JAXSPH_CACHE", None)
    run = ["run", "sod", "--n", "120", "--t-end", "0.02", "--quiet"]
    first = _cli(run + ["--out", str(tmp_path / "a")], env)
    assert first.returncode == 0, first.stderr
    cache = tmp_path / "xdg" / "jaxsph" / "xla"
    assert cache.is_dir()
    kept = sorted(p.name for p in cache.iterdir())
    second = _cli(run + ["--out", str(tmp_path / "b")], env)
    assert second.returncode == 0, second.stderr
    assert sorted(p.name for p in cache.iterdir()) == kept
    # the run's own programs are kept whole beside it, and the second run loads them all
    kept_whole = sorted(p.name for p in (cache.parent / "programs").iterdir())
    assert [name.split("-")[0] for name in kept_whole] == ["chunk"]
    summary = json.loads((tmp_path / "b" / "summary.json").read_text())
    assert summary["programs"] == {"loaded": len(kept_whole), "compiled": 0}
    assert sorted(p.name for p in (cache.parent / "programs").iterdir()) == kept_whole
    assert "cpu_aot_loader" not in second.stderr and "machine feature" not in second.stderr
    _same_final(tmp_path / "a", tmp_path / "b")
    env_off = {**env, "XDG_CACHE_HOME": str(tmp_path / "off")}
    off = _cli(run + ["--out", str(tmp_path / "c"), "--no-compile-cache"], env_off)
    assert off.returncode == 0, off.stderr
    assert not (tmp_path / "off" / "jaxsph" / "xla").exists()
    assert not (tmp_path / "off" / "jaxsph" / "programs").exists()
    bad = _cli(["run", "sod", "--set", "p_right=-0.1", "--out", str(tmp_path / "d")], env)
    assert bad.returncode == 2
    assert bad.stderr.strip() == "jaxsph: error: p_right must be >= 0, got -0.1"


def _same_final(a_dir, b_dir):
    with h5py.File(a_dir / "final.h5") as a, h5py.File(b_dir / "final.h5") as b:
        for k in ("position", "velocity", "internal_energy"):
            np.testing.assert_array_equal(a[k][:], b[k][:])


@pytest.mark.slow
def test_programs_deleted_from_programs_dir_are_compiled_once_again(tmp_path):
    """Without programs/ (deleted, pruned) but with JAX's cache warm: JAX's cache holds
    none of the run's own programs (they are not written there), so each is compiled once
    to be kept, and the next run loads those and ends in the same state. (Where JAX's cache
    serves one all the same, see test_programs.)"""
    env = {**os.environ, "XDG_CACHE_HOME": str(tmp_path / "xdg")}
    env.pop("JAXSPH_COMPILE_CACHE", None)
    env.pop("JAXSPH_CACHE", None)
    run = ["run", "sod", "--n", "120", "--t-end", "0.02", "--quiet"]
    assert _cli(run + ["--out", str(tmp_path / "a")], env).returncode == 0
    programs = tmp_path / "xdg" / "jaxsph" / "programs"
    made = len(list(programs.iterdir()))
    shutil.rmtree(programs)
    again = _cli(run + ["--out", str(tmp_path / "b")], env)
    assert again.returncode == 0, again.stderr
    summary = json.loads((tmp_path / "b" / "summary.json").read_text())
    assert summary["programs"] == {"loaded": 0, "compiled": made}
    last = _cli(run + ["--out", str(tmp_path / "c")], env)
    assert last.returncode == 0, last.stderr
    summary = json.loads((tmp_path / "c" / "summary.json").read_text())
    assert summary["programs"] == {"loaded": made, "compiled": 0}
    _same_final(tmp_path / "a", tmp_path / "b")
    _same_final(tmp_path / "a", tmp_path / "c")


def test_the_compile_cache_switch():
    from types import SimpleNamespace

    from jaxsph.cli import compile_cache_on

    on, off = SimpleNamespace(no_compile_cache=False), SimpleNamespace(no_compile_cache=True)
    old = os.environ.pop("JAXSPH_COMPILE_CACHE", None)
    try:
        assert compile_cache_on(on) and not compile_cache_on(off)
        for value, want in (("0", False), ("off", False), ("1", True), ("yes", True)):
            os.environ["JAXSPH_COMPILE_CACHE"] = value
            assert compile_cache_on(on) is want
    finally:
        os.environ["JAXSPH_COMPILE_CACHE"] = old if old is not None else "0"


def test_a_fatal_error_of_xla_reaches_standard_error(tmp_path):
    """The loader-line filter is a process of its own: the last line of a process that
    aborts (XLA's fatal error for an unknown flag) still reaches standard error. (That the
    loader's own lines are dropped is asked by the cache test above.)"""
    env = {**os.environ, "XDG_CACHE_HOME": str(tmp_path / "xdg"),
           "XLA_FLAGS": "--xla_no_such_flag=1"}
    env.pop("JAXSPH_COMPILE_CACHE", None)
    bad = _cli(["run", "sod", "--n", "120", "--t-end", "0.01", "--quiet",
                "--out", str(tmp_path / "a")], env, timeout=120)
    assert bad.returncode != 0
    assert "Unknown flag in XLA_FLAGS: --xla_no_such_flag=1" in bad.stderr
    assert not (tmp_path / "a" / "summary.json").exists()
