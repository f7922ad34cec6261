"""File output: HDF5 snapshots."""

from .hdf5 import read_snapshot, write_snapshot

__all__ = ["read_snapshot", "write_snapshot"]
