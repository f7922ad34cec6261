"""Native pair kernels: the density and force passes, and the list's candidate tests, as
compiled loops (``pairs.cc``).

``Physics(pair_kernels="native")`` evaluates the passes over the real pairs of CALCFORCE in
C++, called from the step's compiled program through XLA's foreign function interface
(``jax.ffi``):

- the h solve (:func:`density`): each particle's listed pairs once, then its Newton steps
  on them, a vector of pairs at a time;
- the force pass (:func:`forces`): the pressure terms of the grad-h formulation, the
  Monaghan viscosity and the compression work; per particle, its neighbours inside either
  support first, then their terms, each a vector of pairs at a time (each neighbour's
  fields read from a per-particle record, four fields at a time);
- the list's build (:func:`list_rows`, used by :meth:`jaxsph.neighbors.NeighborSearch.build`
  where the list has no large-reach set): the candidate tests of each particle's 3^dim
  cells in jax-md's cell list, cell by cell, each particle skipping the neighbouring
  cells that lie beyond every reach; the rebuild test (:func:`needs_rebuild`) in one pass.
  The list is the one the ``jax.numpy`` build makes, entry for entry.

The passes skip the list's padded slots and the pairs outside both supports, which the
``jax.numpy`` passes evaluate in full. The work is split, in blocks of rows, over the
calling thread and XLA's own intra-op threads, as many as the CPUs the process may run on
(``JAXSPH_NATIVE_THREADS`` sets the number); each row is summed by one of them, so the
results do not depend on the split.

The formulas are those of :mod:`jaxsph.physics.density` and :mod:`jaxsph.physics.forces`;
the sums run in another order, so the results agree with the ``jax.numpy`` passes to
round-off. Reverse-mode derivatives (``jax.grad``) are the ``jax.numpy`` passes' own: the
native CALCFORCE is a ``jax.custom_vjp`` whose backward pass differentiates the ``jax.numpy``
CALCFORCE at the same inputs (:func:`jaxsph.physics.forces.calcforce`). Forward mode
(``jax.jvp``) is not defined for it. Under ``vmap`` the members run one after another.

The source is compiled on first use with the system's C++ compiler (``$CXX``, else ``c++``)
against the XLA headers that jaxlib ships, into ``<cache>/native/`` (:mod:`jaxsph.cache`),
named by a hash of the source, the flags, the compiler, the CPU and jaxlib; later processes
load that file (the first build takes about 25 s). :func:`available` says whether it can be
built here, and why not.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

SOURCE = Path(__file__).with_name("pairs.cc")
FLAGS = ("-O3", "-march=native", "-fno-math-errno", "-std=c++17", "-shared", "-fPIC",
         "-pthread")
KERNEL_IDS = {"m4": 0, "m6": 1, "wendland_c2": 2}
_TARGETS = ("jaxsph_density_f64", "jaxsph_density_f32", "jaxsph_forces_f64",
            "jaxsph_forces_f32", "jaxsph_list_rows_f64", "jaxsph_list_rows_f32",
            "jaxsph_moved_f64", "jaxsph_moved_f32")

_lock = threading.Lock()
_state: dict = {}


class NativeUnavailable(RuntimeError):
    """The native pair kernels cannot be built or loaded on this machine."""


def _compiler() -> str | None:
    cxx = os.environ.get("CXX") or "c++"
    return shutil.which(cxx)


def _cpu_flags() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return line
    except OSError:
        pass
    import platform

    return platform.processor() or platform.machine()


def library_path(cxx: str) -> Path:
    """Where the library built by ``cxx`` for this source, CPU and jaxlib lives."""
    import jaxlib

    from ..cache import cache_dir

    version = subprocess.run([cxx, "--version"], capture_output=True, text=True,
                             check=False).stdout
    key = hashlib.sha256()
    for part in (SOURCE.read_bytes(), " ".join(FLAGS).encode(), version.encode(),
                 _cpu_flags().encode(), jaxlib.__version__.encode()):
        key.update(part)
    return cache_dir() / "native" / f"jaxsph_pairs_{key.hexdigest()[:16]}.so"


def build(verbose: bool = False) -> Path:
    """Compile ``pairs.cc`` (unless built already) and return the library's path.

    Raises :class:`NativeUnavailable` (with the compiler's message) where it cannot."""
    import jax.ffi

    cxx = _compiler()
    if cxx is None:
        raise NativeUnavailable("no C++ compiler found (set CXX, or install g++): the native "
                                "pair kernels are compiled on first use")
    out = library_path(cxx)
    if out.exists():
        return out
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise NativeUnavailable(f"cannot create {out.parent} for the native library: "
                                f"{err}") from err
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=out.parent)
    os.close(fd)
    cmd = [cxx, *FLAGS, "-isystem", jax.ffi.include_dir(), str(SOURCE), "-o", tmp]
    if verbose:
        print(" ".join(cmd), file=sys.stderr)
    done = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        Path(tmp).unlink(missing_ok=True)
        raise NativeUnavailable(f"compiling {SOURCE.name} failed ({' '.join(cmd)}):\n"
                                f"{done.stderr.strip()}")
    os.replace(tmp, out)  # atomic: a concurrent builder finds a whole file or none
    return out


