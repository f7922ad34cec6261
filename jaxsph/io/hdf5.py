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


def check_finite(frame: dict, path) -> None:
    """ValueError naming the field and the first particle if a frame to be written holds a
    non-finite number: no file of the project ever does."""
    for name in (*FIELDS, "alpha"):
        if name not in frame:
            continue
        data = np.asarray(frame[name])
        bad = ~np.isfinite(data)
        if bad.any():
            first = int(np.argwhere(bad)[0][0])
            raise ValueError(f"refusing to write {path}: {name} holds {int(bad.sum())} "
                             f"non-finite values (the first at particle {first}) at step "
                             f"{frame.get('step')}")
    if not np.isfinite(float(frame["time"])):
        raise ValueError(f"refusing to write {path}: the time is {frame['time']}")


def write_snapshot(path: str | Path, frame: dict, *, box, origin, gamma: float) -> Path:
    """Write one frame (a dict from :func:`jaxsph.integrate.frame_of`, box frame); a frame
    with a non-finite value is refused (:func:`check_finite`)."""
    path = Path(path)
    check_finite(frame, path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    with h5py.File(tmp, "w") as f:
        for name in FIELDS:
            data = np.asarray(frame[name])
            if name == "position":
                data = data + np.asarray(origin, dtype=data.dtype)[None, :]
            f.create_dataset(name, data=data)
        if "alpha" in frame:  # a switch's per-particle alpha (mm97, cd10)
            f.create_dataset("alpha", data=np.asarray(frame["alpha"]))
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


def write_ensemble(path: str | Path, frames: list[dict], *, box, origin,
                   members: dict | None = None, attrs: dict | None = None) -> Path:
    """Write one frame per member (box frame) into one file with a leading member axis.

    Datasets: the :data:`FIELDS` as ``[M, n, ...]`` (positions physical), ``time`` and
    ``step`` ``[M]``, and each entry of ``members`` (per-member values, ``[M]``) under
    ``members/<name>``. Attributes: ``dim``, ``box``, ``origin``, ``members`` and ``attrs``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    for fr in frames:
        check_finite(fr, path)
    with h5py.File(tmp, "w") as f:
        for name in FIELDS:
            data = np.stack([np.asarray(fr[name]) for fr in frames])
            if name == "position":
                data = data + np.asarray(origin, dtype=data.dtype)[None, None, :]
            f.create_dataset(name, data=data)
        f.create_dataset("time", data=np.array([fr["time"] for fr in frames], np.float64))
        f.create_dataset("step", data=np.array([fr["step"] for fr in frames], np.int64))
        group = f.create_group("members")
        for name, values in (members or {}).items():
            group.create_dataset(name, data=np.asarray(values))
        f.attrs["dim"] = int(np.asarray(frames[0]["position"]).shape[1])
        f.attrs["box"] = np.asarray(box, dtype=np.float64)
        f.attrs["origin"] = np.asarray(origin, dtype=np.float64)
        f.attrs["members"] = len(frames)
        for k, v in (attrs or {}).items():
            f.attrs[k] = v
    tmp.replace(path)
    return path


class FrameWriter:
    """Appends frames to one HDF5 time series as a run goes (``frames.h5``).

    Datasets grow along their first axis: ``time`` and ``step`` ``[T]``, ``position`` and
    ``velocity`` ``[T, n, dim]`` (positions physical), ``density``, ``pressure``,
    ``internal_energy`` and ``smoothing_length`` ``[T, n]``; ``mass`` ``[n]`` once. The file
    is flushed after every frame, so a run that stops keeps what it has written.
    """

    SERIES = ("position", "velocity", "density", "pressure", "internal_energy",
              "smoothing_length")

    def __init__(self, path: str | Path, *, box, origin, gamma: float):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.origin = np.asarray(origin, np.float64)
        self.file = h5py.File(self.path, "w")
        self.file.attrs["box"] = np.asarray(box, np.float64)
        self.file.attrs["origin"] = self.origin
        self.file.attrs["gamma"] = float(gamma)
        self.count = 0

    def __call__(self, frame: dict) -> None:
        check_finite(frame, self.path)
        f = self.file
        if self.count == 0:
            f.attrs["dim"] = int(np.asarray(frame["position"]).shape[1])
            f.create_dataset("mass", data=np.asarray(frame["mass"]))
            f.create_dataset("time", shape=(0,), maxshape=(None,), dtype=np.float64)
            f.create_dataset("step", shape=(0,), maxshape=(None,), dtype=np.int64)
            for name in self.SERIES:
                data = np.asarray(frame[name])
                f.create_dataset(name, shape=(0,) + data.shape, maxshape=(None,) + data.shape,
                                 dtype=data.dtype, chunks=(1,) + data.shape)
        k = self.count
        for name in ("time", "step"):
            f[name].resize((k + 1,))
            f[name][k] = frame[name]
        for name in self.SERIES:
            data = np.asarray(frame[name])
            if name == "position":
                data = data + self.origin.astype(data.dtype)[None, :]
            f[name].resize((k + 1,) + data.shape)
            f[name][k] = data
        self.count += 1
        f.attrs["frames"] = self.count
        f.flush()

    def close(self) -> None:
        self.file.close()


def read_frames(path: str | Path) -> list[dict]:
    """The frames of a ``frames.h5`` (physical positions), one dict per frame."""
    with h5py.File(path, "r") as f:
        mass = f["mass"][...]
        out = []
        for k in range(f["time"].shape[0]):
            frame = {name: f[name][k] for name in FrameWriter.SERIES}
            frame.update(time=float(f["time"][k]), step=int(f["step"][k]), mass=mass)
            out.append(frame)
    return out
