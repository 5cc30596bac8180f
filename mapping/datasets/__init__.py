"""Dataset readers and writers (EuRoC, KITTI, TUM)."""

from mapping.datasets.base import Dataset, DatasetFormatError
from mapping.datasets.euroc import EurocDataset
from mapping.datasets.euroc_writer import EurocWriter
from mapping.datasets.kitti import KittiOdometry
from mapping.datasets.layout import open_dataset
from mapping.datasets.tum import TumTrajectory, read_tum, read_tum_states, write_tum

__all__ = [
    "Dataset",
    "DatasetFormatError",
    "EurocDataset",
    "EurocWriter",
    "KittiOdometry",
    "TumTrajectory",
    "open_dataset",
    "read_tum",
    "read_tum_states",
    "write_tum",
]
