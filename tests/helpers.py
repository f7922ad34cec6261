"""Small shared helpers for the tests (no expected values live here)."""

import numpy as np

import jaxsph


def sod_l1(n, **kw):
    """L1(rho) of a Sod run against the exact solution, mean over particles in [-0.45, 0.45]."""
    res = jaxsph.run("sod", n=n, **kw)
    f = res.frames[-1]
    x = f["position"][:, 0]
    ref = res.scene.reference(f["position"], f["time"])
    sel = (x >= -0.45) & (x <= 0.45)
    return float(np.mean(np.abs(f["density"][sel] - ref["rho"][sel]))), res


def total_energy(frame):
    m, v, e = frame["mass"], frame["velocity"], frame["internal_energy"]
    return float(np.sum(m * (0.5 * np.sum(v * v, axis=1) + e)))


def total_momentum(frame):
    return (frame["mass"][:, None] * frame["velocity"]).sum(axis=0)


def sod_switch_alpha(tmp_path, switch: str):
    """A Sod run (n = 360) with a per-particle alpha switch, its files in ``tmp_path``:
    ``(result, x, alpha)`` of the last frame, after checking that ``final.h5`` holds the
    frame's alpha."""
    import h5py

    res = jaxsph.run("sod", n=360, viscosity_switch=switch, out=tmp_path)
    f = res.frames[-1]
    with h5py.File(tmp_path / "final.h5") as h5:
        np.testing.assert_array_equal(h5["alpha"][:], f["alpha"])
    return res, np.asarray(f["position"])[:, 0], np.asarray(f["alpha"])


def open_lattice(n: int = 24):
    """A square lattice of n^2 particles in the open unit square (dx = 1/n, m = dx^2,
    h = 1.2 dx, e = 1.5) and the mask of those at least 3 dx from its edges:
    ``(pos, inner, m, h, e)``."""
    dx = 1.0 / n
    ax = (np.arange(n) + 0.5) * dx
    pos = np.stack(np.meshgrid(ax, ax, indexing="ij"), -1).reshape(-1, 2)
    inner = np.all(np.abs(pos - 0.5) < 0.5 - 3.0 * dx, axis=1)
    m, h, e = np.full(len(pos), dx * dx), np.full(len(pos), 1.2 * dx), np.full(len(pos), 1.5)
    return pos, inner, m, h, e


def converging_flow(n: int = 16, **physics_options):
    """A 2-D periodic lattice whose x-velocity converges on x = 0: neighbours pile up, and a
    viscosity switch sees compression from the first evaluation. ``(particles, physics)``."""
    import jax.numpy as jnp

    dx = 1.0 / n
    ax = (np.arange(n) + 0.5) * dx
    pos = np.stack(np.meshgrid(ax, ax, indexing="ij"), -1).reshape(-1, 2)
    v = np.zeros_like(pos)
    v[:, 0] = -0.6 * np.sin(2 * np.pi * pos[:, 0])
    count = pos.shape[0]
    physics = jaxsph.Physics(dim=2, box=(1.0, 1.0), **physics_options)
    p = jaxsph.Particles(jnp.asarray(pos), jnp.asarray(v), jnp.full(count, 1.5),
                         jnp.full(count, dx * dx), jnp.full(count, 1.2 * dx))
    return p, physics
