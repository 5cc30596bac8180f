"""The pose-graph back end: published graphs, wrong loops, bad input, the worker thread."""

from __future__ import annotations

import threading

import gtsam
import numpy as np
import pytest

from mapping.errors import EstimationError
from mapping.pose_graph import PoseGraph, PoseGraphInputError
from mapping.pose_graph_batch import (
    add_wrong_loops,
    aligned_position_rmse,
    anchored,
    fly_survey,
    optimize_lm,
    position_rmse,
    read_g2o,
    replay_isam2,
    robustify_loops,
    simulate_survey,
    truth_values,
)
from mapping.pose_graph_worker import PoseGraphTimeoutError, PoseGraphWorker

ODOMETRY_COV = np.diag([1e-6] * 3 + [4e-4] * 3)


def _step(x_m: float = 1.0, yaw_rad: float = 0.0) -> np.ndarray:
    return gtsam.Pose3(gtsam.Rot3.Yaw(yaw_rad), np.array([x_m, 0.0, 0.0])).matrix()


@pytest.fixture(scope="module")
def graphs_dir(shared_data):
    return shared_data / "pose-graphs"


# ---- published graphs -------------------------------------------------------------------------------


@pytest.mark.data
@pytest.mark.parametrize(
    ("name", "is_3d", "min_drop", "final_error"),
    [("intel.g2o", False, 2.0, 273.23), ("parking-garage.g2o", True, 1e4, 0.6342)],
)
def test_real_graph_batch_optimum(graphs_dir, name, is_3d, min_drop, final_error):
    graph, initial = read_g2o(graphs_dir / name, is_3d)
    graph = anchored(graph, initial, is_3d)
    batch = optimize_lm(graph, initial)
    assert batch.initial_error / batch.final_error > min_drop
    assert batch.final_error == pytest.approx(final_error, rel=1e-3)  # pinned gtsam 4.3 LM optimum


@pytest.mark.data
@pytest.mark.parametrize(
    ("name", "is_3d"),
    [("intel.g2o", False), pytest.param("parking-garage.g2o", True, marks=pytest.mark.slow)],
)
def test_real_graph_reaches_the_batch_optimum_incrementally(graphs_dir, name, is_3d):
    graph, initial = read_g2o(graphs_dir / name, is_3d)
    graph = anchored(graph, initial, is_3d)
    batch = optimize_lm(graph, initial)
    incremental, _ = replay_isam2(graph, initial)
    assert graph.error(incremental) == pytest.approx(batch.final_error, rel=0.02)
    assert aligned_position_rmse(incremental, batch.values) < 0.05


@pytest.mark.data
def test_manhattan_with_ten_percent_wrong_loops_needs_the_kernel(graphs_dir):
    graph, initial = read_g2o(graphs_dir / "manhattanOlson3500.g2o", False)
    graph = anchored(graph, initial, False)
    clean = optimize_lm(graph, initial)
    assert clean.initial_error / clean.final_error > 100
    corrupted, pairs = add_wrong_loops(graph, initial, 0.1, np.random.default_rng(0))
    assert len(pairs) > 150
    robust = optimize_lm(robustify_loops(corrupted, "geman_mcclure", 3.0), initial)
    assert position_rmse(robust.values, clean.values) < 0.2
    plain = optimize_lm(corrupted, initial, max_iterations=20)
    assert position_rmse(plain.values, clean.values) > 5.0


@pytest.mark.slow
def test_sphere2500_against_its_ground_truth():
    graph, initial = read_g2o(gtsam.findExampleDataFile("sphere2500.txt"), True)
    _, truth = read_g2o(gtsam.findExampleDataFile("sphere2500_groundtruth.txt"), True)
    graph = anchored(graph, initial, True)
    batch = optimize_lm(graph, initial)
    assert batch.initial_error / batch.final_error > 1e3
    before, after = aligned_position_rmse(initial, truth), aligned_position_rmse(batch.values, truth)
    assert after < 0.2 * before


# ---- simulated survey: incremental, outliers -------------------------------------------------------


