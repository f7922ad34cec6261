"""A uniform periodic medium at rest on a regular lattice (1, 2 or 3 D).

``n`` particles per side on the lattice ``(i + 1/2) dx`` in the unit box, equal masses
``rho dx^dim``, uniform ``e = p / ((gamma - 1) rho)`` and U = 0 (SPEC.md section 9: it must
stay at rest to round-off). ``velocity_noise`` > 0 adds random velocities (a fraction of
the sound speed, fixed ``seed``), which the benchmarks use to exercise rebuilds.
"""

from __future__ import annotations

import numpy as np

from .._host import device_array
from ..state import Params, Particles, Physics
from .base import Scene, SceneSpec, lattice_density_factor, register


def build_uniform(dim: int = 3, n: int = 16, rho: float = 1.0, p: float = 1.0,
                  gamma: float = 5.0 / 3.0, t_end: float = 0.05, velocity_noise: float = 0.0,
                  seed: int = 0, physics_options: dict | None = None) -> Scene:
    """Uniform lattice at rest; see the module docstring.

    Masses are divided by :func:`lattice_density_factor`, so that the SPH density of the
    lattice is exactly ``rho``.
    """
    if dim not in (1, 2, 3):
        raise ValueError(f"dim must be 1, 2 or 3, got {dim}")
    if n < 4:
        raise ValueError(f"n must be >= 4 particles per side, got {n}")
    for name, value in (("rho", rho), ("p", p), ("t_end", t_end)):
        if not np.isfinite(value) or value <= 0:
            raise ValueError(f"{name} must be > 0 and finite, got {value}")
    if not np.isfinite(gamma) or gamma <= 1:
        raise ValueError(f"gamma must be > 1, got {gamma}")
    if not np.isfinite(velocity_noise) or velocity_noise < 0:
        raise ValueError(f"velocity_noise must be >= 0, got {velocity_noise}")
    dx = 1.0 / n
    axes = [(np.arange(n) + 0.5) * dx] * dim
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, dim)
    count = grid.shape[0]
    e = p / ((gamma - 1.0) * rho)
    physics = Physics(dim=dim, box=(1.0,) * dim, **(physics_options or {}))
    v = np.zeros_like(grid)
    if velocity_noise > 0:
        c = np.sqrt(gamma * p / rho)
        v = np.random.default_rng(seed).normal(0.0, velocity_noise * c, grid.shape)
        v -= v.mean(axis=0, keepdims=True)
    particles = Particles(
        position=device_array(grid),
        velocity=device_array(v),
        internal_energy=device_array(np.full(count, e, np.float64)),
        mass=device_array(np.full(count, rho * dx**dim / lattice_density_factor(physics),
                                  np.float64)),
        smoothing_length=device_array(np.full(count, physics.eta_h * dx, np.float64)),
    )

    def reference(xp: np.ndarray, t: float) -> dict:
        m = xp.shape[0]
        return {"rho": np.full(m, rho), "v": np.zeros(m), "p": np.full(m, p),
                "e": np.full(m, e)}

    values = dict(dim=dim, n=n, rho=rho, p=p, gamma=gamma, t_end=t_end,
                  velocity_noise=velocity_noise, seed=seed)
    return Scene(name="uniform", particles=particles, physics=physics,
                 params=Params.create(gamma=gamma), t_end=t_end, origin=(0.0,) * dim,
                 reference=reference if velocity_noise == 0 else None, region=None,
                 values=values)


UNIFORM = register(SceneSpec(
    name="uniform",
    description="uniform periodic lattice at rest (U = 0) in 1, 2 or 3 D",
    builder=build_uniform,
    defaults=dict(dim=3, n=16, rho=1.0, p=1.0, gamma=5.0 / 3.0, t_end=0.05,
                  velocity_noise=0.0, seed=0),
    docs=dict(dim="dimension (1, 2, 3)", n="particles per side", rho="density",
              p="pressure", gamma="adiabatic index", t_end="end time",
              velocity_noise="random velocity, in units of the sound speed (0 = at rest)",
              seed="random seed for velocity_noise"),
))
