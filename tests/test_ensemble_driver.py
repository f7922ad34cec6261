"""The ensemble's host driver, sampling, files, command line, devices and processes."""

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

import jaxsph
from jaxsph.batch import run_batch
from jaxsph.cli import main
from jaxsph.driver import run
from jaxsph.neighbors import NeighborSettings
from jaxsph.sampling import parse_vary, sample_members
from jaxsph.scenes.base import make_scene

ROOT = Path(__file__).resolve().parents[1]
FIELDS = ("position", "velocity", "internal_energy", "smoothing_length")


def _close(a, b, what):
    a, b = np.asarray(a), np.asarray(b)
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-12 * max(1.0, np.abs(b).max()),
                               err_msg=what)


@pytest.mark.slow
def test_batch_recovers_for_all_and_reports_a_failed_member():
    """Lists sized with no headroom overflow as the shocks form: the batch re-allocates
    and re-runs the chunk for every member, and each finished member equals its own run
    (the single driver, which recovers alone) to 1e-12. Member 2 (p_left = 1e4 at a fixed
    step far past its Courant limit) fails for good; it is reported by index and cause at
    its last good state, and the others finish."""
    p_left = (1.0, 2.0, 1e4, 0.5)
    alphas = (1.0, 0.5, 1.0, 1.5)
    scenes = [make_scene("sod", n=200, p_left=p, alpha=a)
              for p, a in zip(p_left, alphas, strict=True)]
    physics = scenes[0].physics
    tight = NeighborSettings(capacity_multiplier=1.0, skin=0.1)  # 1-D: 0.3 by default
    kw = dict(fixed_dt=2e-4, chunk_steps=50, neighbor=tight)
    res = run_batch([s.particles for s in scenes], [s.params for s in scenes], physics, 0.05,
                    save_times=[0.02], **kw)
    assert res.stats.reallocations >= 1 and res.stats.retried_chunks >= 1
    assert set(res.failures) == {2}
    fail = res.failures[2]
    assert fail.cause == "negative_energy" and fail.step == 1 and "member 2" in fail.message
    assert np.all(np.isfinite(np.asarray(res.final.particles.internal_energy[2])))
    assert int(res.final.step[2]) == 0
    for i in (0, 1, 3):
        one = run(scenes[i].particles, scenes[i].params, physics, 0.05, **kw)
        assert one.stats.reallocations >= 1
        assert float(res.final.time[i]) == pytest.approx(0.05, abs=1e-15)
        for field in FIELDS:
            _close(getattr(res.final.particles, field)[i],
                   getattr(one.final.particles, field), f"member {i} {field}")
        # start, the save time, the end; the end frame's density is at the state itself
        assert [f["time"] for f in res.frames[i]] == pytest.approx([0.0, 0.02, 0.05])
        _close(res.frames[i][-1]["density"], one.frames[-1]["density"], f"member {i} rho")
    assert len(res.frames[2]) == 1  # only its last good (initial) state


def test_sampling_grid_uniform_and_lhs():
    vary = [parse_vary("alpha=0.2:2"), parse_vary("beta=1,4")]
    grid = sample_members(vary, 6, "grid")
    assert [(round(m["alpha"], 12), m["beta"]) for m in grid] == [
        (0.2, 1.0), (0.2, 4.0), (1.1, 1.0), (1.1, 4.0), (2.0, 1.0), (2.0, 4.0)]
    assert len(sample_members([parse_vary("alpha=0:1:3"), parse_vary("beta=0:1:4")], None)) == 12
    ranges = [parse_vary("alpha=0.2:2"), parse_vary("p_left=0.5:1.5")]
    for kind in ("uniform", "lhs"):
        a = sample_members(ranges, 50, kind, seed=3)
        assert a == sample_members(ranges, 50, kind, seed=3)
        assert a != sample_members(ranges, 50, kind, seed=4)
        x = np.array([[m["alpha"], m["p_left"]] for m in a])
        assert np.all(x[:, 0] >= 0.2) and np.all(x[:, 0] <= 2) and np.all(x[:, 1] >= 0.5)
    lhs = np.array([[m["alpha"], m["p_left"]] for m in sample_members(ranges, 50, "lhs", 3)])
    for k, (lo, hi) in enumerate(((0.2, 2.0), (0.5, 1.5))):  # one member per stratum
        strata = np.floor((lhs[:, k] - lo) / (hi - lo) * 50).astype(int)
        assert sorted(strata.tolist()) == list(range(50))
    with pytest.raises(ValueError, match="cannot be spread evenly"):
        sample_members(ranges, 7, "grid")
    with pytest.raises(ValueError, match="give 6 members, but members = 5"):
        sample_members(vary[1:] + [parse_vary("alpha=0:1:3")], 5, "grid")
    with pytest.raises(ValueError, match="LO < HI"):
        parse_vary("alpha=2:1")
    with pytest.raises(ValueError, match="not a number"):
        parse_vary("alpha=a:b")
    with pytest.raises(ValueError, match="needs ranges"):
        sample_members(vary, 4, "lhs")


