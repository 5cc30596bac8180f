"""The issue's "crude SGBM + KLT + PnP script", rebuilt from OpenCV alone, scored like ``bench/kitti_vo.py``.

Issue 3 quotes a crude stereo VO at 0.45 % end-point drift on KITTI seq1 at ~0.26 s/frame. No such script
was ever given, so this is the plainest one: per frame ``k``

1. SGBM disparity of the left image of pair ``k`` (``cv2.StereoSGBM``, 3-way, block 5);
2. ``cv2.goodFeaturesToTrack`` corners on left ``k``, ``cv2.calcOpticalFlowPyrLK`` to left ``k + 1``;
3. each corner's point in cam0 ``k``: ``z = f B / d`` with the disparity at the corner's pixel;
4. ``cv2.solvePnPRansac`` of those points against the tracked pixels in ``k + 1``, then (variant) a
   refinement on the RANSAC inliers;
5. chaining ``T_world_cam0(k+1) = T_world_cam0(k) @ inv(T_cam(k+1)_cam(k))``.

Variants, all reported (none is picked as "the" figure): the disparity with SGBM's 1/16 px sub-pixel
precision or rounded to whole pixels, and the PnP answer of RANSAC alone, refined by
``cv2.solvePnPRefineLM`` or by ``cv2.solvePnP`` (iterative, from the RANSAC guess) on the inliers (OpenCV's
``solvePnPRansac`` already ends with an iterative fit to its inliers, so these change nothing printed), a
stricter RANSAC, a forward-backward KLT check, a depth cut, a larger SGBM block and OpenCV's defaults.

Scored on the same data with the same metric as ``bench/kitti_vo.py`` (end-point drift % of distance after
aligning the first poses, its along-track / lateral / vertical split, path length / truth), plus the median
per-step translation direction minus the ground truth's (``y/z`` is the pitch of travel that
``bench/kitti_gt_consistency.py`` measures with a 5-point essential matrix) and CPU seconds per frame with one
OpenCV thread (``time.process_time``, SGBM included).
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from kitti_gt_consistency import direction_mrad, error_contributions
from kitti_vo import end_point_error_parts

from mapping.datasets import open_dataset
from mapping.evaluation import end_point_drift_percent, path_length_m
from mapping.features import triangulate_rectified
from mapping.frames import invert_transform, make_transform
from mapping.paths import shared_data_dir

MAX_CORNERS = 3000
SGBM_DISPARITIES = 128  # px: the nearest road at ~3 m is 707 px * 0.537 m / 3 m = 127 px
SGBM_BLOCK = 5


@dataclass(frozen=True)
class Variant:
    """One way a crude script might do it.

    Attributes:
        name: label in the report.
        subpixel: keep SGBM's 1/16 px disparity (False: rounded to whole pixels).
        refine: "none" (RANSAC's pose), "lm" (``cv2.solvePnPRefineLM`` on the inliers) or "iterative"
            (``cv2.solvePnP`` ITERATIVE from the RANSAC guess on the inliers).
        ransac_px: RANSAC inlier threshold, px (OpenCV's default is 8).
        ransac_iterations: RANSAC iterations (OpenCV's default is 100).
        confidence: RANSAC confidence (OpenCV's default is 0.99).
        fb_check_px: forward-backward KLT check distance, px (None: no check).
        max_depth_m: points farther than this are dropped, m (None: every positive disparity is kept).
        block: SGBM block side, px.
    """

    name: str
    subpixel: bool = True
    refine: str = "none"
    ransac_px: float = 1.0
    ransac_iterations: int = 200
    confidence: float = 0.99
    fb_check_px: float | None = None
    max_depth_m: float | None = None
    block: int = SGBM_BLOCK


VARIANTS = (
    Variant("subpixel disparity, RANSAC 1 px"),
    Variant("  + solvePnPRefineLM", refine="lm"),
    Variant("  + solvePnP iterative", refine="iterative"),
    Variant("  RANSAC confidence 0.999", confidence=0.999),
    Variant("  RANSAC 2 px", ransac_px=2.0),
    Variant("  KLT forward-backward check 0.5 px", fb_check_px=0.5),
    Variant("  points within 40 m", max_depth_m=40.0),
    Variant("  check + 40 m + solvePnPRefineLM", fb_check_px=0.5, max_depth_m=40.0, refine="lm"),
    Variant("  SGBM block 11", block=11),
    Variant("integer disparity, RANSAC 1 px", subpixel=False),
    Variant("  + solvePnPRefineLM", subpixel=False, refine="lm"),
    Variant("  SGBM block 11", subpixel=False, block=11),
    Variant("OpenCV defaults (RANSAC 8 px, 100 it.)", ransac_px=8.0, ransac_iterations=100),
    Variant("  + solvePnPRefineLM", ransac_px=8.0, ransac_iterations=100, refine="lm"),
)


def sgbm_disparity(left: np.ndarray, right: np.ndarray, block: int) -> np.ndarray:
    """Left-image disparity of a rectified grey pair, px (float32; invalid <= 0); ``block``: SGBM side, px."""
    matcher = cv2.StereoSGBM_create(
        minDisparity=0,
        numDisparities=SGBM_DISPARITIES,
        blockSize=block,
        P1=8 * block**2,
        P2=32 * block**2,
        uniquenessRatio=10,
        speckleWindowSize=100,
        speckleRange=2,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )
    return matcher.compute(left, right).astype(np.float32) / 16.0


def frame_motion(
    left_a: np.ndarray,
    right_a: np.ndarray,
    left_b: np.ndarray,
    K: np.ndarray,
    baseline_m: float,
    variant: Variant,
) -> tuple[np.ndarray, int]:
    """Motion ``T_b_a`` (4x4, cam0 optical frames) from pair ``a`` to left image ``b``, and its inlier count.

    Raises:
        RuntimeError: when too few points survive or RANSAC finds no pose.
    """
    disparity = sgbm_disparity(left_a, right_a, variant.block)
    if not variant.subpixel:
        disparity = np.round(disparity)
    corners = cv2.goodFeaturesToTrack(left_a, MAX_CORNERS, 0.01, 7)
    tracked, status, _ = cv2.calcOpticalFlowPyrLK(left_a, left_b, corners, None, winSize=(21, 21), maxLevel=3)
    good = status.ravel() == 1
    if variant.fb_check_px is not None:
        back, status_back, _ = cv2.calcOpticalFlowPyrLK(
            left_b, left_a, tracked, None, winSize=(21, 21), maxLevel=3
        )
        good &= (status_back.ravel() == 1) & (
            np.linalg.norm((back - corners).reshape(-1, 2), axis=1) < variant.fb_check_px
        )
    corners, tracked = corners.reshape(-1, 2), tracked.reshape(-1, 2)
    columns, rows = np.round(corners).astype(int).T
    d = disparity[rows, columns]
    min_disparity = 0.0 if variant.max_depth_m is None else K[0, 0] * baseline_m / variant.max_depth_m
    good &= d > min_disparity
    if np.count_nonzero(good) < 6:
        raise RuntimeError(f"only {np.count_nonzero(good)} tracked corners with a disparity")
    points = triangulate_rectified(corners[good], d[good], K, baseline_m)  # z = f B / d
    pixels = tracked[good].astype(np.float64)
    found, rvec, tvec, inliers = cv2.solvePnPRansac(
        points,
        pixels,
        K,
        None,
        iterationsCount=variant.ransac_iterations,
        reprojectionError=variant.ransac_px,
        confidence=variant.confidence,
    )
    if not found or inliers is None:
        raise RuntimeError("solvePnPRansac found no pose")
    inliers = inliers.ravel()
    if variant.refine == "lm":
        rvec, tvec = cv2.solvePnPRefineLM(points[inliers], pixels[inliers], K, None, rvec, tvec)
    elif variant.refine == "iterative":
        _, rvec, tvec = cv2.solvePnP(
            points[inliers], pixels[inliers], K, None, rvec, tvec, True, cv2.SOLVEPNP_ITERATIVE
        )
    return make_transform(cv2.Rodrigues(rvec)[0], tvec.ravel()), int(inliers.size)


def run_variant(
    frames, K: np.ndarray, baseline_m: float, variant: Variant
) -> tuple[np.ndarray, list[float], list[int]]:
    """Chained ``T_world_cam0`` (N, 4, 4; world = cam0 of frame 0); CPU seconds and PnP inliers per step."""
    poses, cpu_s, inliers = [np.eye(4)], [], []
    for a, b in zip(frames[:-1], frames[1:], strict=True):
        start = time.process_time()
        T_b_a, count = frame_motion(a.image_left, a.image_right, b.image_left, K, baseline_m, variant)
        cpu_s.append(time.process_time() - start)
        inliers.append(count)
        poses.append(poses[-1] @ invert_transform(T_b_a))
    return np.array(poses), cpu_s, inliers


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--dataset", type=Path, default=shared_data_dir() / "kitti-seq1")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    dataset = open_dataset(args.dataset)
    frames = list(dataset.stereo_frames())
    truth = np.array(dataset.poses_T_world_cam0())
    K, baseline_m = dataset.rig.cam0.K, dataset.rig.baseline_m
    truth_steps = [invert_transform(truth[k]) @ truth[k + 1] for k in range(len(truth) - 1)]
    print(f"{args.dataset.name}: {len(frames)} frames, {path_length_m(truth):.1f} m; one OpenCV thread")
    print(
        "end-point error (m) along-track / lateral (first camera x) / vertical (first camera y, down); step "
        "direction minus truth: median x/z, y/z (mrad); the vertical error's parts from the step directions "
        "and from the rotation (m, kitti_gt_consistency.error_contributions); median PnP inliers; median CPU "
        "s/frame"
    )
    print(
        f"{'variant':40s} drift %  path/truth  along  lateral vertical  x/z    y/z   v.dir  v.rot  inliers"
        "  CPU s"
    )
    for variant in VARIANTS:
        poses, cpu_s, inliers = run_variant(frames, K, baseline_m, variant)
        along, lateral, vertical = end_point_error_parts(poses, truth)
        contributions = error_contributions(poses, truth)
        direction = np.median(
            [
                direction_mrad(invert_transform(poses[k]) @ poses[k + 1]) - direction_mrad(truth_steps[k])
                for k in range(len(truth_steps))
            ],
            axis=0,
        )
        print(
            f"{variant.name:40s} {end_point_drift_percent(poses, truth):6.3f}  "
            f"{path_length_m(poses) / path_length_m(truth):9.4f}  "
            f"{along:+.3f}  {lateral:+.3f}  {vertical:+.3f}  "
            f"{direction[0]:+.2f}  {direction[1]:+.2f}  {contributions['step direction'][2]:+.3f}  "
            f"{contributions['rotation'][2]:+.3f}  {np.median(inliers):6.0f}  {np.median(cpu_s):.3f}"
        )


if __name__ == "__main__":
    main()
