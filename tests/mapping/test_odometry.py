"""Stereo VO front end: real KITTI and EuRoC frames, a simulated flight against ground truth, bad input."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from mapping.datasets import open_dataset
from mapping.evaluation import absolute_trajectory_error, end_point_drift_percent, path_length_m
from mapping.frames import invert_transform, so3_log
from mapping.messages import StereoFrame
from mapping.odometry import StereoOdometry, VoConfig, VoResult, VoStatus


@pytest.fixture(scope="module")
def kitti(shared_data):
    dataset = open_dataset(shared_data / "kitti-seq1")
    return dataset, list(dataset.stereo_frames())


def run_vo(rig, frames) -> tuple[list[VoResult], np.ndarray]:
    odometry = StereoOdometry(rig)
    results, poses = [], []
    for frame in frames:
        results.append(odometry.process(frame))
        poses.append(odometry.T_world_cam0)
    return results, np.array(poses)


@pytest.mark.data
def test_kitti_drift_and_interface(kitti):
    dataset, frames = kitti
    results, poses = run_vo(dataset.rig, frames)
    reference = np.array(dataset.poses_T_world_cam0())
    assert all(r.status is VoStatus.OK for r in results)
    drift = end_point_drift_percent(poses, reference)
    # Regression bound (0.53 % measured with the NCC right matches, 0.82 % before them); the target
    # (0.4 %) is tracked by bench/kitti_vo.py.
    assert drift < 0.75, f"end-point drift {drift:.2f} % of {path_length_m(reference):.0f} m"
    assert absolute_trajectory_error(poses, reference, "se3").translation_m.rmse < 0.3
    for result in results[1:]:
        assert result.num_inliers >= 100 and result.num_tracked >= result.num_inliers
        assert result.keyframe_t_ns < result.t_ns and result.median_parallax_px > 0.0
        assert np.all(np.linalg.eigvalsh(result.covariance_6x6) > 0.0)
        np.testing.assert_allclose(result.covariance_6x6, result.covariance_6x6.T)
    # The motions chain: a keyframe's pose times the next results' motions gives the accumulated pose.
    keyframe_poses = {results[0].t_ns: poses[0]}
    for result, pose in zip(results[1:], poses[1:], strict=True):
        np.testing.assert_allclose(
            keyframe_poses[result.keyframe_t_ns] @ result.T_prev_curr_cam0, pose, atol=1e-9
        )
        if result.is_keyframe:
            keyframe_poses[result.t_ns] = pose
    # Translation sigma is centimetres, not metres or micrometres.
    sigma_m = np.sqrt(np.diag(results[5].covariance_6x6)[3:])
    assert np.all((sigma_m > 1e-4) & (sigma_m < 0.1))


@pytest.mark.data
def test_euroc_hover_is_near_zero_motion(shared_data):
    dataset = open_dataset(shared_data / "euroc-v101-micro")
    results, poses = run_vo(dataset.rig, list(dataset.stereo_frames()))
    assert all(r.status is VoStatus.OK for r in results)
    # Ground truth moves ~2 mm over these frames (the raw rig is rectified inside).
    assert np.max(np.linalg.norm(poses[:, :3, 3], axis=1)) < 0.01
    assert max(np.linalg.norm(so3_log(T[:3, :3])) for T in poses) < np.radians(0.3)


@pytest.fixture(scope="module")
def simulated_flight():
    """A 6 s flight at 3 m/s, 6 m up, 320x240 stereo: (rig, frames, T_world_body at each frame)."""
    from mapping.messages import VelocitySetpoint
    from sim.controller import PositionSetpoint
    from sim.scenario import load_scenario
    from sim.simulator import Simulator

    scenario = load_scenario(seed=3)
    camera = scenario.camera.model_copy(update={"width_px": 320, "height_px": 240})
    scenario = scenario.model_copy(update={"camera": camera})
    frames, truth = [], []
    with Simulator(scenario) as simulator:
        start = simulator.state.position_world_m.copy()
        simulator.set_setpoint(PositionSetpoint(start + [0.0, 0.0, 6.0], 0.0))
        simulator.run(5.0)
        simulator.set_setpoint(VelocitySetpoint(np.array([3.0, 0.5, 0.0])))
        for _ in range(round(6.0 / simulator.dt_s)):
            before = simulator.ground_truth()
            for message in simulator.step():
                if isinstance(message, StereoFrame):
                    assert message.t_ns == before.t_ns
                    frames.append(message)
                    truth.append(before.T_world_body)
        rig = simulator.camera.rig
    return rig, frames, np.array(truth)


@pytest.mark.sim
def test_simulated_flight_against_ground_truth(simulated_flight):
    rig, frames, truth = simulated_flight
    odometry = StereoOdometry(rig)
    T_body_cam0 = rig.cam0.T_body_cam
    odometry.set_initial_pose(truth[0] @ T_body_cam0)
    estimate = []
    for frame in frames:
        result = odometry.process(frame)
        assert result.status is not VoStatus.LOST
        estimate.append(odometry.T_world_cam0 @ invert_transform(T_body_cam0))
    estimate = np.array(estimate)
    length = path_length_m(truth)
    assert length > 15.0
    ate = absolute_trajectory_error(estimate, truth, "first").translation_m
    # Regression bound: 0.057 m over 16.3 m measured (0.13 m before the NCC right matches, 0.55 m before the
    # local stereo BA; the rendered rig's depths and time stamps agree with the simulator's ground truth).
    assert ate.rmse < 0.01 * length, f"ATE {ate.rmse:.2f} m over {length:.0f} m"


@pytest.mark.sim
def test_low_survey_flight_tracks_throughout():
    """The survey flies low among the trees (3 m above the terrain, following it): 320x240 VO must track
    every frame, through the hover-to-forward pitch, and stay close to ground truth."""
    from mapping.messages import VelocitySetpoint
    from sim.controller import PositionSetpoint
    from sim.scenario import load_scenario
    from sim.simulator import Simulator

    scenario = load_scenario(seed=3)
    camera = scenario.camera.model_copy(update={"width_px": 320, "height_px": 240})
    scenario = scenario.model_copy(update={"camera": camera})
    frames, truth, heights = [], [], []
    with Simulator(scenario) as simulator:
        simulator.set_setpoint(PositionSetpoint(simulator.state.position_world_m + [0.0, 0.0, 3.0], 0.0))
        simulator.run(3.0)
        for _ in range(round(5.0 / simulator.dt_s)):
            climb_mps = np.clip(1.5 * (3.0 - simulator.height_above_ground_m()), -1.5, 1.5)
            simulator.set_setpoint(VelocitySetpoint(np.array([3.0, 0.5, climb_mps])))
            before = simulator.ground_truth()
            for message in simulator.step():
                if isinstance(message, StereoFrame):
                    frames.append(message)
                    truth.append(before.T_world_body)
                    heights.append(simulator.height_above_ground_m())
        rig = simulator.camera.rig
    assert 2.0 < min(heights) and max(heights) < 4.0
    odometry = StereoOdometry(rig)
    T_body_cam0 = rig.cam0.T_body_cam
    odometry.set_initial_pose(truth[0] @ T_body_cam0)
    estimate = []
    for frame in frames:
        assert odometry.process(frame).status is not VoStatus.LOST
        estimate.append(odometry.T_world_cam0 @ invert_transform(T_body_cam0))
    length = path_length_m(np.array(truth))
    ate = absolute_trajectory_error(np.array(estimate), np.array(truth), "first").translation_m
    assert length > 12.0
    # Regression bound: 0.031 m over 13.7 m measured (NCC right matches, wide-search retry).
    assert ate.rmse < 0.01 * length, f"ATE {ate.rmse:.2f} m over {length:.0f} m"


# ------------------------------------------------------------------------------------------- bad input
@pytest.mark.data
def test_bad_frames_degrade_and_recover(kitti):
    dataset, frames = kitti
    odometry = StereoOdometry(dataset.rig)
    for frame in frames[:3]:
        assert odometry.process(frame).status is VoStatus.OK
    before = odometry.T_world_cam0
    shape = frames[0].image_left.shape
    t_ns = frames[3].t_ns
    black = StereoFrame(t_ns, np.zeros(shape, np.uint8), np.zeros(shape, np.uint8))
    saturated = StereoFrame(t_ns + 1, np.full(shape, 255, np.uint8), np.full(shape, 255, np.uint8))
    for bad in (black, saturated):
        result = odometry.process(bad)
        assert result.status is VoStatus.LOST and not result.is_keyframe
        assert np.all(np.diag(result.covariance_6x6) >= 1.0)
    # The next good frame tracks from the last good one, and the pose keeps going forward (KITTI z).
    result = odometry.process(frames[4])
    assert result.status is VoStatus.OK
    forward = (invert_transform(before) @ odometry.T_world_cam0)[2, 3]
    assert forward == pytest.approx(2 * 1.2, abs=0.5)
    assert odometry.counts[VoStatus.LOST] == 2


@pytest.mark.data
def test_identical_and_dropped_frames(kitti):
    dataset, frames = kitti
    odometry = StereoOdometry(dataset.rig)
    odometry.process(frames[0])
    repeat = StereoFrame(frames[0].t_ns + 100_000_000, frames[0].image_left, frames[0].image_right)
    result = odometry.process(repeat)
    assert result.status is VoStatus.OK
    assert np.linalg.norm(result.T_prev_curr_cam0[:3, 3]) < 0.01
    # Frames 2 and 3 dropped: a 0.3 s gap (3.6 m of driving); still tracked (maybe FEW_FEATURES).
    odometry = StereoOdometry(dataset.rig)
    results = [odometry.process(frames[i]) for i in (0, 1, 4, 5)]
    assert all(r.status is not VoStatus.LOST for r in results) and results[-1].status is VoStatus.OK
    reference = np.array(dataset.poses_T_world_cam0())
    assert np.linalg.norm(odometry.T_world_cam0[:3, 3] - reference[5, :3, 3]) < 0.2
    # A 1 s gap (12 m): no crash; when LOST a new keyframe starts there; the next frame is tracked.
    results = [odometry.process(frames[i]) for i in (15, 16)]
    assert results[1].status is not VoStatus.LOST
    if results[0].status is VoStatus.LOST:
        assert results[0].is_keyframe and results[1].keyframe_t_ns == frames[15].t_ns


def test_shape_mismatch_and_colour_input():
    from mapping.calibration import PinholeCamera, StereoRig
    from mapping.datasets.kitti import T_BODY_CAM0
    from mapping.frames import make_transform

    cam0 = PinholeCamera(320, 240, 300.0, 300.0, 160.0, 120.0, np.zeros(4), T_BODY_CAM0)
    cam1 = PinholeCamera(
        320,
        240,
        300.0,
        300.0,
        160.0,
        120.0,
        np.zeros(4),
        T_BODY_CAM0 @ make_transform(np.eye(3), [0.1, 0, 0]),
    )
    odometry = StereoOdometry(StereoRig(cam0, cam1))
    with pytest.raises(ValueError, match="does not match the rig"):
        odometry.process(StereoFrame(0, np.zeros((480, 640), np.uint8), np.zeros((480, 640), np.uint8)))
    rng = np.random.default_rng(0)
    texture = np.kron(rng.integers(0, 255, (120, 165, 3), dtype=np.uint8), np.ones((2, 2, 1), np.uint8))
    frame = StereoFrame(0, texture[:, :320], texture[:, 10:])  # a textured wall 3 m away: disparity 10 px
    result = odometry.process(frame)
    assert result.is_keyframe and result.status is not VoStatus.LOST
    with pytest.raises(ValueError, match="uint8 or uint16"):
        odometry.process(
            StereoFrame(1, texture[:, 10:].astype(np.float32), texture[:, :320].astype(np.float32))
        )


@pytest.mark.data
def test_sharp_pitch_is_recovered_not_lost(kitti):
    """A sudden 8 deg pitch between two frames (the take-off transition) defeats the constant-motion guess;
    the wide-search retry must still track it, with the true rotation, instead of reporting LOST."""
    from mapping.frames import make_transform, rotation_from_rpy

    dataset, frames = kitti
    K = dataset.rig.cam0.K
    R_extra = rotation_from_rpy(np.radians(8.0), 0.0, 0.0)  # about the optical x axis: a pitch
    H = K @ R_extra.T @ np.linalg.inv(K)  # pixels of the rotated camera (pure rotation about cam0)
    shape = frames[0].image_left.shape[::-1]

    def pitched(frame):
        warp = lambda image: cv2.warpPerspective(image, H, shape, flags=cv2.INTER_LINEAR)  # noqa: E731
        return StereoFrame(frame.t_ns, warp(frame.image_left), warp(frame.image_right))

    odometry = StereoOdometry(dataset.rig)
    reference = np.array(dataset.poses_T_world_cam0())
    for i in range(3):
        assert odometry.process(frames[i]).status is VoStatus.OK
    result = odometry.process(pitched(frames[3]))
    assert result.status is not VoStatus.LOST
    assert odometry.recoveries >= 1  # the ordinary path failed and the retry tracked it
    truth = reference[3] @ make_transform(R_extra, np.zeros(3))
    error = invert_transform(truth) @ odometry.T_world_cam0
    assert np.degrees(np.linalg.norm(so3_log(error[:3, :3]))) < 0.3
    assert np.linalg.norm(error[:3, 3]) < 0.1
    # The next frame, still pitched, tracks normally from there.
    assert odometry.process(pitched(frames[4])).status is VoStatus.OK
    error = invert_transform(reference[4] @ make_transform(R_extra, np.zeros(3))) @ odometry.T_world_cam0
    assert np.linalg.norm(error[:3, 3]) < 0.15


def test_ncc_refinement_recovers_subpixel_disparity_despite_gain():
    from mapping.features import refine_disparity_ncc

    rng = np.random.default_rng(4)
    texture = cv2.GaussianBlur(rng.uniform(0, 255, (240, 320)).astype(np.float32), (0, 0), 1.5)
    texture = cv2.normalize(texture, None, 0, 255, cv2.NORM_MINMAX)
    left = texture.astype(np.uint8)
    true_disparity = 7.3
    shift = np.float32([[1, 0, -true_disparity], [0, 1, 0]])
    right = cv2.warpAffine(texture, shift, (320, 240), flags=cv2.INTER_CUBIC)
    right = np.clip(0.8 * right + 25.0, 0, 255).astype(np.uint8)  # another camera's gain and offset
    points = np.stack(np.meshgrid(np.arange(30, 290, 13.3), np.arange(20, 220, 11.7)), -1).reshape(-1, 2)
    points = points.astype(np.float32)
    initial = np.full(points.shape[0], 8.0, np.float32)  # a KLT-like start 0.7 px off
    disparity, score = refine_disparity_ncc(left, right, points, initial)
    assert np.all(score > 0.9)
    error = disparity - true_disparity
    # Unbiased (the point of the refinement) and sub-pixel: parabola fits lock a little to the pixel grid.
    assert abs(np.median(error)) < 0.03 and np.percentile(np.abs(error), 90) < 0.15
    # Started 5.7 px off, the true match is outside the +-2 px search: nearly every answer is "best on the
    # edge of the range" (-1) or below the odometry's score gate (0.5).
    _, far_score = refine_disparity_ncc(left, right, points, initial + 5.0)
    assert np.mean(far_score == -1.0) > 0.8 and np.mean(far_score < 0.5) > 0.97


def test_rotation_prior_tracks_a_sharp_pitch_without_the_retry(kitti):
    """With the gyro's rotation as a prior, a sudden 8 deg pitch is tracked on the ordinary path (KLT seeded
    at the landmarks' predicted pixels, PnP from the predicted pose): no wide-search retry, the true pose; a
    malformed prior is ignored, not fatal."""
    from mapping.frames import make_transform, rotation_from_rpy

    dataset, frames = kitti
    K = dataset.rig.cam0.K
    R_extra = rotation_from_rpy(np.radians(8.0), 0.0, 0.0)
    H = K @ R_extra.T @ np.linalg.inv(K)
    shape = frames[0].image_left.shape[::-1]

    def pitched(frame):
        warp = lambda image: cv2.warpPerspective(image, H, shape, flags=cv2.INTER_LINEAR)  # noqa: E731
        return StereoFrame(frame.t_ns, warp(frame.image_left), warp(frame.image_right))

    reference = np.array(dataset.poses_T_world_cam0())
    odometry = StereoOdometry(dataset.rig)
    assert odometry.accepts_rotation_prior
    for i in range(3):
        prior = None if i == 0 else (invert_transform(reference[i - 1]) @ reference[i])[:3, :3]
        assert odometry.process(frames[i], R_prev_curr_cam0_prior=prior).status is VoStatus.OK
    prior = (invert_transform(reference[2]) @ reference[3])[:3, :3] @ R_extra
    result = odometry.process(pitched(frames[3]), R_prev_curr_cam0_prior=prior)
    assert result.status is VoStatus.OK and odometry.recoveries == 0
    truth = reference[3] @ make_transform(R_extra, np.zeros(3))
    error = invert_transform(truth) @ odometry.T_world_cam0
    # 0.31 deg measured, as the retry path gives on the same warped pair (0.30): the warp's, not the prior's
    assert np.degrees(np.linalg.norm(so3_log(error[:3, :3]))) < 0.35
    assert np.linalg.norm(error[:3, 3]) < 0.1
    assert odometry.prior_frames == 3
    # A non-rotation prior is ignored (constant-velocity prediction), and tracking goes on.
    bad = np.full((3, 3), np.nan)
    assert odometry.process(pitched(frames[4]), R_prev_curr_cam0_prior=bad).status is VoStatus.OK


def test_far_points_are_kept_when_near_ones_are_scarce():
    """A scene whose texture is all beyond max_depth_baselines still gets a keyframe (far points admitted),
    with depths from z = f B / d; with far_points_below=0 it has none."""
    from mapping.calibration import PinholeCamera, StereoRig
    from mapping.frames import make_transform
    from mapping.odometry import VoConfig

    rng = np.random.default_rng(3)
    f, B, width, height = 160.0, 0.12, 320, 240
    cam0 = PinholeCamera(width, height, f, f, width / 2, height / 2)
    cam1 = PinholeCamera(
        width, height, f, f, width / 2, height / 2, T_body_cam=make_transform(np.eye(3), [B, 0, 0])
    )
    rig = StereoRig(cam0, cam1)
    depth_m = 12.0  # 100 baselines: beyond the near limit (60), within the far one (150)
    shift = round(f * B / depth_m)  # 1.6 -> 2 px
    texture = cv2.GaussianBlur(rng.integers(0, 255, (height, width + 8)).astype(np.uint8), (3, 3), 0)
    left = texture[:, 4 : 4 + width].copy()
    right = texture[:, 4 + shift : 4 + shift + width].copy()
    frame = StereoFrame(0, left, right)
    scarce = StereoOdometry(rig).process(frame)
    assert scarce.num_inliers >= 100
    strict = StereoOdometry(rig, VoConfig(far_points_below=0)).process(frame)
    assert strict.num_inliers < 15


def vo_ate_m(dataset, frames, config: VoConfig) -> float:
    """ATE (SE3 alignment of body positions, rmse) of VO over ``frames``, as ``sylvan replay`` scores it."""
    from mapping.evaluation import evaluate
    from mapping.messages import NavState

    odometry = StereoOdometry(dataset.rig, config)
    odometry.set_initial_pose(odometry.rig.cam0.T_body_cam)  # world = the first body pose, as the replay
    T_cam0_body = invert_transform(odometry.rig.cam0.T_body_cam)
    states = []
    for frame in frames:
        odometry.process(frame)
        T_world_body = odometry.T_world_cam0 @ T_cam0_body
        states.append(NavState(t_ns=frame.t_ns, T_world_body=T_world_body, velocity_world_mps=np.zeros(3)))
    return evaluate(states, dataset.ground_truth()).ate_se3.translation_m.rmse


@pytest.mark.data
def test_joint_window_ba_beats_held_keyframes_on_real_data(kitti, shared_data):
    # The joint window (4 keyframes, the oldest held, tracks re-found from their first keyframe) against the
    # front end that held every keyframe and refined only the current pose (``VoConfig(ba_joint=False,
    # anchor_tracks=False, ba_window_keyframes=2)``; by the same function: KITTI 49.8 mm, EuRoC 4.08 mm; the
    # bounds are below them). On KITTI's 51 frames one
    # run's ATE moves by several millimetres with any change of rounding, so the mean over three starting
    # frames is bounded (measured 34-36 mm); the EuRoC MH_01 clip from its start (measured 3.47 mm).
    dataset, frames = kitti
    joint = np.mean([vo_ate_m(dataset, frames[start:], VoConfig()) for start in (0, 2, 4)])
    assert joint < 0.042, f"KITTI ATE {joint:.4f} m, mean of three starts"
    source = shared_data / "euroc-mh01-7s"
    euroc = open_dataset(source, ground_truth_tum=source / "groundtruth_tum.txt")
    joint = vo_ate_m(euroc, list(euroc.stereo_frames()), VoConfig())
    assert joint < 0.0040, f"EuRoC ATE {joint:.5f} m"


@pytest.mark.data
def test_window_ba_moves_past_keyframes_and_reports_a_consistent_chain(kitti):
    dataset, frames = kitti
    odometry = StereoOdometry(dataset.rig)
    reported = {}
    for frame in frames[:12]:
        result = odometry.process(frame)
        assert result.status is VoStatus.OK
        reported[frame.t_ns] = odometry.T_world_cam0
    # The keyframes in the window were moved by later BAs (and the next frames tracked against the moved
    # poses), while each keeps the pose reported for it, from which the later motions are chained.
    window = list(odometry._window)
    assert len(window) == odometry.config.ba_window_keyframes
    moved = [np.linalg.norm(k.T_world_cam0[:3, 3] - reported[k.t_ns][:3, 3]) for k in window[:-1]]
    assert max(moved) > 1e-4 and max(moved) < 0.05
    for keyframe in window:
        np.testing.assert_allclose(keyframe.T_world_cam0_reported, reported[keyframe.t_ns])


@pytest.mark.data
def test_refused_window_ba_falls_back_to_the_held_window(kitti, caplog):
    # Limits no correction can meet: every window BA is refused (logged), and the current pose is refined
    # against the held window instead; tracking goes on as before.
    dataset, frames = kitti
    strict = VoConfig(window_max_correction_m=1e-9)
    odometry = StereoOdometry(dataset.rig, strict)
    reference = np.array(dataset.poses_T_world_cam0())
    with caplog.at_level("WARNING", logger="mapping.odometry"):
        results = [odometry.process(frame) for frame in frames[:10]]
    assert all(r.status is VoStatus.OK for r in results)
    assert odometry.window_refusals >= 7 and "window BA refused" in caplog.text
    assert np.linalg.norm(odometry.T_world_cam0[:3, 3] - reference[9, :3, 3]) < 0.3


@pytest.mark.data
def test_a_corrupt_right_image_on_a_keyframe_makes_no_jump(kitti):
    # One pair with its right image shifted by 6 px (a rig glitch: every disparity wrong by 6 px) at a
    # keyframe: the stereo checks and the robust window BA keep it from moving the trajectory.
    dataset, frames = kitti
    reference = np.array(dataset.poses_T_world_cam0())

    def errors_m(glitch: bool) -> np.ndarray:
        odometry = StereoOdometry(dataset.rig)
        errors = []
        for i, frame in enumerate(frames[:14]):
            if glitch and i == 6:
                frame = StereoFrame(frame.t_ns, frame.image_left, np.roll(frame.image_right, 6, axis=1))
            assert odometry.process(frame).status is not VoStatus.LOST
            errors.append(np.linalg.norm(odometry.T_world_cam0[:3, 3] - reference[i, :3, 3]))
        return np.array(errors)

    clean, glitched = errors_m(False), errors_m(True)
    assert np.max(np.abs(glitched - clean)) < 0.1, f"{glitched.round(3)} vs {clean.round(3)}"
