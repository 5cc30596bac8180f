"""Stereo disparity bias on KITTI seq1: KLT, KLT + NCC refinement (the front end's matcher) and OpenCV SGBM,
each against the disparity implied by the ground-truth motion.

For FAST corners of each frame, the "motion" disparity is ``fx * B / z`` with ``z`` triangulated from the
corner's KLT track 2 and 4 frames ahead and the ground-truth poses (tracks with > 15 px parallax only). A
constant offset across matchers points at the calibration or the ground truth rather than the matcher; the
split by image column shows how much of the mean is a left/right asymmetry (a yaw error of the ground-truth
motion, or a focal-length difference between the cameras, would look like that). The ground-truth motion's
direction does disagree with the images by a few mrad (``bench/kitti_gt_consistency.py``), so the "motion"
disparity is not an independent reference at the 0.1 px level.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from mapping.datasets import open_dataset
from mapping.features import detect_features, match_stereo, refine_disparity_ncc, track_klt
from mapping.frames import invert_transform
from mapping.paths import shared_data_dir


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--dataset", type=Path, default=shared_data_dir() / "kitti-seq1")
    args = parser.parse_args()
    dataset = open_dataset(args.dataset)
    frames = list(dataset.stereo_frames())
    poses = np.array(dataset.poses_T_world_cam0())
    K, baseline_m = dataset.rig.cam0.K, dataset.rig.baseline_m
    sgbm = cv2.StereoSGBM_create(
        0, 128, 5, P1=200, P2=800, uniquenessRatio=10, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY
    )
    errors = {"KLT": [], "KLT + NCC": [], "SGBM": []}
    columns = []
    for k in range(len(frames) - 2):
        left, right = frames[k].image_left, frames[k].image_right
        corners = detect_features(left, np.zeros((0, 2), np.float32), 24, 4, 10)
        dense = sgbm.compute(left, right).astype(np.float32) / 16.0
        d_sgbm = dense[np.round(corners[:, 1]).astype(int), np.round(corners[:, 0]).astype(int)]
        d_klt, good = match_stereo(
            left,
            right,
            corners,
            np.maximum(d_sgbm, 1.0).astype(np.float32),
            11,
            2,
            1.0,
            0.5,
            1.0,
            300.0,
            False,
        )
        d_ncc, score = refine_disparity_ncc(left, right, corners, d_klt)
        for step in (2, 4):
            j = k + step
            if j >= len(frames):
                continue
            tracked, ok = corners.copy(), good & (score > 0.5) & (d_sgbm > 2.0)
            for m in range(k, j):
                tracked, ok_m = track_klt(frames[m].image_left, frames[m + 1].image_left, tracked, 21, 3, 0.2)
                ok &= ok_m
            T_j_k = invert_transform(poses[j]) @ poses[k]
            X = cv2.triangulatePoints(
                K @ np.eye(3, 4), K @ T_j_k[:3], corners.T.astype(float), tracked.T.astype(float)
            )
            z = X[2] / X[3]
            d_motion = K[0, 0] * baseline_m / z
            ok &= (
                (np.linalg.norm(tracked - corners, axis=1) > 15.0)
                & (z > 3.0)
                & (np.abs(d_sgbm - d_motion) < 3.0)
            )
            for name, d in (("KLT", d_klt), ("KLT + NCC", d_ncc), ("SGBM", d_sgbm)):
                errors[name].append((d - d_motion)[ok])
            columns.append(corners[ok, 0] - K[0, 2])
    columns = np.concatenate(columns)
    print(f"{args.dataset.name}: {columns.size} corner tracks; disparity minus motion disparity, px (median)")
    bands = [(-700, -300), (-300, -100), (-100, 100), (100, 300), (300, 700)]
    print("matcher      all     " + "  ".join(f"u-cx {lo}..{hi}" for lo, hi in bands))
    for name, values in errors.items():
        e = np.concatenate(values)
        per_band = [np.median(e[(columns >= lo) & (columns < hi)]) for lo, hi in bands]
        print(f"{name:10s} {np.median(e):+.3f}  " + "  ".join(f"{b:+13.3f}" for b in per_band))


if __name__ == "__main__":
    main()
