"""The quick-start notebook's code cells run top to bottom."""

import json
from pathlib import Path

import pytest

NOTEBOOK = Path(__file__).resolve().parents[1] / "notebooks" / "quickstart.ipynb"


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