def load() -> ctypes.CDLL:
    """Build if needed, load the library and register its handlers with XLA (once)."""
    with _lock:
        if "lib" in _state:
            return _state["lib"]
        if "error" in _state:
            raise NativeUnavailable(_state["error"])
        import jax.ffi

        try:
            lib = ctypes.CDLL(str(build()))
        except (NativeUnavailable, OSError) as err:
            _state["error"] = str(err)
            raise NativeUnavailable(str(err)) from err
        for name in _TARGETS:
            jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(getattr(lib, name)),
                                        platform="cpu")
        _state["lib"] = lib
        return lib


def available() -> tuple[bool, str]:
    """``(True, "")`` where the native kernels build and load here, else ``(False, why)``."""
    try:
        load()
    except NativeUnavailable as err:
        return False, str(err)
    return True, ""


def _suffix(dtype) -> str:
    import numpy as np

    return "f64" if np.dtype(dtype) == np.float64 else "f32"


def _periodic_mask(physics) -> int:
    from ..boundary import periodic_axes

    return sum(1 << k for k, p in enumerate(periodic_axes(physics.boundary)) if p)


def _common(physics) -> dict:
    import numpy as np

    kernel = physics.kernel_obj
    return dict(dim=np.int64(physics.dim), kernel=np.int64(KERNEL_IDS[physics.kernel]),
                sigma=np.float64(kernel.sigma(physics.dim)),
                support=np.float64(kernel.support),
                periodic=np.int64(_periodic_mask(physics)))


def max_particles(dtype) -> int:
    """The most particles the native passes take in ``dtype``: each particle's record is
    found by a 32-bit byte offset (12 fields; about 22 million in float64)."""
    import numpy as np

    return (2**31 - 1) // (12 * np.dtype(dtype).itemsize) - 1


def _check_size(n: int, dtype) -> None:
    import numpy as np

    top = max_particles(dtype)
    if n > top:
        raise ValueError(f"the native pair passes take at most {top} particles in "
                         f"{np.dtype(dtype).name}, got {n}: use Physics.pair_kernels='xla'")


def density(position, mass, h0, idx, xrow, extra, box, physics):
    """The h solve: ``(h, rho, drho_dh, relative residual)``, ``[n]`` each (see
    :func:`jaxsph.physics.density.solve_smoothing_length`)."""
    import jax
    import numpy as np

    n = mass.shape[0]
    _check_size(n, mass.dtype)
    load()
    out = jax.ShapeDtypeStruct((n,), mass.dtype)
    call = jax.ffi.ffi_call(f"jaxsph_density_{_suffix(mass.dtype)}", (out,) * 4,
                            vmap_method="sequential")
    return call(position, mass, h0, idx, xrow, extra, box, eta=np.float64(physics.eta_h),
                iterations=np.int64(physics.h_iterations), **_common(physics))


