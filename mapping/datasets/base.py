"""The common interface of recorded datasets and strict text-file parsing helpers for their readers.

Every reader exposes the same :class:`Dataset` interface so that the estimator, the mapper and the CLI's
``replay`` do not care whether the messages come from EuRoC, KITTI or a Sylvan simulator recording.

Frames kept by the readers (documented per reader too):

* Body: the dataset's own body frame. For EuRoC this is the IMU frame ``B`` (not FLU); for KITTI, which has
  no IMU in the odometry benchmark, an FLU frame coincident with cam0; for Sylvan recordings, FLU.
* World: the dataset's ground-truth frame (EuRoC: the Vicon/Leica frame ``R``, z up; KITTI: FLU at frame 0).
"""

from __future__ import annotations

import abc
import logging
from collections.abc import Iterator
from decimal import Decimal, InvalidOperation
from pathlib import Path

import cv2
import numpy as np

from mapping.calibration import StereoRig
from mapping.config import read_yaml
from mapping.errors import ConfigError, DataError
from mapping.messages import GpsFix, ImuSample, Message, NavState, StereoFrame, merge_by_time

logger = logging.getLogger(__name__)


class DatasetFormatError(DataError):
    """A dataset file is missing or malformed. The message names the file and, where known, the line.

    Attributes:
        path: the file (or folder).
        line: the 1-based line, where known.
    """

    def __init__(self, path: Path | str, message: str, line: int | None = None) -> None:
        self.path = Path(path)
        self.line = line
        where = f"{self.path}:{line}" if line is not None else f"{self.path}"
        super().__init__(f"{where}: {message}")


class Dataset(abc.ABC):
    """A recorded sequence: stereo frames, IMU, GPS and ground truth, each time-ordered by ``t_ns``.

    Attributes:
        path: the folder the dataset was opened from.
        rig: stereo calibration, or None when the dataset has no cameras.
    """

    path: Path
    rig: StereoRig | None

    @property
    @abc.abstractmethod
    def num_frames(self) -> int:
        """Number of stereo frames."""

    @abc.abstractmethod
    def stereo_frames(self) -> Iterator[StereoFrame]:
        """Yields the stereo frames in time order, loading images lazily (grey HxW, colour HxWx3 RGB)."""

    def imu_samples(self) -> Iterator[ImuSample]:
        """Yields IMU samples in the dataset's body frame, in time order (none by default)."""
        return iter(())

    def gps_fixes(self) -> Iterator[GpsFix]:
        """Yields GPS fixes in time order (none by default)."""
        return iter(())

    def ground_truth(self) -> list[NavState]:
        """Ground-truth states (T_world_body; velocity and biases when known, else NaN / zeros)."""
        return []

    def messages(self) -> Iterator[Message]:
        """All sensor messages (frames, IMU, GPS) merged into one stream ordered by ``t_ns``."""
        return merge_by_time(self.stereo_frames(), self.imu_samples(), self.gps_fixes())

    def __len__(self) -> int:
        return self.num_frames


