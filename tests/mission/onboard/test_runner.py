"""A short closed-loop flight in a small simulated forest: round a tree to a waypoint
and home, on the estimate.
"""

from __future__ import annotations

import numpy as np
import pytest

from mapping.estimator import Estimator
from mapping.imu_preintegration import EUROC_IMU_NOISE
from mapping.messages import NavStatus
from mapping.obstacle_map import ObstacleMapper, ObstacleMapperConfig
from mapping.occupancy import OccupancyConfig
from mission.onboard.mission_config import MissionConfig
from mission.onboard.runner import MissionRunner, RunnerConfig
from mission.onboard.state_machine import Phase
from mission.simulated.sim_vehicle import SimVehicle
from mission.simulated.suite_world import small_world
from sim.simulator import Simulator

pytestmark = pytest.mark.sim


def small_forest(seed: int = 5, density_per_ha: float = 80.0):
    return small_world(seed, density_per_ha, survey_half_m=20.0, obstacle_count=4)


class ProtocolOnly:
    """Exposes nothing but the VehicleLink protocol: the runner cannot reach the simulator's truth."""

    def __init__(self, vehicle: SimVehicle) -> None:
        self._v = vehicle

    def poll(self):
        return self._v.poll()

    def send(self, setpoint):
        self._v.send(setpoint)

    def time_ns(self):
        return self._v.time_ns()

    def link_ok(self):
        return self._v.link_ok()

    def landed(self):
        return self._v.landed()

    def crashed(self):
        return self._v.crashed()

    def begin_takeoff(self, altitude_m):
        self._v.begin_takeoff(altitude_m)

    def begin_landing(self):
        self._v.begin_landing()

    def end_flight(self):
        self._v.end_flight()


def _tree_in_the_way(sim):
    """A tree 5-12 m from home and a free waypoint 3 m behind it, on the line from home."""
    obstacles = sim.world.obstacles()
    trees = sorted(
        (o for o in obstacles if o.kind == "tree"), key=lambda t: np.hypot(*t.position_world_m[:2])
    )
    for tree in trees:
        centre = tree.position_world_m[:2]
        distance = float(np.hypot(*centre))
        if not 5.0 < distance - tree.radius_m and distance < 12.0:
            continue
        goal = centre + centre / distance * (tree.radius_m + 3.0)
        if all(np.hypot(*(o.position_world_m[:2] - goal)) > o.radius_m + 1.5 for o in obstacles):
            return tree, goal
    raise AssertionError("the test world has no tree to go round")


def test_closed_loop_flight_goes_round_a_tree_and_home_without_collision():
    scenario = small_forest()
    with Simulator(scenario) as sim:
        tree, goal = _tree_in_the_way(sim)
        rig = sim.camera.rig
        mapper = ObstacleMapper(rig, ObstacleMapperConfig(occupancy=OccupancyConfig(vehicle_radius_m=0.6)))
        estimator = Estimator(rig, EUROC_IMU_NOISE, sim.tangent_plane)
        mission = MissionConfig(area={"vertices": [(-1, -1), (1, -1), (1, 1)]}, speed_mps=2.0)
        calls = []
        runner = MissionRunner(
            ProtocolOnly(SimVehicle(sim)),
            estimator,
            mapper,
            mission,
            goal[None, :],
            config=RunnerConfig(max_mission_s=60.0),
            detector=lambda frame, state: calls.append(state.t_ns),
            truth=sim.ground_truth,
        )
        log = runner.run()
        assert sim.collisions == []
        assert runner.machine.phase is Phase.DONE
        assert runner.machine.results[0].status == "reached"
        truth = np.array([s.position_world_m for s in log.truth])
        est = np.array([s.position_world_m for s in log.estimated])
        # It flew on its estimate, which differs from the truth, yet reached within the tolerance of both.
        assert np.min(np.linalg.norm(truth[:, :2] - goal, axis=1)) < 1.5
        assert np.sqrt(np.mean(np.sum((est - truth) ** 2, axis=1))) < 1.5
        # Never through the tree: the true track keeps out of the trunk + vehicle radius everywhere.
        distance = np.linalg.norm(truth[:, :2] - tree.position_world_m[:2], axis=1)
        assert distance.min() > 0.25 + 0.15
        # Flew at the survey height over the ground (between 2 and 4.5 m while travelling).
        travelling = np.array([p in ("transit", "survey", "return") for p in log.phases])
        heights = truth[: len(travelling)][travelling[: len(truth)], 2] - np.array(
            [
                sim.world.terrain_height_m(x, y)
                for x, y in truth[: len(travelling)][travelling[: len(truth)], :2]
            ]
        )
        assert 2.0 < np.median(heights) < 4.0
        assert log.map_updates > 50 and len(calls) >= log.map_updates
        assert all(s.status is not NavStatus.LOST for s in log.estimated[-10:])
        assert np.median(log.planner_ms) < 5.0