def forces(position, velocity, mass, h, rho, pa, c, idx, xrow, extra, box, alpha, beta,
           physics):
    """The force pass: ``(accel [n, dim], de/dt [n], max |mu| [n])`` (see
    :func:`jaxsph.physics.forces.calcforce`, the grad-h formulation); ``pa`` is
    ``P / (Omega rho^2)``."""
    import jax
    import numpy as np

    n, dim = position.shape
    dt = mass.dtype
    _check_size(n, dt)
    load()
    shapes = (jax.ShapeDtypeStruct((n, dim), dt), jax.ShapeDtypeStruct((n,), dt),
              jax.ShapeDtypeStruct((n,), dt))
    call = jax.ffi.ffi_call(f"jaxsph_forces_{_suffix(dt)}", shapes, vmap_method="sequential")
    return call(position, velocity, mass, h, rho, pa, c, idx, xrow, extra, box, alpha, beta,
                viscosity=np.int64(physics.viscosity is not None), **_common(physics))


def list_rows(position, reach, cell_id, id_buffer, capacity: int, cells, K: int, physics,
              origin=None, extent=None):
    """The neighbour list's small rows from jax-md's cell list (``cell_id [n, gdim]``,
    ``id_buffer``): ``(counts [n], idx [n, K])``, each row's listed pairs (candidates within
    ``max(R_a, R_b)``) in the order of :func:`jaxsph.neighbors._row_chunks`, the first K of
    them, ``n`` past its count. ``origin`` and ``extent`` (the grid's, per axis) place the
    cells, so that a member skips the neighbouring cells whose faces lie beyond every reach
    (without them, none is skipped); the list is the same either way."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    load()
    n, dim = position.shape
    gdim = cell_id.shape[1]
    cells = tuple(int(c) for c in cells) + (1,) * (3 - len(cells))
    if origin is None or extent is None:
        origin, size = (0.0,) * 3, (0.0,) * 3  # no cell geometry: no cell is skipped
    else:
        size = tuple(float(e) / c for e, c in zip(extent, cells, strict=False))
        origin = tuple(float(o) for o in origin)
    origin, size = origin + (0.0,) * (3 - len(origin)), size + (0.0,) * (3 - len(size))
    shapes = (jax.ShapeDtypeStruct((n,), jnp.int32), jax.ShapeDtypeStruct((n, K), jnp.int32))
    call = jax.ffi.ffi_call(f"jaxsph_list_rows_{_suffix(position.dtype)}", shapes,
                            vmap_method="sequential")
    return call(position, reach.astype(position.dtype), cell_id.astype(jnp.int32),
                id_buffer.reshape(-1).astype(jnp.int32),
                jnp.asarray(physics.box, position.dtype), dim=np.int64(dim),
                gdim=np.int64(gdim), cells0=np.int64(cells[0]), cells1=np.int64(cells[1]),
                cells2=np.int64(cells[2]), capacity=np.int64(capacity),
                periodic=np.int64(_periodic_mask(physics)),
                **{f"origin{k}": np.float64(origin[k]) for k in range(3)},
                **{f"size{k}": np.float64(size[k]) for k in range(3)})


def needs_rebuild(position, h, nbrs, half_skin: float, physics):
    """:meth:`jaxsph.neighbors.NeighborSearch.needs_rebuild` in one pass over the particles
    (two: the mid-range of the displacements, then the tests): a bool scalar. The same
    arithmetic as the ``jax.numpy`` test; ``half_skin`` is ``0.5 * skin * support``. Its
    inputs carry no derivatives (the decision has none)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    load()
    sg = jax.lax.stop_gradient
    dt = position.dtype
    call = jax.ffi.ffi_call(f"jaxsph_moved_{_suffix(dt)}", jax.ShapeDtypeStruct((), jnp.int32),
                            vmap_method="sequential")
    out = call(sg(position), sg(nbrs.position).astype(dt), sg(h), sg(nbrs.h).astype(dt),
               sg(nbrs.h_last).astype(dt), sg(nbrs.margin).astype(dt),
               jnp.asarray(physics.box, dt), periodic=np.int64(_periodic_mask(physics)),
               half_skin=np.float64(half_skin))
    return out != 0