@pytest.mark.slow
def test_ensemble_api_files_and_single_run_figures(tmp_path):
    """``jaxsph.ensemble``: each member's L1 and conservation equal those of
    ``jaxsph.run`` with its values, and final.h5 holds the members' states on a member
    axis."""
    res = jaxsph.ensemble("sod", vary=["alpha=0.5:1.5:2", "p_left=1,0.8"], n=100,
                          t_end=0.05, out=tmp_path)
    assert [v for v in res.values] == [{"alpha": 0.5, "p_left": 1.0},
                                      {"alpha": 0.5, "p_left": 0.8},
                                      {"alpha": 1.5, "p_left": 1.0},
                                      {"alpha": 1.5, "p_left": 0.8}]
    summary = json.loads((tmp_path / "ensemble.json").read_text())
    assert summary["members"] == 4 and summary["ok"] == 4 and summary["failed"] == []
    one = jaxsph.run("sod", n=100, t_end=0.05, alpha=1.5, p_left=0.8)
    mine = json.loads((tmp_path / "members" / "00003.json").read_text())
    for k in ("rho", "v", "P", "e"):
        assert mine["l1"][k] == pytest.approx(one.summary["l1"][k], rel=1e-9)
    assert mine["conservation"]["energy"]["relative_change"] == pytest.approx(
        one.summary["conservation"]["energy"]["relative_change"], rel=1e-6, abs=1e-14)
    with h5py.File(tmp_path / "final.h5") as f:
        assert f["position"].shape == (4, 200, 1) and f.attrs["members"] == 4
        np.testing.assert_allclose(f["position"][3], one.frames[-1]["position"], atol=1e-12)
        np.testing.assert_allclose(f["density"][3], one.frames[-1]["density"], atol=1e-11)
        assert list(f["members/alpha"][...]) == [0.5, 0.5, 1.5, 1.5]
        assert list(f["members/ok"][...]) == [True] * 4
    l1 = [s["l1"]["rho"] for s in res.summaries]
    assert summary["l1"]["rho"]["min"] == pytest.approx(min(l1))


@pytest.mark.slow
def test_perturbed_members_differ_by_seed():
    """Each member's initial positions move by at most ``perturb`` spacings of its own
    particle, differently for each member, and the same again for the same seed."""
    a = jaxsph.ensemble("sod", members=2, perturb=0.2, seed=5, n=100, t_end=0.002)
    b = jaxsph.ensemble("sod", members=2, perturb=0.2, seed=5, n=100, t_end=0.002)
    base = make_scene("sod", n=100)
    x = np.asarray(base.particles.position[:, 0]) + base.origin[0]
    spacing = np.asarray(base.particles.smoothing_length) / base.physics.eta_h
    moved = []
    for frames in a.frames:
        d = np.asarray(frames[0]["position"][:, 0]) - x
        d = (d + 1.0) % 2.0 - 1.0  # the mirrored tube is periodic over 2
        assert np.all(np.abs(d) <= 0.2 * spacing * (1 + 1e-9))
        assert np.max(np.abs(d) / spacing) > 0.15
        moved.append(d)
    assert np.max(np.abs(moved[0] - moved[1])) > 0.05 * spacing.min()
    np.testing.assert_array_equal(a.frames[1][0]["position"], b.frames[1][0]["position"])


