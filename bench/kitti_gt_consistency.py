"""How far KITTI's ground truth and its images disagree, measured without the Sylvan front end's stereo.

The end-point drift of ``bench/kitti_vo.py`` aligns the first poses, so any constant angle between the
ground-truth camera orientation and the ground-truth path (an IMU-to-camera calibration error of the
recording, or a principal point error) shows as cross-track drift that no visual odometry can remove. Three
checks that do not use the Sylvan stereo matcher, each compared with the ground truth and with Sylvan's VO:

- 5-point essential matrix (``cv2.findEssentialMat`` + ``cv2.recoverPose``, monocular, so free of any
  stereo or baseline error) of each pair of consecutive left images: direction of the translation in the
  first camera's frame (``x/z`` right, ``y/z`` down, mrad) and rotation (rotation vector, mrad, summed over
  the sequence), each minus the ground truth's;
- the road plane: a RANSAC plane (open3d) through the SGBM points of the road in front of the car
  (``mapping.disparity.compute_disparity``); a car moves parallel to its road, so the angle of each motion out
  of that plane is near zero on average, for the right motion;
- the VO path with every step rescaled to the ground-truth step length: its end-point drift is what remains
  with a perfect scale (direction and rotation only);
- the end-point error split into what the step lengths, the step directions and the accumulated rotation
  contribute (:func:`error_contributions`), for the VO and for the chain of essential-matrix motions given
  the ground-truth step lengths (a trajectory from the left images alone, with a perfect scale).

The VO trajectory is the one ``sylvan replay`` writes (``mapping.replay.vo_trajectory``, world = the first
body frame), the one ``bench/kitti_vo.py`` scores.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
from scipy.spatial.transform import Rotation

from mapping.datasets import open_dataset
from mapping.disparity import compute_disparity
from mapping.evaluation import end_point_drift_percent
from mapping.frames import invert_transform
from mapping.odometry import StereoOdometry
from mapping.paths import shared_data_dir
from mapping.pointcloud import reproject_image
from mapping.replay import vo_trajectory


def essential_motion(image_a: np.ndarray, image_b: np.ndarray, K: np.ndarray) -> np.ndarray:
    """4x4 ``T_a_b`` of the left camera from the 5-point essential matrix, unit translation."""
    corners = cv2.goodFeaturesToTrack(image_a, 3000, 0.005, 7).reshape(-1, 2)
    tracked, status, _ = cv2.calcOpticalFlowPyrLK(
        image_a, image_b, corners, None, winSize=(21, 21), maxLevel=4
    )
    back, status_back, _ = cv2.calcOpticalFlowPyrLK(
        image_b, image_a, tracked, None, winSize=(21, 21), maxLevel=4
    )
    tracked = tracked.reshape(-1, 2)
    good = (status.ravel() == 1) & (status_back.ravel() == 1)
    good &= np.linalg.norm(back.reshape(-1, 2) - corners, axis=1) < 0.3
    E, mask = cv2.findEssentialMat(corners[good], tracked[good], K, cv2.RANSAC, 0.999, 0.3)
    _, R_b_a, t_b_a, _ = cv2.recoverPose(E, corners[good], tracked[good], K, mask=mask)
    T_b_a = np.eye(4)
    T_b_a[:3, :3], T_b_a[:3, 3] = R_b_a, t_b_a.ravel()
    return invert_transform(T_b_a)


def road_normal(frame, rig) -> np.ndarray:
    """Unit normal (optical frame of cam0) of the road in front: the lower third, central quarter columns."""
    disparity = compute_disparity(frame.image_left, frame.image_right)
    points = reproject_image(disparity, rig.cam0, rig.baseline_m)
    height, width = disparity.shape
    road = points[2 * height // 3 :, 3 * width // 8 : 5 * width // 8].reshape(-1, 3)
    road = road[np.all(np.isfinite(road), axis=1) & (road[:, 2] < 30.0)]
    o3d.utility.random.seed(0)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(road.astype(np.float64)))
    (a, b, c, _), _ = cloud.segment_plane(0.03, 3, 500)
    normal = np.array([a, b, c])
    return normal / np.linalg.norm(normal)


def direction_mrad(T_a_b: np.ndarray) -> np.ndarray:
    """Translation direction ``(x/z, y/z)`` of a motion, mrad."""
    t = T_a_b[:3, 3]
    return 1000.0 * t[:2] / t[2]


def error_contributions(estimate: np.ndarray, reference: np.ndarray) -> dict[str, np.ndarray]:
    """The end-point error of first-pose-aligned cam0 poses (N, 4, 4), split by its cause, metres.

    With steps ``T_k = inv(P_k) P_{k+1}`` (rotation ``R_k`` of pose ``k``, step translation ``t_k``), the end
    point is ``sum_k R_k t_k``, so its error is exactly the sum of: "step length" (each estimated step's
    length error along the true step), "step direction" (the rest of the step translation error), both
    rotated by the true ``R_k``, and "rotation" (``(R_k_est - R_k_true) t_k_est``: the accumulated rotation
    error). Each is a vector ``[along, lateral, vertical]`` as in ``kitti_vo.end_point_error_parts``:
    along the reference's start-to-end direction, then the first camera's x (right) and y (down).
    """
    estimate = np.array([invert_transform(estimate[0]) @ T for T in estimate])
    reference = np.array([invert_transform(reference[0]) @ T for T in reference])
    parts = {"step length": np.zeros(3), "step direction": np.zeros(3), "rotation": np.zeros(3)}
    for k in range(len(reference) - 1):
        t_est = (invert_transform(estimate[k]) @ estimate[k + 1])[:3, 3]
        t_true = (invert_transform(reference[k]) @ reference[k + 1])[:3, 3]
        unit = t_true / np.linalg.norm(t_true)
        length_error = (np.linalg.norm(t_est) - np.linalg.norm(t_true)) * unit
        R_true = reference[k, :3, :3]
        parts["step length"] += R_true @ length_error
        parts["step direction"] += R_true @ (t_est - t_true - length_error)
        parts["rotation"] += (estimate[k, :3, :3] - R_true) @ t_est
    direction = reference[-1, :3, 3] / np.linalg.norm(reference[-1, :3, 3])
    split = {}
    for name, error in parts.items():
        along = float(error @ direction)
        rest = error - along * direction
        split[name] = np.array([along, rest[0], rest[1]])
    return split


def print_contributions(name: str, estimate: np.ndarray, reference: np.ndarray) -> None:
    """One line: the drift and :func:`error_contributions` of ``estimate``."""
    parts = error_contributions(estimate, reference)
    text = "; ".join(f"{key} {a:+.3f} {x:+.3f} {y:+.3f}" for key, (a, x, y) in parts.items())
    print(f"{name}: drift {end_point_drift_percent(estimate, reference):.3f} %; {text}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--dataset", type=Path, default=shared_data_dir() / "kitti-seq1")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    dataset = open_dataset(args.dataset)
    frames = list(dataset.stereo_frames())
    truth = np.array(dataset.poses_T_world_cam0())
    K = dataset.rig.cam0.K
    T_body_cam0 = StereoOdometry(dataset.rig).rig.cam0.T_body_cam
    vo = np.array([state.T_world_body @ T_body_cam0 for state in vo_trajectory(dataset)])
    direction, rotation, out_of_road = [], [], []
    rescaled, essential_chain = [np.eye(4)], [np.eye(4)]
    for k in range(len(frames) - 1):
        steps = {
            "truth": invert_transform(truth[k]) @ truth[k + 1],
            "vo": invert_transform(vo[k]) @ vo[k + 1],
            "essential": essential_motion(frames[k].image_left, frames[k + 1].image_left, K),
        }
        truth_dir = direction_mrad(steps["truth"])
        pair = ("essential", "vo")
        direction.append([direction_mrad(steps[name]) - truth_dir for name in pair])
        R_truth = steps["truth"][:3, :3]
        rotation.append(
            [Rotation.from_matrix(R_truth.T @ steps[n][:3, :3]).as_rotvec() for n in ("essential", "vo")]
        )
        normal = road_normal(frames[k], dataset.rig)
        out_of_road.append(
            [
                1000.0 * np.arcsin(normal @ steps[n][:3, 3] / np.linalg.norm(steps[n][:3, 3]))
                for n in ("truth", "vo")
            ]
        )
        for chain, name in ((rescaled, "vo"), (essential_chain, "essential")):
            step = steps[name].copy()
            step[:3, 3] *= np.linalg.norm(steps["truth"][:3, 3]) / np.linalg.norm(step[:3, 3])
            chain.append(chain[-1] @ step)
    direction, rotation, out_of_road = np.array(direction), 1000.0 * np.array(rotation), np.array(out_of_road)
    print(f"{args.dataset.name}: {len(frames)} frames")
    for i, name in enumerate(("5-point essential matrix", "Sylvan VO")):
        x, y = np.median(direction[:, i], axis=0)
        rx, ry, rz = rotation[:, i].sum(axis=0)
        print(
            f"{name:24s} minus truth: translation direction x/z {x:+.2f}, y/z {y:+.2f} mrad (median per "
            f"step); rotation summed over the sequence x {rx:+.1f}, y {ry:+.1f}, z {rz:+.1f} mrad"
        )
    print(
        "motion out of the road plane, mrad (median, mean): truth "
        f"{np.median(out_of_road[:, 0]):+.2f}, {out_of_road[:, 0].mean():+.2f}; Sylvan VO "
        f"{np.median(out_of_road[:, 1]):+.2f}, {out_of_road[:, 1].mean():+.2f}"
    )
    rescaled = np.array(rescaled)
    print(
        f"end-point drift: Sylvan VO {end_point_drift_percent(vo, truth):.3f} %, with every step rescaled to "
        f"the ground-truth length {end_point_drift_percent(rescaled, truth):.3f} %"
    )
    print("end-point error by cause, m (along-track, lateral x, vertical y down):")
    print_contributions("  Sylvan VO", vo, truth)
    print_contributions("  essential matrix, true step lengths", np.array(essential_chain), truth)


if __name__ == "__main__":
    main()
