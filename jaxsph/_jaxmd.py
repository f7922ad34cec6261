"""``jax_md.space`` and ``jax_md.partition``, imported without ``jax_md/__init__``.

The package's ``__init__`` imports every jax-md module (energy, rigid_body, nn with e3nn and
scipy.signal), which takes about 5 s here against 0.05 s for the two modules jaxsph uses. A
temporary package object lets the submodules import on their own; it is removed afterwards,
so a later ``import jax_md`` runs the real ``__init__`` and reuses these same module objects.

``partition`` (the cell lists) is imported when first used: it imports absl's flags, 60-70
ms of every process here, and a run on a line or with the O(N^2) search never needs it.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
import types

_STUB: types.ModuleType | None = None  # the stand-in for the package, while importing


def _submodule(name: str) -> types.ModuleType:
    """``jax_md.<name>``, through the stand-in package unless jax_md itself is imported."""
    global _STUB
    if "jax_md" in sys.modules:
        return importlib.import_module(f"jax_md.{name}")
    if _STUB is None:
        spec = importlib.util.find_spec("jax_md")
        if spec is None or spec.submodule_search_locations is None:
            raise ImportError("jax-md is not installed: pip install jax-md==0.2.29")
        _STUB = types.ModuleType("jax_md")
        _STUB.__path__ = list(spec.submodule_search_locations)
    sys.modules["jax_md"] = _STUB
    try:
        return importlib.import_module(f"jax_md.{name}")
    finally:
        del sys.modules["jax_md"]


space = _submodule("space")


def __getattr__(name: str):
    if name == "partition":
        module = _submodule("partition")
        globals()["partition"] = module
        return module
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