# ------------------------------------------------------------------------------------------ strict parsing
def read_text_lines(path: Path) -> Iterator[tuple[int, str]]:
    """Yields (1-based line number, stripped line) for the non-blank, non-comment (``#``) lines of a file.

    Raises:
        DatasetFormatError: when the file does not exist.
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetFormatError(path, "file is missing")
    with path.open("r", encoding="utf-8") as handle:
        for number, raw in enumerate(handle, start=1):
            line = raw.strip()
            if line and not line.startswith("#"):
                yield number, line


def read_csv_rows(path: Path, column_counts: tuple[int, ...]) -> Iterator[tuple[int, list[str]]]:
    """Yields (line number, fields) of a comma-separated file, checking the number of columns.

    Args:
        path: the CSV file; ``#`` lines (EuRoC headers) and blank lines are skipped.
        column_counts: the accepted numbers of columns.

    Raises:
        DatasetFormatError: naming the file and line when a row has another number of columns.
    """
    for number, line in read_text_lines(path):
        fields = [field.strip() for field in line.split(",")]
        if len(fields) not in column_counts:
            expected = " or ".join(str(count) for count in column_counts)
            raise DatasetFormatError(
                path, f"expected {expected} columns, got {len(fields)}: {line!r}", number
            )
        yield number, fields


def parse_int(text: str, path: Path, line: int, what: str = "integer") -> int:
    """Parses a base-10 integer field strictly, raising :class:`DatasetFormatError` at ``path:line``."""
    try:
        return int(text)
    except ValueError:
        raise DatasetFormatError(path, f"bad {what} {text!r}", line) from None


def parse_float(text: str, path: Path, line: int, what: str = "number") -> float:
    """Parses a float field strictly (``nan`` allowed), raising :class:`DatasetFormatError` at path:line."""
    try:
        return float(text)
    except ValueError:
        raise DatasetFormatError(path, f"bad {what} {text!r}", line) from None


def seconds_text_to_ns(text: str, path: Path, line: int) -> int:
    """Converts a decimal seconds string to int nanoseconds exactly (no float rounding), rounding half up."""
    try:
        value = Decimal(text)
    except InvalidOperation:
        raise DatasetFormatError(path, f"bad time in seconds {text!r}", line) from None
    if not value.is_finite():
        raise DatasetFormatError(path, f"time is not finite: {text!r}", line)
    return int((value * 1_000_000_000).to_integral_value(rounding="ROUND_HALF_UP"))


def ns_to_seconds_text(t_ns: int) -> str:
    """Formats int nanoseconds as exact decimal seconds (``1403715273.262142976``)."""
    sign = "-" if t_ns < 0 else ""
    t_abs = abs(int(t_ns))
    return f"{sign}{t_abs // 1_000_000_000}.{t_abs % 1_000_000_000:09d}"


def format_float(value: float) -> str:
    """Shortest text that reads back to the same float64 (``repr``), so text files round-trip losslessly."""
    return repr(float(value))


def load_yaml(path: Path) -> dict:
    """Loads a YAML mapping (OpenCV-style ``%YAML:1.0`` files too) with :func:`mapping.config.read_yaml`.

    Raises:
        DatasetFormatError: naming the file and line on a syntax error, or when the top is not a mapping.
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetFormatError(path, "file is missing")
    try:
        content, _ = read_yaml(path)
    except ConfigError as error:
        message = f"YAML error: {error.problem}" if error.problem is not None else str(error)
        raise DatasetFormatError(path, message, error.line) from None
    if content is None:
        content = {}
    if not isinstance(content, dict):
        raise DatasetFormatError(path, "top level is not a mapping")
    return content


# ---------------------------------------------------------------------------------- EuRoC-style YAML, images
def yaml_float(value, path: Path | str, key: str) -> float:
    """A YAML number (or numeric string) as float, raising :class:`DatasetFormatError` naming the key."""
    # PyYAML 1.1 reads '1e-05' (no dot) as a string: coerce numbers explicitly.
    if isinstance(value, bool):
        raise DatasetFormatError(path, f"key {key!r}: expected a number, got {value!r}")
    try:
        return float(value)
    except (TypeError, ValueError):
        raise DatasetFormatError(path, f"key {key!r}: expected a number, got {value!r}") from None


def yaml_floats(config: dict, key: str, path: Path, size: int | None = None) -> np.ndarray:
    """The list of numbers under ``key`` (of length ``size`` when given) as a float array."""
    if key not in config:
        raise DatasetFormatError(path, f"missing key {key!r}")
    values = config[key]
    if not isinstance(values, list) or (size is not None and len(values) != size):
        raise DatasetFormatError(
            path, f"key {key!r}: expected a list of {size or 'some'} numbers, got {values!r}"
        )
    return np.array([yaml_float(value, path, key) for value in values], dtype=float)


def read_T_BS(config: dict, path: Path) -> np.ndarray:
    """The 4x4 ``T_BS`` block (sensor -> body) of an EuRoC ``sensor.yaml``."""
    block = config.get("T_BS")
    if not isinstance(block, dict) or block.get("rows") != 4 or block.get("cols") != 4:
        raise DatasetFormatError(path, "key 'T_BS': expected a 4x4 block with rows: 4, cols: 4, data: [16]")
    return yaml_floats(block, "data", path, 16).reshape(4, 4)


def read_image(path: Path) -> np.ndarray:
    """Reads an image file as stored (grey HxW, 16-bit kept), colour converted to RGB."""
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise DatasetFormatError(path, "image is missing or unreadable")
    if image.ndim == 3 and image.shape[2] == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    elif image.ndim == 3 and image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2RGB)
    return image


def yaml_list(values) -> str:
    """A flow list of shortest round-trip floats: ``[1.0, 2.5e-05]``."""
    return "[" + ", ".join(format_float(value) for value in np.asarray(values, dtype=float).reshape(-1)) + "]"


def sensor_yaml_text(sensor_type: str, comment: str, T_BS: np.ndarray, extra: list[str]) -> str:
    """An EuRoC ``sensor.yaml`` text (with the ``%YAML:1.0`` header) holding ``T_BS`` and ``extra`` lines."""
    lines = [
        "%YAML:1.0",
        "# General sensor definitions.",
        f"sensor_type: {sensor_type}",
        f"comment: {comment}",
        "",
        "# Sensor extrinsics wrt. the body-frame.",
        "T_BS:",
        "  cols: 4",
        "  rows: 4",
        f"  data: {yaml_list(T_BS)}",
        "",
        *extra,
    ]
    return "\n".join(lines) + "\n"
