"""Chessboard stereo calibration (``sylvan calibrate``), after OpenCV's ``samples/cpp/stereo_calib.cpp``.

Corners: ``cv2.findChessboardCorners`` + ``cv2.cornerSubPix``; intrinsics per camera by
``cv2.calibrateCamera``, then ``cv2.stereoCalibrate`` refining both with the extrinsics. The result is checked
by rectifying the detected corners: matched corners must share a row.
"""

from __future__ import annotations

import argparse
import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from mapping.calibration import PinholeCamera, StereoRig
from mapping.calibration_io import rectify_rig, write_opencv_yaml
from mapping.cli_args import parse_wxh
from mapping.datasets.kitti import T_BODY_CAM0
from mapping.frames import invert_transform, make_transform

logger = logging.getLogger(__name__)

_SUBPIX = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
_ITER = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-9)  # undistortion iterations
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".pgm", ".ppm", ".tif", ".tiff")


@dataclass
class StereoCalibration:
    """A stereo calibration and how well it fits.

    Attributes:
        rig: the calibrated raw rig (body: FLU at cam0).
        rms_px: RMS reprojection error of ``cv2.stereoCalibrate`` over both images of every used pair, px.
        pairs_used: names of the image pairs whose board was found in both images.
        pairs_rejected: names of pairs without a board in one of the images.
        rectified_row_error_px: (median, 99th percentile, max) |v_left - v_right| of matched corners after
            rectification, px (the max is often one badly detected corner).
        rows_within_1px: share of matched corners whose rectified rows agree within 1 px.
    """

    rig: StereoRig
    rms_px: float
    pairs_used: list[str]
    pairs_rejected: list[str]
    rectified_row_error_px: tuple[float, float, float]
    rows_within_1px: float


