"""HDF5 snapshots (h5py).

Datasets: ``position`` ``[n, dim]`` (physical coordinates), ``velocity`` ``[n, dim]``,
``density``, ``pressure``, ``internal_energy``, ``mass``, ``smoothing_length`` ``[n]``.
Attributes: ``time``, ``dim``, ``box`` (side lengths), ``origin`` (box corner), ``gamma``,
``step``.
"""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np

FIELDS = ("position", "velocity", "density", "pressure", "internal_energy", "mass",
          "smoothing_length")


def write_snapshot(path: str | Path, frame: dict, *, box, origin, gamma: float) -> Path:
    """Write one frame (a dict from :func:`jaxsph.integrate.frame_of`, box frame)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    with h5py.File(tmp, "w") as f:
        for name in FIELDS:
            data = np.asarray(frame[name])
            if name == "position":
                data = data + np.asarray(origin, dtype=data.dtype)[None, :]
            f.create_dataset(name, data=data)
        f.attrs["time"] = float(frame["time"])
        f.attrs["step"] = int(frame["step"])
        f.attrs["dim"] = int(np.asarray(frame["position"]).shape[1])
        f.attrs["box"] = np.asarray(box, dtype=np.float64)
        f.attrs["origin"] = np.asarray(origin, dtype=np.float64)
        f.attrs["gamma"] = float(gamma)
    tmp.replace(path)  # never leave a half-written snapshot behind
    return path


def read_snapshot(path: str | Path) -> dict:
    """Read a snapshot back: the datasets as arrays plus the attributes."""
    with h5py.File(path, "r") as f:
        out = {name: f[name][...] for name in f}
        out.update({k: (v.item() if np.ndim(v) == 0 else np.asarray(v))
                    for k, v in f.attrs.items()})
    return out
