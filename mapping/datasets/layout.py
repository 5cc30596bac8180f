"""Opening a recorded dataset folder by its layout (EuRoC or Sylvan recording, KITTI odometry)."""

from __future__ import annotations

from pathlib import Path

from mapping.datasets.base import Dataset, DatasetFormatError
from mapping.datasets.euroc import EurocDataset
from mapping.datasets.kitti import KittiOdometry


def open_dataset(path: Path | str, **kwargs) -> Dataset:
    """Opens a dataset folder, detecting its layout.

    * EuRoC (and Sylvan recordings): the folder holds ``mav0/``, or is ``mav0`` itself.
    * KITTI odometry: the folder holds ``calib.txt`` and an image folder (``image_0``/``image_l``).

    Args:
        path: the dataset folder.
        **kwargs: passed to the reader (e.g. ``ground_truth_tum=`` for EuRoC, ``rate_hz=`` for KITTI).

    Raises:
        DatasetFormatError: naming the path when it is missing or no known layout matches.
    """
    path = Path(path)
    if not path.is_dir():
        raise DatasetFormatError(path, "dataset folder is missing")
    if (path / "mav0").is_dir() or path.name == "mav0":
        return EurocDataset(path, **kwargs)
    if (path / "calib.txt").is_file() and any((path / name).is_dir() for name in KittiOdometry.LEFT_FOLDERS):
        return KittiOdometry(path, **kwargs)
    raise DatasetFormatError(
        path, "unknown dataset layout: expected mav0/ (EuRoC) or calib.txt with image_0/ or image_l/ (KITTI)"
    )
