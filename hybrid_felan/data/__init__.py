"""Data sets: validated trajectory arrays, collections over robots, loaders of the reference sets."""

from .dataset import FORMAT_VERSION, DatasetCollection, TrajectoryDataset, concatenate

__all__ = ["FORMAT_VERSION", "DatasetCollection", "TrajectoryDataset", "concatenate"]
