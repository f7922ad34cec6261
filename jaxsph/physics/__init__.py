"""Physics terms: density and smoothing length, equation of state, viscosity, forces, time step.

Every function here is pure, jit-able and vmappable; arrays carry ``[n, ...]`` shapes and
neighbour slots ``[n, K]`` (see :class:`jaxsph.neighbors.Pairs`).
"""

from .density import DensityResult, compute_density, solve_smoothing_length
from .eos import pressure_and_sound_speed
from .forces import Derivatives, calcforce, morris_monaghan
from .timestep import courant_dt
from .viscosity import monaghan_pi

__all__ = [
    "DensityResult",
    "Derivatives",
    "calcforce",
    "compute_density",
    "courant_dt",
    "monaghan_pi",
    "morris_monaghan",
    "pressure_and_sound_speed",
    "solve_smoothing_length",
]