def test_isam2_survey_matches_batch_and_kernel_refuses_wrong_loops():
    survey = simulate_survey(400, seed=1, loop_every=5)
    clean = PoseGraph(kernel="none")
    fly_survey(clean, survey)
    robust = PoseGraph()
    wrong = set(fly_survey(robust, survey, wrong_fraction=0.1, seed=2))
    assert len(wrong) == 4
    assert position_rmse(robust.values, robust.optimize_batch()) < 0.05
    assert position_rmse(robust.values, clean.values) < 0.5
    checks = robust.loop_checks()
    assert {(c.key_from, c.key_to) for c in checks if c.refused} == wrong
    assert all(c.weight < 0.1 for c in checks if c.refused)
    plain = PoseGraph(kernel="none")
    fly_survey(plain, survey, wrong_fraction=0.1, seed=2)
    assert position_rmse(plain.values, clean.values) > 5.0
    # Loops shrink the drift against the truth compared with odometry alone.
    truth = truth_values(survey)
    dead_reckoning = PoseGraph()
    fly_survey(dead_reckoning, simulate_survey(400, seed=1, loop_every=10**6))
    assert position_rmse(clean.values, truth) < position_rmse(dead_reckoning.values, truth)


def test_gps_priors_pull_the_graph_to_world_positions():
    graph = PoseGraph()
    graph.add_first(0, np.eye(4), np.diag([1e-2] * 3 + [1e4] * 3))  # a loose position: GPS sets it
    for key in range(1, 10):
        graph.add_odometry(key - 1, key, _step(), ODOMETRY_COV)
    for key in range(10):
        graph.add_gps(key, np.array([100.0 + key, 50.0, 30.0]), 0.5)
    assert graph.update()
    assert graph.poses_world_body()[9][:3, 3] == pytest.approx([109.0, 50.0, 30.0], abs=0.05)


# ---- bad input ----------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("transform", "covariance"),
    [
        (np.full((4, 4), np.nan), ODOMETRY_COV),
        (_step() * 2.0, ODOMETRY_COV),
        (_step(), np.full((6, 6), np.inf)),
        (_step(), -ODOMETRY_COV),
        (_step(), np.eye(3)),
    ],
)
def test_non_finite_or_invalid_measurements_are_refused(transform, covariance):
    graph = PoseGraph()
    graph.add_first(0, np.eye(4), ODOMETRY_COV)
    with pytest.raises(PoseGraphInputError):
        graph.add_odometry(0, 1, transform, covariance)
    with pytest.raises(ValueError):  # also the builtin a caller expects
        graph.add_loop(0, 0, transform, covariance)
    # A loop between two keyframes the graph holds is refused for its measurement too.
    graph.add_odometry(0, 1, _step(), ODOMETRY_COV)
    with pytest.raises(PoseGraphInputError):
        graph.add_loop(0, 1, transform, covariance)
    with pytest.raises(PoseGraphInputError):
        graph.add_gps(0, np.array([0.0, np.nan, 0.0]), 1.0)
    with pytest.raises(PoseGraphInputError):
        graph.add_gps(0, np.zeros(3), [1.0, 0.0])
    assert graph.keys == {0, 1}


def test_loop_to_an_unknown_keyframe_is_refused():
    graph = PoseGraph()
    graph.add_first(0, np.eye(4), ODOMETRY_COV)
    graph.add_odometry(0, 1, _step(), ODOMETRY_COV)
    with pytest.raises(PoseGraphInputError, match="unknown keyframe 7"):
        graph.add_loop(7, 1, _step(), ODOMETRY_COV)


def test_indeterminate_system_is_refused_and_dropped():
    graph = PoseGraph()
    graph.add_first(0, np.eye(4), np.eye(6) * 1e2)  # roll about the line below is left to a 10 rad prior
    for key in range(1, 10):
        graph.add_odometry(key - 1, key, _step(), ODOMETRY_COV)
        graph.add_gps(key, np.array([float(key), 0.0, 0.0]), 0.5)  # collinear fixes do not fix the roll
    assert not graph.update()  # gtsam: "Indeterminate linear system"
    assert graph.keys == set() and graph.values.size() == 0


def test_failed_update_keeps_the_previous_estimate(monkeypatch):
    graph = PoseGraph(kernel="none")
    graph.add_first(0, np.eye(4), ODOMETRY_COV)
    graph.add_odometry(0, 1, _step(), ODOMETRY_COV)
    assert graph.update()
    before = graph.poses_world_body()

    def fail(*_args):
        raise RuntimeError("Indeterminate linear system detected")  # as gtsam raises it

    monkeypatch.setattr(graph, "_isam", type("FailingIsam", (), {"update": staticmethod(fail)})())
    graph.add_odometry(1, 5, _step(3.0), ODOMETRY_COV)
    graph.add_loop(0, 5, _step(100.0), ODOMETRY_COV)
    assert not graph.update()
    after = graph.poses_world_body()
    assert after.keys() == before.keys() and all(np.allclose(after[k], before[k]) for k in before)
    assert 5 not in graph.keys and graph.loop_checks() == []
    graph.add_odometry(1, 2, _step(), ODOMETRY_COV)  # and it goes on from there, on a rebuilt iSAM2
    assert graph.update()
    assert graph.poses_world_body()[2][0, 3] == pytest.approx(2.0)


