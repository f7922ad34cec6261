"""jaxsph: differentiable Smoothed Particle Hydrodynamics for compressible gas, in JAX.

Importing jaxsph turns on float64 (``jax_enable_x64``), the reference precision; float32
stays available by passing float32 arrays (``precision="f32"`` in :func:`run`).
"""

import time as _time

_IMPORT_T0 = _time.perf_counter()

import jax as _jax  # noqa: E402

_jax.config.update("jax_enable_x64", True)

from . import shard  # noqa: E402,F401
from .api import Result, run  # noqa: E402
from .datasets import dataset  # noqa: E402
from .driver import RunResult, SimulationError, prepare  # noqa: E402
from .driver import run as run_particles  # noqa: E402
from .ensemble_api import EnsembleResult, ensemble  # noqa: E402
from .integrate import (  # noqa: E402
    SimState,
    bootstrap,
    make_step,
    simulate,
    simulate_ensemble,
    simulation_status,
)
from .kernels import KERNELS, Kernel, get_kernel  # noqa: E402
from .neighbors import NeighborList, NeighborSearch, NeighborSettings, allocate  # noqa: E402
from .physics import calcforce  # noqa: E402
from .scenes import SCENES, Scene, make_scene, scene_parameters  # noqa: E402
from .state import Params, Particles, Physics  # noqa: E402
from .tuning import TuneError, TuneResult, tune  # noqa: E402

IMPORT_SECONDS = _time.perf_counter() - _IMPORT_T0
"""Wall time of ``import jaxsph`` (jax, jax-md and the package), for the run summary."""

__all__ = [
    "KERNELS",
    "SCENES",
    "EnsembleResult",
    "Kernel",
    "NeighborList",
    "NeighborSearch",
    "NeighborSettings",
    "Params",
    "Particles",
    "Physics",
    "Result",
    "RunResult",
    "Scene",
    "SimState",
    "SimulationError",
    "TuneError",
    "TuneResult",
    "bootstrap",
    "calcforce",
    "allocate",
    "dataset",
    "ensemble",
    "get_kernel",
    "make_scene",
    "make_step",
    "prepare",
    "run",
    "run_particles",
    "scene_parameters",
    "simulate",
    "simulate_ensemble",
    "simulation_status",
    "tune",
]
