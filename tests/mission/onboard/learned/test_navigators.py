"""The navigator registry and factory, the straight-line navigator, and the runner's refusal of a bad
checkpoint before take-off."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from mapping.messages import StereoFrame
from mapping.occupancy import OccupancyConfig, OccupancyGrid
from mapping.terrain_map import TerrainMap
from mission.onboard.learned import dronet
from mission.onboard.learned.checkpoints import PolicyCheckpointError, build_policy, save_policy
from mission.onboard.learned.navigator import LearnedNavigator
from mission.onboard.mapview import GridView
from mission.onboard.mission_config import MissionConfig
from mission.onboard.navigators import (
    AVOID_ONLY_NAVIGATORS,
    LEARNED_NAVIGATORS,
    NAVIGATOR_NAMES,
    Navigator,
    StraightNavigator,
    make_navigator,
)
from mission.onboard.planning import PlanStatus, TangentBugConfig
from mission.onboard.runner import MissionRunner, RunnerConfig
from mission.onboard.state_machine import Phase
from sim.camera import rig_from_config
from tests.mission.onboard.test_runner_logic import EstimateOf, KinematicVehicle, seen_free
from tests.sim.autopilot.testing import light_scenario

CONFIG = TangentBugConfig(max_speed_mps=2.0)
RIG = rig_from_config(light_scenario().camera)


def _view() -> GridView:
    return GridView(OccupancyGrid(OccupancyConfig(resolution_m=0.25, vehicle_radius_m=0.6)))


def test_the_registry_names_are_the_benchs_contract():
    assert NAVIGATOR_NAMES == (
        "tangent_bug",
        "bug2",
        "straight",
        "dtc_two_stream",
        "dronet",
        "lrf_cnn",
        "dqn_contrastive",
    )
    assert AVOID_ONLY_NAVIGATORS == ("dtc_two_stream", "dronet", "lrf_cnn")
    assert LEARNED_NAVIGATORS == (*AVOID_ONLY_NAVIGATORS, "dqn_contrastive")
    with pytest.raises(ValueError, match="planner_kind must be one of tangent_bug, bug2, straight, dtc"):
        make_navigator("dijkstra", _view(), CONFIG)


def test_every_navigator_satisfies_the_protocol(tmp_path):
    for name in NAVIGATOR_NAMES:
        weights = None
        if name in LEARNED_NAVIGATORS:
            torch.manual_seed(0)
            weights = save_policy(tmp_path / f"{name}.pt", name, build_policy(name))
        navigator = make_navigator(name, _view(), CONFIG, weights=weights, rig=RIG)
        assert isinstance(navigator, Navigator), name
        assert navigator.uses_map is (name in ("tangent_bug", "bug2")), name
        assert navigator.descent_m == 0.0
        if name in LEARNED_NAVIGATORS:
            assert isinstance(navigator, LearnedNavigator) and navigator.name == name


def test_a_missing_or_wrong_checkpoint_is_refused_by_the_factory(tmp_path):
    with pytest.raises(PolicyCheckpointError, match="sylvan train policy dronet"):
        make_navigator("dronet", _view(), CONFIG, weights=tmp_path / "missing.pt")
    other = save_policy(tmp_path / "lrf.pt", "lrf_cnn", build_policy("lrf_cnn"))
    with pytest.raises(PolicyCheckpointError, match="holds the 'lrf_cnn' policy"):
        make_navigator("dronet", _view(), CONFIG, weights=other)


def test_the_straight_navigator_flies_the_straight_line_and_brakes_into_the_goal():
    navigator = StraightNavigator(CONFIG)
    goal = np.array([8.0, 6.0])
    navigator.set_goal(goal, (0.0, 0.0))
    xy, speeds = np.zeros(2), []
    for _ in range(200):
        step = navigator.step(xy)
        if step.status is PlanStatus.REACHED:
            break
        np.testing.assert_allclose(step.direction_xy, goal / np.linalg.norm(goal), atol=1e-9)
        speeds.append(step.speed_mps)
        xy = xy + 0.1 * step.speed_mps * step.direction_xy
    assert step.status is PlanStatus.REACHED
    assert np.linalg.norm(xy - goal) <= CONFIG.goal_tolerance_m
    assert max(speeds) == pytest.approx(CONFIG.max_speed_mps) and speeds[-1] < 1.0


def _runner(config: RunnerConfig, waypoints=((12.0, 0.0),)):
    vehicle = KinematicVehicle()
    grid = OccupancyGrid(OccupancyConfig(resolution_m=0.25, vehicle_radius_m=0.6))
    mapper = SimpleNamespace(
        grid=grid, ground=SimpleNamespace(plane=None), terrain=TerrainMap(), update=None, rig=RIG
    )
    mission = MissionConfig(area={"vertices": [(0, 0), (1, 0), (1, 1)]})
    return MissionRunner(vehicle, EstimateOf(vehicle), mapper, mission, np.array(waypoints), config=config)


def test_the_runner_refuses_a_bad_checkpoint_before_take_off(tmp_path):
    with pytest.raises(PolicyCheckpointError, match="no dronet checkpoint.*sylvan train policy dronet"):
        _runner(RunnerConfig(planner_kind="dronet", policy_weights=str(tmp_path / "none.pt")))
    big = save_policy(tmp_path / "big.pt", "dronet", dronet.DroNet(dronet.DroNetConfig(frame_hw=(480, 640))))
    with pytest.raises(PolicyCheckpointError, match="trained on 640 x 480 frames"):
        _runner(RunnerConfig(planner_kind="dronet", policy_weights=str(big)))
    with pytest.raises(ValueError, match="planner_kind"):
        _runner(RunnerConfig(planner_kind="dqn"))


def test_the_runner_flies_the_straight_navigator_to_the_waypoint_and_home():
    runner = _runner(RunnerConfig(planner_kind="straight", max_mission_s=120.0))
    log = runner.run()
    assert runner.machine.phase is Phase.DONE and runner.machine.results[0].status == "reached"
    estimated = np.array([s.position_world_m for s in log.estimated])
    # the straight line from where it took off (on its estimate) to the waypoint: a few cm off it at most
    out = estimated[: int(np.argmax(estimated[:, 0])), :2]
    line = (np.array([12.0, 0.0]) - out[0]) / np.linalg.norm(np.array([12.0, 0.0]) - out[0])
    offset = out - out[0]
    assert np.max(np.abs(offset[:, 0] * line[1] - offset[:, 1] * line[0])) < 0.05
    assert np.min(np.linalg.norm(estimated[:, :2] - [12.0, 0.0], axis=1)) < 0.7


class FramingVehicle(KinematicVehicle):
    """The kinematic vehicle with a grey camera frame each cycle."""

    def poll(self):
        messages = super().poll()
        image = np.full((240, 320), 128, np.uint8)
        return [*messages, StereoFrame(self.t_ns, image, image)]


@pytest.mark.parametrize(
    "kind,reference,mapped",
    [("straight", "home", False), ("straight", "terrain", True), ("tangent_bug", "home", True)],
)
def test_the_mapper_runs_only_for_a_map_or_the_terrain(kind, reference, mapped):
    vehicle = FramingVehicle()
    updates, prefetched = [], []
    grid = OccupancyGrid(OccupancyConfig(resolution_m=0.25, vehicle_radius_m=0.6))
    seen_free(grid, 20.0)  # the mapper stand-in maps nothing: the way counts as seen
    mapper = SimpleNamespace(
        grid=grid,
        ground=SimpleNamespace(plane=None),
        terrain=TerrainMap(),
        update=lambda frame, T: updates.append(frame.t_ns) or SimpleNamespace(applied=False),
        prefetch=lambda frame: prefetched.append(frame.t_ns),
        rig=RIG,
    )
    mission = MissionConfig(area={"vertices": [(0, 0), (1, 0), (1, 1)]}, altitude_reference=reference)
    config = RunnerConfig(planner_kind=kind, max_mission_s=30.0)
    runner = MissionRunner(
        vehicle, EstimateOf(vehicle), mapper, mission, np.array([[4.0, 0.0]]), config=config
    )
    runner.run()
    assert runner.machine.results[0].status == "reached"
    assert bool(updates) is mapped and bool(prefetched) is mapped  # frames are matched only when mapped
    # every usable frame went to the navigator; only a map-less one logs its decisions' CPU time
    assert (len(runner.log.decision_ms) > 0) is (kind == "straight")
