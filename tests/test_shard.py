"""A run split over four host devices (``jaxsph.shard``) against the same run on one.

The comparison runs in a child process: the device count is fixed when jax starts, and
this process has started it with one device.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

import jaxsph
from jaxsph.shard import cell_order, check_mesh, particle_mesh

CHILD = textwrap.dedent("""
    import json, os, sys
    import jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np
    import jaxsph
    from jaxsph.shard import order_by_cell, particle_mesh

    cases = {  # built lazily: only those asked for run
        # a 3-D periodic box whose noisy velocities rebuild the list during the run, in
        # row chunks on one device (the sharded run takes its rows at once)
        "lattice3d": (lambda: jaxsph.make_scene("uniform", dim=3, n=8, velocity_noise=0.3,
                                                row_chunk=100), 0.05),
        # a 2-D Sedov blast: h over a wide range, large rows, the compacted block
        "sedov2d": (lambda: jaxsph.make_scene("sedov", n=32), 0.01),
        # a 1-D blast between reflecting walls: the walls' ghost rows
        "blast1d": (lambda: jaxsph.make_scene("blast_wave"), 0.004),
    }
    mesh = particle_mesh(4)
    out = {}
    for name in sys.argv[1:]:
        make, t_end = cases[name]
        scene = make()
        p = order_by_cell(scene.particles, scene.physics)
        one = jaxsph.run_particles(p, scene.params, scene.physics, t_end, chunk_steps=20)
        four = jaxsph.run_particles(p, scene.params, scene.physics, t_end, chunk_steps=20,
                                    mesh=mesh)
        a, b = one.final.particles, four.final.particles
        out[name] = {
            "steps": [int(one.final.step), int(four.final.step)],
            "builds": [one.stats.list_builds, four.stats.list_builds],
            "devices": len(four.final.particles.position.sharding.device_set),
            "frames": [len(one.frames), len(four.frames)],
            "row_chunk": [one.physics.row_chunk, four.physics.row_chunk],
            "diff": {k: float(np.max(np.abs(np.asarray(getattr(a, k))
                                            - np.asarray(getattr(b, k)))))
                     for k in ("position", "velocity", "internal_energy",
                               "smoothing_length")},
            "scale": {k: float(np.max(np.abs(np.asarray(getattr(a, k)))))
                      for k in ("position", "velocity", "internal_energy",
                                "smoothing_length")},
        }
    uneven = jaxsph.make_scene("uniform", dim=3, n=7)
    try:
        jaxsph.run_particles(uneven.particles, uneven.params, uneven.physics, 0.01,
                             mesh=mesh)
        out["uneven"] = "ran"
    except ValueError as err:
        out["uneven"] = str(err)
    print("RESULT " + json.dumps(out))
""")


def four_devices(*cases):
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4",
               JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-c", CHILD, *cases], capture_output=True,
                          text=True, env=env, timeout=1200)
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = [s for s in proc.stdout.splitlines() if s.startswith("RESULT ")][-1]
    return json.loads(line[len("RESULT "):])


@pytest.fixture(scope="module")
def sharded():
    return four_devices("lattice3d")


def check_equal(r, case):
    assert r["devices"] == 4  # the particles really were split
    assert r["steps"][0] == r["steps"][1] and r["steps"][0] > 5
    assert r["builds"][0] == r["builds"][1] and r["frames"][0] == r["frames"][1]
    for k, d in r["diff"].items():
        # each row sums over its own slots in the same order on either layout; only the
        # sums over all particles may differ, at round-off (and the lattice's rows, summed
        # in chunks on one device, agree with the rows at once to 1e-13)
        assert d <= 1e-12 * r["scale"][k], (case, k, d)


def test_a_run_on_four_devices_equals_the_run_on_one(sharded):
    check_equal(sharded["lattice3d"], "lattice3d")


@pytest.mark.slow
def test_blasts_on_four_devices_equal_the_runs_on_one():
    """The 2-D Sedov blast and the 1-D blast between walls (in the slow set: together with
    the lattice they took the default run's test_shard to 54 s)."""
    r = four_devices("sedov2d", "blast1d")
    for case in ("sedov2d", "blast1d"):
        check_equal(r[case], case)


def test_a_sharded_run_takes_its_rows_at_once(sharded):
    assert sharded["lattice3d"]["row_chunk"] == [100, 0]


def test_the_lattice_run_rebuilds_its_list(sharded):
    assert sharded["lattice3d"]["builds"][0] >= 2


def test_particles_that_do_not_split_evenly_are_refused(sharded):
    assert "do not split evenly" in sharded["uneven"]
    assert "343" in sharded["uneven"]


def test_a_mesh_larger_than_the_devices_is_refused():
    with pytest.raises(ValueError, match="devices asked for"):
        particle_mesh(1000)
    with pytest.raises(ValueError, match="one-axis"):
        check_mesh("four", 8)


def test_cell_order_groups_particles_by_cell():
    scene = jaxsph.make_scene("uniform", dim=2, n=8)
    rng = np.random.default_rng(0)
    perm0 = rng.permutation(scene.particles.n)
    pos = np.asarray(scene.particles.position)[perm0]
    cell = 0.25  # a 4 x 4 grid over the unit box
    perm = cell_order(scene.physics, pos, cell)
    assert sorted(perm) == list(range(scene.particles.n))
    c = np.floor(pos[perm] / cell).astype(int)
    key = c[:, 1] * 4 + c[:, 0]  # the last axis slowest
    assert np.all(np.diff(key) >= 0)
