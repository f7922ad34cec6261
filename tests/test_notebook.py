"""The notebooks' code cells run top to bottom."""

import json
import os
from pathlib import Path

import pytest

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"
NOTEBOOK = NOTEBOOKS / "quickstart.ipynb"


@pytest.mark.slow
def test_quickstart_notebook_runs():
    import matplotlib

    matplotlib.use("Agg")
    cells = json.loads(NOTEBOOK.read_text())["cells"]
    scope: dict = {}
    for cell in cells:
        if cell["cell_type"] == "code":
            exec("".join(cell["source"]), scope)  # noqa: S102
    assert scope["res"].summary["l1"]["rho"] < 3.03e-3
    grads = scope["jax"].grad(scope["loss"], argnums=(0, 1))(1.0, 2.0)
    assert all(abs(float(g)) > 0 for g in grads)


@pytest.mark.slow
def test_tune_viscosity_notebook_runs(monkeypatch):
    """At its small size (JAXSPH_NOTEBOOK_SMALL=1): the tuned values lower L1(rho) on a
    fresh run."""
    import matplotlib

    matplotlib.use("Agg")
    monkeypatch.setitem(os.environ, "JAXSPH_NOTEBOOK_SMALL", "1")
    cells = json.loads((NOTEBOOKS / "tune_viscosity.ipynb").read_text())["cells"]
    scope: dict = {}
    for cell in cells:
        if cell["cell_type"] == "code":
            exec("".join(cell["source"]), scope)  # noqa: S102
    assert scope["N"] == 40
    assert scope["after"] < scope["before"]
    assert len(scope["res"].history) == 4
