"""Dataset readers and writers (EuRoC, KITTI, TUM)."""

from mapping.datasets.base import Dataset, DatasetFormatError, open_dataset
from mapping.datasets.euroc import EurocDataset, EurocWriter, ImuNoise
from mapping.datasets.kitti import KittiOdometry
from mapping.datasets.tum import TumTrajectory, read_tum, read_tum_states, write_tum

__all__ = [
    "Dataset",
    "DatasetFormatError",
    "EurocDataset",
    "EurocWriter",
    "ImuNoise",
    "KittiOdometry",
    "TumTrajectory",
    "open_dataset",
    "read_tum",
    "read_tum_states",
    "write_tum",
]