def find_pairs(folder: Path | str) -> list[tuple[Path, Path]]:
    """``left*``/``right*`` image pairs of a folder, matched by the rest of the name (``left01.jpg``)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: calibration folder is missing")
    pairs = []
    for left in sorted(folder.iterdir()):
        if left.suffix.lower() in IMAGE_SUFFIXES and left.name.lower().startswith("left"):
            right = folder / ("right" + left.name[4:])
            if right.is_file():
                pairs.append((left, right))
    if not pairs:
        raise FileNotFoundError(f"{folder}: no leftNN/rightNN image pairs")
    return pairs


def find_corners(image: np.ndarray, board: tuple[int, int]) -> np.ndarray | None:
    """Sub-pixel inner corners (N, 1, 2) float32 of a chessboard of ``board`` = (columns, rows), or None."""
    found, corners = cv2.findChessboardCorners(
        image, board, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    )
    if not found:
        return None
    return cv2.cornerSubPix(image, corners, (11, 11), (-1, -1), _SUBPIX)


def calibrate_stereo(
    pairs: list[tuple[Path, Path]],
    board: tuple[int, int] = (9, 6),
    square_m: float = 0.025,
    rate_hz: float = 20.0,
) -> StereoCalibration:
    """Calibrates a stereo rig from chessboard pairs.

    Args:
        pairs: (left image, right image) paths.
        board: inner corners (columns, rows).
        square_m: side of a board square, metres (sets the baseline's scale).
        rate_hz: frame rate to record in the rig.

    Raises:
        ValueError: fewer than 3 usable pairs, or images of different sizes.
    """
    object_grid = np.zeros((board[0] * board[1], 3), np.float32)
    object_grid[:, :2] = np.mgrid[0 : board[0], 0 : board[1]].T.reshape(-1, 2) * square_m
    corners_left, corners_right, used, rejected = [], [], [], []
    size = None
    for left_path, right_path in pairs:
        images = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in (left_path, right_path)]
        if any(image is None for image in images):
            logger.warning("%s: unreadable image, pair skipped", left_path.name)
            rejected.append(left_path.name)
            continue
        if size is None:
            size = images[0].shape[::-1]
        if images[0].shape[::-1] != size or images[1].shape[::-1] != size:
            raise ValueError(f"{left_path.name}: image size differs from the first pair's {size}")
        found = [find_corners(image, board) for image in images]
        if found[0] is None or found[1] is None:
            rejected.append(left_path.name)
            continue
        corners_left.append(found[0])
        corners_right.append(found[1])
        used.append(left_path.name)
    if len(used) < 3:
        raise ValueError(f"the board {board} was found in only {len(used)} pairs (need 3)")
    objects = [object_grid] * len(used)
    _, K1, D1, _, _ = cv2.calibrateCamera(objects, corners_left, size, None, None)
    _, K2, D2, _, _ = cv2.calibrateCamera(objects, corners_right, size, None, None)
    rms, K1, D1, K2, D2, R, T, _, _ = cv2.stereoCalibrate(
        objects, corners_left, corners_right, K1, D1, K2, D2, size,
        flags=cv2.CALIB_USE_INTRINSIC_GUESS,
        criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-6),
    )  # fmt: skip
    T_cam0_cam1 = invert_transform(make_transform(R, T.reshape(3)))
    cams = [
        PinholeCamera(size[0], size[1], K[0, 0], K[1, 1], K[0, 2], K[1, 2], D.reshape(-1), T_body)
        for K, D, T_body in ((K1, D1, T_BODY_CAM0), (K2, D2, T_BODY_CAM0 @ T_cam0_cam1))
    ]
    rig = StereoRig(cams[0], cams[1], rate_hz=rate_hz)
    errors = rectified_row_errors(rig, corners_left, corners_right)
    rows = (float(np.median(errors)), float(np.percentile(errors, 99)), float(errors.max()))
    within = float(np.mean(errors <= 1.0))
    logger.info("stereo calibration: %d pairs, RMS %.3f px, rectified rows median %.3f p99 %.3f max %.3f px",
                len(used), rms, *rows)  # fmt: skip
    return StereoCalibration(rig, float(rms), used, rejected, rows, within)


def rectified_row_errors(
    rig: StereoRig, corners_left: list[np.ndarray], corners_right: list[np.ndarray]
) -> np.ndarray:
    """|row difference| (N,) of every matched corner after rectification, pixels."""
    rectification = rectify_rig(rig)
    target = rectification.rig.cam0.K
    P = np.hstack([target, np.zeros((3, 1))])
    differences = []
    for left, right in zip(corners_left, corners_right, strict=True):
        rl = cv2.undistortPoints(
            left, rig.cam0.K, rig.cam0.distortion, None, rectification.R_rect0_cam0, P, _ITER
        )
        rr = cv2.undistortPoints(
            right, rig.cam1.K, rig.cam1.distortion, None, rectification.R_rect1_cam1, P, _ITER
        )
        differences.append(np.abs(rl[:, 0, 1] - rr[:, 0, 1]))
    return np.concatenate(differences)


def run(
    folder: Path | str, output_path: Path | str | None = None, board: tuple[int, int] = (9, 6),
    square_m: float = 0.025,
) -> StereoCalibration:  # fmt: skip
    """Calibrates from the ``leftNN``/``rightNN`` pairs of ``folder``; writes OpenCV YAML when asked."""
    result = calibrate_stereo(find_pairs(folder), board, square_m)
    if output_path is not None:
        write_opencv_yaml(output_path, result.rig)
    return result


def _command(args: argparse.Namespace) -> int:
    result = run(args.folder, args.output, args.board, args.square_m)
    logger.info("RMS reprojection error %.3f px over %d pairs", result.rms_px, len(result.pairs_used))
    return 0


def add_subcommand(subparsers) -> argparse.ArgumentParser:
    """Registers ``calibrate FOLDER [--output YAML] [--board 9x6] [--square-m 0.025]``."""
    parser = subparsers.add_parser(
        "calibrate", help="stereo calibration from leftNN/rightNN chessboard pairs"
    )
    parser.add_argument("folder", type=Path, help="folder of leftNN.* and rightNN.* images")
    parser.add_argument("--output", type=Path, default=None, help="OpenCV YAML to write")
    parser.add_argument(
        "--board",
        type=lambda text: parse_wxh(text, "board", "9x6"),
        default=(9, 6),
        help="inner corners, columns x rows",
    )
    parser.add_argument("--square-m", type=float, default=0.025, help="board square side, metres")
    parser.set_defaults(func=_command)
    return parser