# ---- worker -------------------------------------------------------------------------------------------


def test_worker_publishes_corrected_poses_off_the_callers_thread():
    seen: list[tuple[int, str]] = []
    worker = PoseGraphWorker(
        PoseGraph(kernel="none"), lambda s: seen.append((s.revision, threading.current_thread().name))
    )
    try:
        worker.submit_first(0, np.eye(4), np.eye(6) * 1e-10)
        for key in range(1, 40):  # a square of 10 m sides with a yaw bias: the loop closes it
            yaw = np.pi / 2 + 0.02 if key % 10 == 0 else 0.0
            worker.submit_odometry(key - 1, key, _step(1.0 if key % 10 else 0.0, yaw), ODOMETRY_COV)
        worker.submit_loop(39, 0, _step(0.0, np.pi / 2), ODOMETRY_COV)
        with pytest.raises(PoseGraphInputError):
            worker.submit_loop(0, 99, _step(), ODOMETRY_COV)
        with pytest.raises(PoseGraphInputError):
            worker.submit_odometry(39, 40, _step(), np.full((6, 6), np.nan))
        snapshot = worker.wait_for_revision(1, timeout_s=5.0)
        closed = snapshot
        while len(closed.loop_checks) < 1:
            closed = worker.wait_for_revision(closed.revision + 1, timeout_s=5.0)
        assert len(closed.poses_world_body) == 40
        assert np.linalg.norm(closed.poses_world_body[39][:3, 3]) < 0.1  # back at the start
        assert closed.failed_updates == 0
        assert worker.latest().revision >= closed.revision
    finally:
        worker.stop(timeout_s=5.0)
    assert seen and all(name == "pose-graph" for _, name in seen)
    assert [r for r, _ in seen] == list(range(1, len(seen) + 1))
    with pytest.raises(EstimationError):
        worker.submit_gps(0, np.zeros(3), 1.0)


def test_worker_forgets_the_keyframes_a_failed_update_dropped(monkeypatch):
    graph = PoseGraph(kernel="none")
    real_update = graph.update
    failing = iter([True])  # the first update fails, the rest are real

    def update_once_failing() -> bool:
        if next(failing, False):
            graph._drop_pending()  # what a failed update does: its batch's keyframes are dropped
            graph._rebuild()
            return False
        return real_update()

    monkeypatch.setattr(graph, "update", update_once_failing)
    worker = PoseGraphWorker(graph)
    try:
        worker.submit_first(0, np.eye(4), ODOMETRY_COV)
        assert worker.wait_for_revision(1, timeout_s=5.0).failed_updates == 1
        # Keyframe 0 went with the failed batch: naming it is refused here, and the graph starts again.
        with pytest.raises(PoseGraphInputError):
            worker.submit_odometry(0, 1, _step(), ODOMETRY_COV)
        worker.submit_first(0, np.eye(4), ODOMETRY_COV)
        worker.submit_odometry(0, 1, _step(), ODOMETRY_COV)
        snapshot = worker.wait_for_revision(2, timeout_s=5.0)
        while len(snapshot.poses_world_body) < 2:
            snapshot = worker.wait_for_revision(snapshot.revision + 1, timeout_s=5.0)
        assert snapshot.poses_world_body[1][0, 3] == pytest.approx(1.0)
    finally:
        worker.stop(timeout_s=5.0)


def test_worker_waits_have_deadlines():
    worker = PoseGraphWorker()
    try:
        with pytest.raises(PoseGraphTimeoutError):
            worker.wait_for_revision(1, timeout_s=0.05)
    finally:
        worker.stop(timeout_s=2.0)


def test_worker_full_queue_and_stuck_stop_raise_at_their_deadlines():
    release = threading.Event()
    worker = PoseGraphWorker(on_update=lambda _snapshot: release.wait(5.0), queue_size=1)
    worker.submit_first(0, np.eye(4), ODOMETRY_COV)
    worker.wait_for_revision(1, timeout_s=5.0)  # the worker now sits in the callback
    worker.submit_odometry(0, 1, _step(), ODOMETRY_COV)  # fills the queue
    with pytest.raises(PoseGraphTimeoutError):
        worker.submit_odometry(1, 2, _step(), ODOMETRY_COV, timeout_s=0.05)
    with pytest.raises(PoseGraphTimeoutError):
        worker.stop(timeout_s=0.05)
    release.set()
    worker.stop(timeout_s=5.0)
    assert len(worker.latest().poses_world_body) == 2
