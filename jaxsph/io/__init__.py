"""File output: HDF5 snapshots, frame series and ensembles."""

from .hdf5 import FrameWriter, read_frames, read_snapshot, write_ensemble, write_snapshot

__all__ = ["FrameWriter", "read_frames", "read_snapshot", "write_ensemble", "write_snapshot"]
