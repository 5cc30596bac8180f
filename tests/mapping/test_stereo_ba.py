"""Local stereo BA (gtsam) on synthetic scenes with known poses and landmarks."""

from __future__ import annotations

import numpy as np
import pytest

from mapping.frames import invert_transform, make_transform, rotation_from_rpy
from mapping.stereo_ba import KeyframeObservations, LocalStereoBA

K = np.array([[400.0, 0.0, 320.0], [0.0, 400.0, 240.0], [0.0, 0.0, 1.0]])
BASELINE_M = 0.2


def observe(T_world_cam: np.ndarray, points_world: np.ndarray, rng, sigma_px: float) -> np.ndarray:
    T_cam_world = invert_transform(T_world_cam)
    p = points_world @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    u = K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2]
    ur = K[0, 0] * (p[:, 0] - BASELINE_M) / p[:, 2] + K[0, 2]
    v = K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]
    return np.stack([u, ur, v], axis=1) + rng.normal(0.0, sigma_px, (p.shape[0], 3))


def scene(seed: int = 0, n: int = 200):
    rng = np.random.default_rng(seed)
    points = np.c_[rng.uniform(-8, 8, n), rng.uniform(-3, 3, n), rng.uniform(5, 40, n)]
    poses = [make_transform(rotation_from_rpy(0.0, 0.01 * k, 0.0), [0.0, 0.0, 1.0 * k]) for k in range(3)]
    return rng, points, poses


