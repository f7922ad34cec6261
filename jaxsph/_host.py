"""Host arrays to the device without a compiled program.

``jnp.asarray`` of a numpy array without a dtype, of a Python number or of a tuple, and
``jnp.full``, each lower and compile a small program the first time a process meets its
shape (about 17 ms warm, more with XLA's compile on a cold cache: a Sod run's set-up held
about 20 of them). ``jax.device_put`` of a numpy array runs none.
"""

from __future__ import annotations

import jax
import numpy as np


def device_array(x, dtype=None) -> jax.Array:
    """``jnp.asarray(x, dtype)`` of host data (numbers, tuples, numpy arrays) by
    ``jax.device_put``; other values (jax arrays, tracers) go through ``jnp.asarray``."""
    if isinstance(x, (jax.Array, jax.core.Tracer)):
        return jax.numpy.asarray(x, dtype)
    arr = np.asarray(x, dtype)
    if dtype is None:
        arr = arr.astype(jax.dtypes.canonicalize_dtype(arr.dtype), copy=False)
    return jax.device_put(arr)