def test_ensemble_cli_and_its_errors(tmp_path, capsys):
    rc = main(["ensemble", "sod", "--members", "2", "--vary", "alpha=0.5:1", "--n", "100",
               "--t-end", "0.02", "--out", str(tmp_path), "--quiet"])
    out = capsys.readouterr().out
    assert rc == 0 and "2 members of 200 particles" in out and "2 finished" in out
    assert (tmp_path / "ensemble.json").exists() and (tmp_path / "final.h5").exists()
    n100 = ["--n", "100"]
    bad = [(n100 + ["--vary", "kernel=1:2"], "physics option changes the compiled program"),
           (n100 + ["--vary", "speed=1:2"], "not a parameter of scene 'sod'"),
           (n100 + ["--vary", "alpha=1:2", "--members", "0"], "members must be >= 1"),
           (["--vary", "n=100,120"], "must share the particle count"),
           (n100 + ["--vary", "alpha=1:2", "--set", "alpha=1"], "both varied and set"),
           (n100 + ["--perturb", "0.7"], "perturb must be in")]
    for extra, message in bad:
        rc = main(["ensemble", "sod", "--members", "2", "--quiet",
                   "--out", str(tmp_path / "x")] + extra)
        err = capsys.readouterr().err
        assert rc == 2 and message in err, (extra, err)
        assert len(err.strip().splitlines()) == 1


SHARDED = """
import os, sys, json
os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=4"
import jax, numpy as np, jaxsph
from jaxsph.batch import run_batch
from jaxsph.scenes.base import make_scene
assert len(jax.devices()) == 4
sc = [make_scene("sod", n=100, p_left=p) for p in (1.0, 2.0, 1e4, 0.5, 0.8, 1.2)]
kw = dict(fixed_dt=2e-4, chunk_steps=50)
args = ([s.particles for s in sc], [s.params for s in sc], sc[0].physics, 0.03)
one = run_batch(*args, devices=jax.devices()[:1], **kw)
four = run_batch(*args, **kw)
shards = len(four.final.particles.position.sharding.device_set)
diff = {f: float(np.max(np.abs(np.asarray(getattr(one.final.particles, f))
                              - np.asarray(getattr(four.final.particles, f)))))
        for f in ("position", "velocity", "internal_energy", "smoothing_length")}
print(json.dumps({"diff": diff, "failed": sorted(four.failures), "one_failed":
                  sorted(one.failures), "steps": np.asarray(four.final.step).tolist(),
                  "devices": shards}))
"""


@pytest.mark.slow
def test_member_axis_sharded_over_four_host_devices():
    """Six members over 4 forced host devices (padded to 8): the same states as on one
    device, the same failed member."""
    out = subprocess.run([sys.executable, "-c", SHARDED], capture_output=True, text=True,
                         timeout=600, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-3000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["failed"] == [2] and got["one_failed"] == [2]
    assert all(d <= 1e-12 for d in got["diff"].values()), got
    assert min(got["steps"][:2]) >= 150


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_processes_make_the_ensemble_of_one(tmp_path):
    """``jaxsph ensemble --coordinator ... --num-processes 2 --process-id K`` on localhost
    (jax.distributed, CPU collectives): process 0 writes the ensemble both computed, equal
    to the one a single process computes."""
    common = ["-m", "jaxsph.cli", "ensemble", "sod", "--vary", "alpha=0.4:2:5", "--n", "100",
              "--t-end", "0.02", "--quiet"]
    port = _free_port()
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    procs = [subprocess.Popen([sys.executable] + common + [
        "--out", str(tmp_path / "two"), "--coordinator", f"127.0.0.1:{port}",
        "--num-processes", "2", "--process-id", str(k)], cwd=ROOT, env=env,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for k in range(2)]
    outs = [p.communicate(timeout=600) for p in procs]
    for p, (_, e) in zip(procs, outs, strict=True):
        assert p.returncode == 0, e[-3000:]
    assert "2 process(es)" in outs[0][0]
    single = subprocess.run([sys.executable] + common + ["--out", str(tmp_path / "one")],
                            cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert single.returncode == 0, single.stderr[-3000:]
    two = json.loads((tmp_path / "two" / "ensemble.json").read_text())
    one = json.loads((tmp_path / "one" / "ensemble.json").read_text())
    assert two["processes"] == 2 and one["processes"] == 1 and two["members"] == 5
    for a, b in zip(two["member_summaries"], one["member_summaries"], strict=True):
        assert a["values"] == b["values"]
        for k in ("rho", "v", "P", "e"):
            assert a["l1"][k] == pytest.approx(b["l1"][k], rel=1e-10)
    with h5py.File(tmp_path / "two" / "final.h5") as f2, \
            h5py.File(tmp_path / "one" / "final.h5") as f1:
        for name in ("position", "velocity", "density", "internal_energy"):
            np.testing.assert_allclose(f2[name][...], f1[name][...], rtol=0, atol=1e-12)
