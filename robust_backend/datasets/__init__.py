"""Pose-graph datasets: readers for g2o / TORO / iSAM files and a catalogue of named sets."""
from .base import Dataset
from .catalogue import DatasetNotFound, available, load, load_file, resolve_data_dir

__all__ = ["Dataset", "DatasetNotFound", "available", "load", "load_file", "resolve_data_dir"]
