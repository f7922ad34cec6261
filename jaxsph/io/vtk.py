"""ParaView output: VTU files (meshio) and a ``.pvd`` time series.

Each frame becomes one unstructured grid of vertex cells, one per particle, with the
particles' fields as point data (vectors padded to three components, as VTK expects).
"""

from __future__ import annotations

from pathlib import Path
from xml.sax.saxutils import quoteattr

import meshio
import numpy as np

SCALARS = ("density", "pressure", "internal_energy", "smoothing_length", "mass")


def _three(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, np.float64)
    return np.concatenate([a, np.zeros((a.shape[0], 3 - a.shape[1]))], axis=1)


def write_vtu(path: str | Path, frame: dict) -> Path:
    """One frame (physical positions) as a VTU file."""
    path = Path(path)
    points = _three(frame["position"])
    n = points.shape[0]
    data = {name: np.asarray(frame[name], np.float64) for name in SCALARS if name in frame}
    data["velocity"] = _three(frame["velocity"])
    mesh = meshio.Mesh(points, [("vertex", np.arange(n).reshape(n, 1))], point_data=data)
    meshio.write(path, mesh, file_format="vtu")
    return path


def write_series(directory: str | Path, frames: list[dict], name: str = "frames") -> Path:
    """``directory/name.pvd`` and ``directory/name/NNNNN.vtu``, one VTU per frame."""
    directory = Path(directory)
    sub = directory / name
    sub.mkdir(parents=True, exist_ok=True)
    entries = []
    for k, frame in enumerate(frames):
        vtu = write_vtu(sub / f"{k:05d}.vtu", frame)
        rel = f"{name}/{vtu.name}"
        entries.append(f'    <DataSet timestep="{float(frame["time"])!r}" part="0" '
                       f'file={quoteattr(rel)}/>')
    pvd = directory / f"{name}.pvd"
    pvd.write_text('<?xml version="1.0"?>\n<VTKFile type="Collection" version="0.1">\n'
                   '  <Collection>\n' + "\n".join(entries) + "\n  </Collection>\n</VTKFile>\n")
    return pvd
