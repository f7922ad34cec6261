"""A linear sound wave travelling along x, in 1, 2 or 3 D (periodic).

The box is ``[0, 1)`` along x and ``rows`` lattice spacings across (a plane wave is uniform
across, so a thin periodic slab represents it exactly; ``rows = n`` gives the full square
or cube; by default the fewest rows the kernel's reach allows). The gas has ``rho0 = 1``
and ``p0 = 1/gamma``, so the sound speed is 1 and one
period takes t = 1. The wave ``delta rho / rho0 = A sin(2 pi x)`` is set up by displacing
equal-mass particles from a lattice (``x = x0 + (A / 2 pi) cos(2 pi x0)``), with the
velocity ``v = c A sin(2 pi x)`` and the adiabatic energy ``e = p / ((gamma - 1) rho)``,
``p = p0 (rho / rho0)^gamma``.

Physics: in 1-D the defaults (M4, kernel gradients, h = 1.2 dx). In 2-D and 3-D the scene
defaults to M6, ``gradient="iad"`` and ``eta_h=1.4`` (each yields to the user's choice). On a
square or cubic lattice at a fixed h / dx, the kernel gradient's sums carry an error that
does not shrink with resolution: the SPH sound speed is off by a fixed fraction, so the L1
error levels off instead of falling at second order (measured after one period with M6 at
h = 1.2 dx: 4.7e-7 at 128 in 2-D, a few tenths of a per cent of the amplitude; with M4 9 %
in 2-D and 6 % in 3-D; benchmarks/accuracy.py). The integral-approach gradient
(:mod:`jaxsph.physics.forces`) is exact for linear fields on any arrangement, and the error
then falls as dx^2 (orders 1.93 in 2-D from 16 to 256, 1.92 in 3-D from 16 to 64). Its
width is 1.4 dx because the lattice is a stable arrangement for it only in a window:
the linearised dynamics (every mode along x and along the diagonal) has a growing
transverse mode at the lattice's shortest wavelength with M6 at h = 1.2 dx (growth rate
about 0.06 c / dx in 2-D) and 1.3 dx, and with M4 or Wendland C2 at any width tried;
M6 at 1.4 and 1.5 dx has none.

The reference is the linear solution ``delta(x - c t)``; after a whole number of periods it
is the initial wave. The headline figure is L1(v_x) over all particles, also relative to the
amplitude ``c A``. Viscosity is off by default (a smooth, linear flow has no shocks; with
the Monaghan term on, the wave is damped at first order in h).
"""

from __future__ import annotations

import math

import numpy as np

from ..state import Params, Physics
from .base import Scene, SceneSpec, lattice_density_factor, register
from .common import check_scene_numbers, lattice, particles


def build_sound_wave(dim: int = 1, n: int = 64, rows: int = 0, amplitude: float = 1e-4,
                     gamma: float = 5.0 / 3.0, periods: float = 1.0, t_end: float = 0.0,
                     physics_options: dict | None = None) -> Scene:
    """The travelling wave; ``t_end`` (if > 0) overrides ``periods``."""
    if dim not in (1, 2, 3):
        raise ValueError(f"dim must be 1, 2 or 3, got {dim}")
    if n < 8:
        raise ValueError(f"n must be >= 8 particles per wavelength, got {n}")
    options = dict(physics_options or {})
    if dim > 1:  # the kernel gradient's lattice sums cost a fixed error here (module doc)
        options.setdefault("kernel", "m6")
        options.setdefault("gradient", "iad")
        options.setdefault("eta_h", 1.4)
    physics = Physics(dim=dim, box=(1.0,) * dim, **options)
    # Across: enough rows that the kernel's reach (with the list's margin) fits twice.
    need = int(math.ceil(2.3 * physics.kernel_obj.support * physics.eta_h)) + 1
    rows = max(rows, need) if rows else need
    if dim > 1 and rows < need:
        raise ValueError(f"rows must be >= {need} lattice spacings across for this kernel, "
                         f"got {rows}")
    if not (np.isfinite(amplitude) and 0 < amplitude < 0.1):
        raise ValueError(f"amplitude must be in (0, 0.1) for a linear wave, got {amplitude}")
    check_scene_numbers(gamma)
    if not (np.isfinite(periods) and periods > 0):
        raise ValueError(f"periods must be > 0, got {periods}")
    if not np.isfinite(t_end) or t_end < 0:
        raise ValueError(f"t_end must be >= 0, got {t_end}")
    dx = 1.0 / n
    counts = (n,) + (rows,) * (dim - 1)
    box = (1.0,) + (rows * dx,) * (dim - 1)
    physics = physics.replace(box=box)
    x0 = lattice(counts, (0.0,) * dim, box)
    k = 2.0 * math.pi
    rho0, c = 1.0, 1.0
    p0 = rho0 * c * c / gamma
    pos = x0.copy()
    pos[:, 0] = np.mod(x0[:, 0] + amplitude / k * np.cos(k * x0[:, 0]), 1.0)
    phase = np.sin(k * x0[:, 0])  # the Lagrangian phase of each particle
    delta = amplitude * phase / (1.0 - amplitude * phase)  # rho / rho0 - 1 at the particle
    rho = rho0 * (1.0 + delta)
    p = p0 * (rho / rho0) ** gamma
    v = np.zeros_like(pos)
    v[:, 0] = c * amplitude * phase
    mass = rho0 * dx**dim / lattice_density_factor(physics)
    state = particles(pos, v, p / ((gamma - 1.0) * rho), mass, physics.eta_h * dx)
    t_stop = t_end if t_end > 0 else periods / c

    def reference(xp: np.ndarray, t: float) -> dict:
        s = amplitude * np.sin(k * (np.asarray(xp)[:, 0] - c * t))
        r = rho0 * (1.0 + s)
        pr = p0 + c * c * rho0 * s
        return {"rho": r, "v": c * s, "p": pr, "e": pr / ((gamma - 1.0) * r)}

    def metrics(frames: list) -> dict:
        f = frames[-1]
        ref = reference(f["position"], f["time"])
        l1 = float(np.mean(np.abs(f["velocity"][:, 0] - ref["v"])))
        return {"l1_v": l1, "l1_v_relative": l1 / (c * amplitude)}

    values = dict(dim=dim, n=n, rows=rows, amplitude=amplitude, gamma=gamma, periods=periods,
                  t_end=t_stop)
    return Scene(name="sound_wave", particles=state, physics=physics,
                 params=Params.create(gamma=gamma), t_end=t_stop, origin=(0.0,) * dim,
                 reference=reference, region=None, plot_range=(0.0, 1.0), values=values,
                 metrics=metrics)


SOUND_WAVE = register(SceneSpec(
    name="sound_wave",
    description="linear sound wave along x in 1-D, 2-D or 3-D (periodic); exact linear "
                "solution, L1 of velocity after whole periods",
    builder=build_sound_wave,
    defaults=dict(dim=1, n=64, rows=0, amplitude=1e-4, gamma=5.0 / 3.0, periods=1.0,
                  t_end=0.0),
    docs=dict(dim="dimension (1, 2, 3; in 2-D/3-D M6, gradient=iad and eta_h=1.4 unless set)",
              n="particles per wavelength (the box is one)",
              rows="lattice spacings across in 2-D/3-D (0: the fewest the kernel allows)",
              amplitude="delta rho / rho",
              gamma="adiabatic index", periods="run length in periods",
              t_end="end time (0: use periods)"),
    physics_defaults=dict(viscosity=None),
))
