"""Frames streamed to frames.h5 at fixed times, and their VTU/PVD export for ParaView."""

import xml.etree.ElementTree as ET

import h5py
import meshio
import numpy as np
import pytest

import jaxsph
from jaxsph.cli import main


@pytest.fixture(scope="module")
def streamed(tmp_path_factory):
    out = tmp_path_factory.mktemp("stream")
    res = jaxsph.run("sod", n=100, t_end=0.05, out=out, save_every=0.01)
    return out, res


def test_frames_stream_at_fixed_times(streamed):
    out, res = streamed
    with h5py.File(out / "frames.h5") as f:
        times = f["time"][...]
        np.testing.assert_allclose(times, [0, 0.01, 0.02, 0.03, 0.04, 0.05], rtol=0,
                                   atol=1e-15)
        assert f["position"].shape == (6, 200, 1) and f["density"].shape == (6, 200)
        last = {k: f[k][-1] for k in ("position", "density", "velocity")}
        first_rho = f["density"][0]
    assert len(res.frames) == 2  # only the first and last stay in memory
    np.testing.assert_allclose(last["position"], res.frames[-1]["position"], atol=1e-14)
    np.testing.assert_allclose(last["density"], res.frames[-1]["density"], atol=1e-14)
    np.testing.assert_allclose(first_rho, res.frames[0]["density"], atol=1e-14)
    assert res.summary["frames_h5"]["frames"] == 6
    # The same run without streaming: same final state (landing on the save times costs
    # nothing with the step snapped to them) and same conservation over the frames.
    plain = jaxsph.run("sod", n=100, t_end=0.05, save_every=0.01)
    assert len(plain.frames) == 6
    np.testing.assert_allclose(plain.frames[-1]["density"], last["density"], atol=1e-13)
    c1, c2 = res.summary["conservation"], plain.summary["conservation"]
    assert c1["energy"]["max_relative_change"] == pytest.approx(
        c2["energy"]["max_relative_change"], rel=1e-9, abs=1e-15)


def test_export_vtu_reads_back_with_meshio(streamed, capsys):
    out, _ = streamed
    assert main(["export", str(out), "--vtu"]) == 0
    tree = ET.parse(out / "frames.pvd")
    sets = tree.getroot().find("Collection").findall("DataSet")
    assert [float(d.get("timestep")) for d in sets] == pytest.approx([0, .01, .02, .03, .04,
                                                                      .05])
    with h5py.File(out / "frames.h5") as f:
        for k, d in enumerate(sets):
            mesh = meshio.read(out / d.get("file"))
            assert mesh.points.shape == (200, 3) and np.all(mesh.points[:, 1:] == 0)
            np.testing.assert_allclose(mesh.points[:, 0], f["position"][k][:, 0], atol=1e-12)
            np.testing.assert_allclose(mesh.point_data["density"], f["density"][k], atol=1e-12)
            assert mesh.point_data["velocity"].shape == (200, 3)
    assert main(["export", str(out / "nothing"), "--vtu"]) == 2
    assert "neither frames.h5 nor final.h5" in capsys.readouterr().err