def test_ba_recovers_pose_and_depth_from_noisy_triangulation():
    rng, points, poses = scene()
    sigma = 0.3
    obs = [observe(T, points, rng, sigma) for T in poses]
    # Landmarks as a single pair would triangulate them (from keyframe 0), with its depth noise.
    u, ur, v = obs[0].T
    z = K[0, 0] * BASELINE_M / (u - ur)
    initial = np.c_[(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z]
    ba = LocalStereoBA(K, BASELINE_M, pixel_sigma_px=sigma, huber_px=1.0, max_iterations=20)
    index = np.arange(points.shape[0])
    keyframes = [KeyframeObservations(poses[k], index, obs[k]) for k in range(2)]
    start = poses[2] @ make_transform(rotation_from_rpy(0.01, -0.01, 0.005), [0.05, -0.03, 0.1])
    solution = ba.solve(start, initial, obs[2], keyframes)
    error_t = np.linalg.norm(solution.T_world_cam0[:3, 3] - poses[2][:3, 3])
    assert error_t < 0.02
    # Multi-view refinement shrinks the landmark error well below single-pair triangulation's.
    before = np.median(np.linalg.norm(initial - points, axis=1))
    after = np.median(np.linalg.norm(solution.landmarks_world_m - points, axis=1))
    assert after < 0.6 * before
    assert solution.error_after < solution.error_before
    # The covariance is a real one: positive definite, translation sigma of the order of the error.
    assert np.all(np.linalg.eigvalsh(solution.covariance_6x6) > 0.0)
    sigma_t = np.sqrt(np.diag(solution.covariance_6x6)[3:])
    assert np.all((sigma_t > 1e-4) & (sigma_t < 0.05))
    # The held keyframes are not moved by the solution (the solve returns only the current pose).
    np.testing.assert_allclose(keyframes[0].T_world_cam0, poses[0])


def test_outliers_and_left_only_observations():
    rng, points, poses = scene(seed=1)
    obs = [observe(T, points, rng, 0.2) for T in poses]
    obs[2][:20, :] += 25.0  # gross mismatches in the current frame: the Huber loss must absorb them
    obs[2][20:60, 1] = np.nan  # no right match: a projection factor only
    ba = LocalStereoBA(K, BASELINE_M, pixel_sigma_px=0.2, huber_px=1.0, max_iterations=20)
    index = np.arange(points.shape[0])
    keyframes = [KeyframeObservations(poses[k], index, obs[k]) for k in range(2)]
    solution = ba.solve(poses[2] @ make_transform(np.eye(3), [0.1, 0.0, -0.1]), points, obs[2], keyframes)
    assert np.linalg.norm(solution.T_world_cam0[:3, 3] - poses[2][:3, 3]) < 0.02


def test_solution_and_covariance_are_gtsams():
    # The same graph through gtsam (GenericStereoFactor3D / GenericProjectionFactorCal3_S2 with the same Huber
    # noise, keyframes held by tight priors, LevenbergMarquardtOptimizer then Marginals): the numpy Schur LM
    # reaches the same optimum, cost and marginal, with Huber weights active and left-only observations.
    import gtsam
    from gtsam.symbol_shorthand import L, X

    rng, points, poses = scene(seed=5)
    sigma = 0.3
    obs = [observe(T, points, rng, sigma) for T in poses]
    obs[2][:15] += 3.0  # beyond the Huber threshold
    obs[1][30:60, 1] = np.nan
    obs[2][50:80, 1] = np.nan
    u, ur, v = obs[0].T
    z = K[0, 0] * BASELINE_M / (u - ur)
    initial = np.c_[(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z]
    start = poses[2] @ make_transform(rotation_from_rpy(0.005, 0.0, -0.005), [0.05, 0.0, -0.05])
    index = np.arange(points.shape[0])
    keyframes = [KeyframeObservations(poses[k], index, obs[k]) for k in range(2)]
    solution = LocalStereoBA(K, BASELINE_M, sigma, huber_px=1.0, max_iterations=20).solve(
        start, initial, obs[2], keyframes
    )
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    calibration = gtsam.Cal3_S2Stereo(K[0, 0], K[1, 1], 0.0, K[0, 2], K[1, 2], BASELINE_M)
    mono_calibration = gtsam.Cal3_S2(K[0, 0], K[1, 1], 0.0, K[0, 2], K[1, 2])
    huber = gtsam.noiseModel.mEstimator.Huber.Create(1.0 / sigma)
    stereo_noise = gtsam.noiseModel.Robust.Create(huber, gtsam.noiseModel.Isotropic.Sigma(3, sigma))
    mono_noise = gtsam.noiseModel.Robust.Create(huber, gtsam.noiseModel.Isotropic.Sigma(2, sigma))
    for k, T in enumerate([*poses[:2], start]):
        values.insert(X(k), gtsam.Pose3(T))
        if k < 2:
            graph.add(gtsam.PriorFactorPose3(X(k), gtsam.Pose3(T), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
        for j, (ul, ur, v) in enumerate(obs[k].tolist()):
            if np.isnan(ur):
                pixel = np.array([ul, v])
                graph.add(
                    gtsam.GenericProjectionFactorCal3_S2(pixel, mono_noise, X(k), L(j), mono_calibration)
                )
            else:
                point = gtsam.StereoPoint2(ul, ur, v)
                graph.add(gtsam.GenericStereoFactor3D(point, stereo_noise, X(k), L(j), calibration))
    for j, point in enumerate(initial):
        values.insert(L(j), point)
    assert solution.error_before == pytest.approx(graph.error(values), rel=1e-9)
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(20)
    params.setRelativeErrorTol(1e-4)  # LocalStereoBA's
    params.setAbsoluteErrorTol(1e-6)
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    np.testing.assert_allclose(solution.T_world_cam0, result.atPose3(X(2)).matrix(), atol=1e-6)
    expected_points = np.array([result.atPoint3(L(j)) for j in range(points.shape[0])])
    np.testing.assert_allclose(solution.landmarks_world_m, expected_points, atol=1e-3)
    assert solution.error_after == pytest.approx(graph.error(result), rel=1e-4)
    expected = gtsam.Marginals(graph, result).marginalCovariance(X(2))
    sigmas = np.sqrt(np.diag(expected))
    scale = np.outer(sigmas, sigmas)
    np.testing.assert_allclose(solution.covariance_6x6 / scale, expected / scale, atol=1e-3)


def test_underconstrained_landmark_does_not_raise():
    rng, points, poses = scene(seed=2, n=60)
    obs = observe(poses[1], points, rng, 0.2)
    obs[:, 1] = np.nan  # left only, one view: every landmark's depth is free
    ba = LocalStereoBA(K, BASELINE_M, pixel_sigma_px=0.2, huber_px=1.0)
    solution = ba.solve(poses[1], points, obs, [])
    assert solution.T_world_cam0.shape == (4, 4) and np.all(np.isfinite(solution.T_world_cam0))


def test_motion_only_refine_matches_truth_and_gtsam_covariance():
    import gtsam
    from gtsam.symbol_shorthand import L, X

    from mapping.stereo_ba import refine_pose_motion_only

    rng, points, poses = scene(seed=3)
    sigma = 0.3
    obs = observe(poses[2], points, rng, sigma)[:, [0, 2]]
    obs[:15] += 30.0  # gross outliers: Huber keeps them from dragging the pose
    start = poses[2] @ make_transform(rotation_from_rpy(0.01, -0.02, 0.01), [0.1, -0.05, 0.2])
    solution = refine_pose_motion_only(start, points, obs, K, sigma, huber_px=1.0, iterations=8)
    assert np.linalg.norm(solution.T_world_cam0[:3, 3] - poses[2][:3, 3]) < 0.02
    assert np.median(solution.error_px[15:]) < 2 * sigma
    # Its covariance is gtsam's marginal of the same (un-robust, inlier-only) motion-only problem.
    inliers = np.arange(15, points.shape[0])
    clean = refine_pose_motion_only(
        start, points[inliers], obs[inliers], K, sigma, huber_px=1e6, iterations=8
    )
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    noise = gtsam.noiseModel.Isotropic.Sigma(2, sigma)
    calibration = gtsam.Cal3_S2(K[0, 0], K[1, 1], 0.0, K[0, 2], K[1, 2])
    values.insert(X(0), gtsam.Pose3(clean.T_world_cam0))
    for j in inliers.tolist():
        graph.add(gtsam.GenericProjectionFactorCal3_S2(obs[j], noise, X(0), L(j), calibration))
        graph.add(gtsam.PriorFactorPoint3(L(j), points[j], gtsam.noiseModel.Isotropic.Sigma(3, 1e-8)))
        values.insert(L(j), points[j])
    expected = gtsam.Marginals(graph, values).marginalCovariance(X(0))
    np.testing.assert_allclose(clean.covariance_6x6, expected, rtol=1e-3, atol=1e-12)


def window_scene(seed: int, views: int = 5, n: int = 240):
    """Landmarks each seen by a run of 2-4 consecutive views (as tracks in a keyframe window)."""
    rng = np.random.default_rng(seed)
    points = np.c_[rng.uniform(-8, 8, n), rng.uniform(-3, 3, n), rng.uniform(8, 40, n)]
    poses = np.array(
        [
            make_transform(rotation_from_rpy(0.0, 0.01 * k, 0.003 * k), [0.05 * k, 0.0, 1.0 * k])
            for k in range(views)
        ]
    )
    first = rng.integers(0, views - 1, n)
    length = rng.integers(2, 5, n)
    view_index, landmark_index, obs = [], [], []
    for j in range(n):
        for k in range(first[j], min(views, first[j] + length[j])):
            view_index.append(k)
            landmark_index.append(j)
            obs.append(observe(poses[k], points[j : j + 1], rng, 0.3)[0])
    return rng, points, poses, np.array(view_index), np.array(landmark_index), np.array(obs)


def test_window_ba_solution_and_covariance_are_gtsams():
    # The joint window (first view held, four free) through gtsam with the same Huber noise, the held view by
    # a tight prior, LM then Marginals: the numpy Schur LM reaches the same optimum, cost and joint marginal.
    import gtsam
    from gtsam.symbol_shorthand import L, X

    from mapping.stereo_ba import WindowStereoBA

    sigma = 0.3
    rng, points, poses, views, rows, obs = window_scene(seed=7)
    obs[:12] += 3.0  # beyond the Huber threshold
    obs[40:90, 1] = np.nan  # left only
    # Landmarks from their first view's pair (depth noise), free poses perturbed.
    initial = points + rng.normal(0.0, 0.2, points.shape)
    start = poses.copy()
    for k in range(1, poses.shape[0]):
        start[k] = poses[k] @ make_transform(rotation_from_rpy(0.004, -0.003, 0.002), [0.04, -0.02, 0.05])
    free = np.arange(poses.shape[0]) > 0
    ba = WindowStereoBA(K, BASELINE_M, sigma, huber_px=1.0, max_iterations=30)
    solution = ba.solve(start, free, initial, views, rows, obs)

    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    calibration = gtsam.Cal3_S2Stereo(K[0, 0], K[1, 1], 0.0, K[0, 2], K[1, 2], BASELINE_M)
    mono_calibration = gtsam.Cal3_S2(K[0, 0], K[1, 1], 0.0, K[0, 2], K[1, 2])
    huber = gtsam.noiseModel.mEstimator.Huber.Create(1.0 / sigma)
    stereo_noise = gtsam.noiseModel.Robust.Create(huber, gtsam.noiseModel.Isotropic.Sigma(3, sigma))
    mono_noise = gtsam.noiseModel.Robust.Create(huber, gtsam.noiseModel.Isotropic.Sigma(2, sigma))
    for k, T in enumerate(start):
        values.insert(X(k), gtsam.Pose3(T))
    graph.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(start[0]), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
    for k, j, (ul, ur, v) in zip(views.tolist(), rows.tolist(), obs.tolist(), strict=True):
        if np.isnan(ur):
            pixel = np.array([ul, v])
            graph.add(gtsam.GenericProjectionFactorCal3_S2(pixel, mono_noise, X(k), L(j), mono_calibration))
        else:
            graph.add(
                gtsam.GenericStereoFactor3D(
                    gtsam.StereoPoint2(ul, ur, v), stereo_noise, X(k), L(j), calibration
                )
            )
    for j, point in enumerate(initial):
        values.insert(L(j), point)
    assert solution.error_before == pytest.approx(graph.error(values), rel=1e-9)
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(30)
    params.setRelativeErrorTol(1e-4)
    params.setAbsoluteErrorTol(1e-6)
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    for k in range(poses.shape[0]):
        np.testing.assert_allclose(solution.T_world_cam0[k], result.atPose3(X(k)).matrix(), atol=1e-5)
    expected_points = np.array([result.atPoint3(L(j)) for j in range(points.shape[0])])
    np.testing.assert_allclose(solution.landmarks_world_m, expected_points, atol=2e-3)
    assert solution.error_after == pytest.approx(graph.error(result), rel=1e-4)
    # Against the truth: the free poses land within centimetres (they started 5-7 cm off).
    for k in range(1, poses.shape[0]):
        assert np.linalg.norm(solution.T_world_cam0[k][:3, 3] - poses[k][:3, 3]) < 0.03
    keys = gtsam.KeyVector([X(k) for k in range(1, poses.shape[0])])
    expected = gtsam.Marginals(graph, result).jointMarginalCovariance(keys).fullMatrix()
    sigmas = np.sqrt(np.diag(expected))
    scale = np.outer(sigmas, sigmas)
    np.testing.assert_allclose(solution.covariance / scale, expected / scale, atol=2e-3)


def test_window_ba_refuses_bad_input_and_survives_an_unconstrained_view():
    from mapping.stereo_ba import WindowStereoBA

    _, points, poses, views, rows, obs = window_scene(seed=8, views=3)
    ba = WindowStereoBA(K, BASELINE_M, 0.3, huber_px=1.0)
    with pytest.raises(ValueError, match="held"):
        ba.solve(poses, np.ones(3, bool), points, views, rows, obs)
    with pytest.raises(ValueError, match="range"):
        ba.solve(poses, np.array([False, True, True]), points, views, rows + points.shape[0], obs)
    # A free view that sees nothing: the damping keeps the step defined; that view stays where it was, the
    # others stay within centimetres of the truth, and nothing raises.
    extra = np.concatenate([poses, poses[-1:] @ make_transform(np.eye(3), [0.3, 0.0, 0.0])])
    solution = ba.solve(extra, np.array([False, True, True, True]), points, views, rows, obs)
    np.testing.assert_allclose(solution.T_world_cam0[3], extra[3])
    assert np.all(np.isfinite(solution.T_world_cam0))
    for k in (1, 2):
        assert np.linalg.norm(solution.T_world_cam0[k][:3, 3] - poses[k][:3, 3]) < 0.03
