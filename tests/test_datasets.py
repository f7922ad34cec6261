"""LagrangeBench datasets: layout, metadata and statistics, and resuming after kill -9."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

import jaxsph
from jaxsph.cli import main

ROOT = Path(__file__).resolve().parents[1]
ARGS = dict(members=4, train=2, valid=1, test=1, frames=12, t_end=0.06, n=16, batch=2)


def _lb_stats(trajs, box):
    """LagrangeBench's statistics written out plainly: per-frame displacements (periodic
    minimum image) and their changes, per-trajectory means, then the mean of those and the
    root of the mean of the per-trajectory mean squared deviations."""
    vel_means, acc_means, vels, accs = [], [], [], []
    for pos in trajs:
        pos = pos.astype(np.float32)
        v = np.empty((pos.shape[0] - 1,) + pos.shape[1:], np.float32)
        for t in range(pos.shape[0] - 1):
            d = pos[t + 1] - pos[t]
            for k, L in enumerate(box):
                d[:, k] -= np.float32(L) * np.round(d[:, k] / np.float32(L))
            v[t] = d
        a = v[1:] - v[:-1]
        vels.append(v.reshape(-1, v.shape[-1]))
        accs.append(a.reshape(-1, a.shape[-1]))
        vel_means.append(vels[-1].mean(axis=0))
        acc_means.append(accs[-1].mean(axis=0))
    out = {}
    for name, series, means in (("vel", vels, vel_means), ("acc", accs, acc_means)):
        mean = np.mean(means, axis=0)
        std = np.sqrt(np.mean([np.mean((s - mean) ** 2, axis=0) for s in series], axis=0))
        out[f"{name}_mean"], out[f"{name}_std"] = mean, std
    return out


@pytest.fixture(scope="module")
def kh_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("kh")
    meta = jaxsph.dataset("kelvin_helmholtz", out=out, **ARGS)
    return out, meta


def test_layout_metadata_and_statistics(kh_dataset):
    out, meta = kh_dataset
    scene = jaxsph.make_scene("kelvin_helmholtz", n=16)
    n = scene.particles.position.shape[0]
    box = scene.physics.box
    sizes = {"train": 2, "valid": 1, "test": 1}
    for split, count in sizes.items():
        with h5py.File(out / f"{split}.h5") as f:
            assert sorted(f.keys()) == [f"{j:05d}" for j in range(count)]
            for key in f:
                g = f[key]
                assert g["position"].shape == (12, n, 2) and g["position"].dtype == np.float32
                assert g["particle_type"].shape == (n,) and np.all(g["particle_type"][...] == 0)
                p = g["position"][...]
                assert np.all(p >= 0) and np.all(p[..., 0] < box[0]) and np.all(p[..., 1] < box[1])
                for extra in ("velocity", "density", "pressure", "internal_energy",
                              "smoothing_length", "mass", "time"):
                    assert extra in g
                np.testing.assert_allclose(g["time"][...], np.arange(12) * 0.06 / 11,
                                           rtol=0, atol=1e-15)
                assert np.all(np.isfinite(g["density"][...]))
    assert not (out / ".parts").exists()
    on_disk = json.loads((out / "metadata.json").read_text())
    assert on_disk["dim"] == 2 and on_disk["bounds"] == [[0.0, box[0]], [0.0, box[1]]]
    assert on_disk["periodic_boundary_conditions"] == [True, True, True]
    assert on_disk["num_particles_max"] == n
    assert on_disk["sequence_length_train"] == 11 and on_disk["sequence_length_test"] == 11
    assert on_disk["num_trajs_train"] == 2 and on_disk["num_trajs_test"] == 1
    assert on_disk["dt"] * on_disk["write_every"] == pytest.approx(0.06 / 11, rel=1e-12)
    assert on_disk["write_every"] >= 1
    dx = np.sqrt(box[0] * box[1] / n)
    assert on_disk["dx"] == pytest.approx(dx, rel=1e-12)
    assert on_disk["default_connectivity_radius"] == pytest.approx(1.45 * dx, rel=0.01)
    with h5py.File(out / "train.h5") as f:
        trajs = [f[k]["position"][...] for k in sorted(f)]
    want = _lb_stats(trajs, box)
    for key, value in want.items():
        np.testing.assert_allclose(on_disk[key], value, rtol=1e-5, atol=1e-12, err_msg=key)
    assert np.all(np.asarray(on_disk["vel_std"]) > 0)
    # Members differ (seed + i jitters each one differently).
    assert np.max(np.abs(trajs[0][0] - trajs[1][0])) > 1e-4


@pytest.mark.slow
def test_resume_after_kill_is_identical(kh_dataset, tmp_path):
    """Killed with SIGKILL once the first batch's trajectories are on disk, the same
    command resumes and ends with files equal, dataset by dataset, to the uninterrupted
    run's."""
    ref, _ = kh_dataset
    out = tmp_path / "resumed"
    cmd = [sys.executable, "-m", "jaxsph.cli", "dataset", "kelvin_helmholtz", "--out", str(out),
           "--members", "4", "--train", "2", "--valid", "1", "--test", "1", "--frames", "12",
           "--t-end", "0.06", "--n", "16", "--batch", "2", "--quiet"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    parts = out / ".parts"
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None:
        if parts.exists() and len(list(parts.glob("*.h5"))) >= 2:
            break
        time.sleep(0.05)
    assert proc.poll() is None, "the run finished before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (out / "train.h5").exists()
    kept = sorted(p.name for p in parts.glob("*.h5"))
    assert 2 <= len(kept) < 4, kept
    again = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr[-2000:]
    for split in ("train", "valid", "test"):
        with h5py.File(ref / f"{split}.h5") as a, h5py.File(out / f"{split}.h5") as b:
            assert sorted(a) == sorted(b)
            for key in a:
                for name in a[key]:
                    np.testing.assert_array_equal(a[key][name][...], b[key][name][...],
                                                  err_msg=f"{split} {key} {name}")
    ma = json.loads((ref / "metadata.json").read_text())
    mb = json.loads((out / "metadata.json").read_text())
    assert ma == mb


def test_dataset_errors(tmp_path, capsys):
    cases = [(["sod", "--members", "4"], "2-D or 3-D"),
             (["kelvin_helmholtz", "--members", "4", "--perturb", "0"], "would be identical"),
             (["kelvin_helmholtz", "--members", "4", "--train", "3", "--valid", "1",
               "--test", "1"], "add up to the 4 members"),
             (["kelvin_helmholtz", "--members", "4", "--frames", "2"], "frames must be")]
    for args, message in cases:
        rc = main(["dataset"] + args + ["--out", str(tmp_path / "d"), "--quiet"])
        err = capsys.readouterr().err
        assert rc == 2 and message in err, (args, err)
    # A directory made with other settings is refused, not mixed.
    out = tmp_path / "other"
    jaxsph.dataset("kelvin_helmholtz", out=out, members=3, frames=3, t_end=0.01, n=16)
    with pytest.raises(ValueError, match="other settings"):
        jaxsph.dataset("kelvin_helmholtz", out=out, members=3, frames=3, t_end=0.01, n=16,
                       seed=1)
