"""The runner's wiring without rendering: a kinematic vehicle, an estimator stand-in, a known grid.

Checks that failsafes reach the vehicle (link lost -> hover -> return -> land; estimator lost -> land), that
the planner kind is selectable, and that the runner only ever uses the estimate it is given.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from mapping.messages import ImuSample, NavState, NavStatus
from mapping.occupancy import OccupancyConfig, OccupancyGrid
from mapping.terrain_map import TerrainMap
from mission.onboard.mission_config import FailsafeConfig, MissionConfig
from mission.onboard.runner import MissionRunner, RunnerConfig
from mission.onboard.state_machine import Phase


class KinematicVehicle:
    """Integrates the commanded velocity every 0.1 s; the link can drop for a while.

    Each poll returns one IMU sample at rest (the estimator stand-ins read only its time); it is flown by its
    setpoints alone, so the phase methods do nothing, and it never crashes.
    """

    def __init__(self, link_down_s=(np.inf, np.inf)) -> None:
        self.t_ns = 0
        self.position = np.array([0.0, 0.0, 0.0])
        self.velocity = np.zeros(3)
        self.link_down_s = link_down_s
        self.flown = False
        self.yaw = 0.0
        self.sent = []

    def poll(self):
        self.t_ns += 100_000_000
        self.position = self.position + 0.1 * self.velocity
        if self.position[2] <= 0.0:
            self.position[2] = 0.0
        else:
            self.flown = True
        return [ImuSample(self.t_ns, np.zeros(3), np.array([0.0, 0.0, 9.81]))]

    def send(self, setpoint):
        self.sent.append(setpoint)
        if self.link_ok():
            self.velocity = np.asarray(setpoint.velocity_world_mps, float)
            if setpoint.yaw_rad is not None:
                self.yaw = setpoint.yaw_rad  # an ideal yaw loop

    def time_ns(self):
        return self.t_ns

    def link_ok(self):
        return not self.link_down_s[0] <= self.t_ns * 1e-9 < self.link_down_s[1]

    def landed(self):
        return self.flown and self.position[2] <= 0.0

    def crashed(self):
        return False

    def begin_takeoff(self, altitude_m):
        pass

    def begin_landing(self):
        pass

    def end_flight(self):
        pass


class EstimateOf:
    """Reports the vehicle's position shifted by a constant offset (the estimate is not the truth)."""

    odometry_state = None  # no separate odometry frame: the map is in world ENU

    def __init__(self, vehicle, offset=(0.4, -0.3, 0.0), lost_s=(np.inf, np.inf)) -> None:
        self.vehicle, self.offset, self.lost_s = vehicle, np.asarray(offset), lost_s

    def process(self, message):
        T = np.eye(4)
        c, s = np.cos(self.vehicle.yaw), np.sin(self.vehicle.yaw)
        T[:2, :2] = [[c, -s], [s, c]]
        T[:3, 3] = self.vehicle.position + self.offset
        lost = self.lost_s[0] <= message.t_ns * 1e-9 < self.lost_s[1]
        return NavState(
            message.t_ns, T, self.vehicle.velocity, status=NavStatus.LOST if lost else NavStatus.OK
        )


def seen_free(grid: OccupancyGrid, x_max_m: float) -> None:
    """Marks every cell from x = -20 m to ``x_max_m``, |y| < 16 m, as seen free (log-odds -2), from close."""
    cols, rows = np.meshgrid(np.arange(-80, int(round(x_max_m / 0.25))), np.arange(-64, 64))
    grid._add(np.stack([cols.ravel(), rows.ravel()], axis=1), -2.0)  # noqa: SLF001
    grid.mark_resolved(np.array([-80, -64]), np.ones(cols.shape, bool))


def _runner(
    vehicle,
    estimator,
    failsafe=None,
    planner_kind="tangent_bug",
    waypoints=((12.0, 0.0),),
    seen_to_m=40.0,
    wall=True,
    max_mission_s=120.0,
):
    grid = OccupancyGrid(OccupancyConfig(resolution_m=0.25, vehicle_radius_m=0.6))
    seen_free(grid, seen_to_m)  # the camera has seen the way (the mapper is not run here)
    if wall:
        grid._add(np.array([[24, j] for j in range(-8, 8)]), 3.0)  # noqa: SLF001 - at x = 6 m, |y| < 2 m
    # The map planners read no rig (the depth navigator does: its tests give one).
    mapper = SimpleNamespace(
        grid=grid, ground=SimpleNamespace(plane=None), terrain=TerrainMap(), update=None, rig=None
    )
    mission = MissionConfig(
        area={"vertices": [(0, 0), (1, 0), (1, 1)]}, failsafe=failsafe or FailsafeConfig()
    )
    config = RunnerConfig(planner_kind=planner_kind, max_mission_s=max_mission_s)
    return MissionRunner(vehicle, estimator, mapper, mission, np.array(waypoints), config=config)


@pytest.mark.parametrize("planner_kind", ["tangent_bug", "bug2"])
def test_nominal_flight_on_the_estimate_goes_round_the_wall(planner_kind):
    vehicle = KinematicVehicle()
    runner = _runner(vehicle, EstimateOf(vehicle), planner_kind=planner_kind)
    log = runner.run()
    assert runner.machine.phase is Phase.DONE and runner.machine.results[0].status == "reached"
    estimated = np.array([s.position_world_m for s in log.estimated])
    # The estimate reached the waypoint; the vehicle itself is off by the estimator's error, as expected.
    assert np.min(np.linalg.norm(estimated[:, :2] - [12.0, 0.0], axis=1)) < 0.7
    # Clear of the wall (cells x 6.0-6.25 m, |y| < 2 m) by the 0.6 m inflation, less the grid's 0.25 m cells.
    outside = np.maximum(np.stack([6.0 - estimated[:, 0], estimated[:, 0] - 6.25], axis=1).max(axis=1), 0.0)
    beyond = np.maximum(np.abs(estimated[:, 1]) - 2.0, 0.0)
    assert np.min(np.hypot(outside, beyond)) > 0.6 - 0.1
    assert np.linalg.norm(estimated[-1, :2]) < 1.0  # came home
    with pytest.raises(ValueError, match="planner_kind"):
        _runner(vehicle, EstimateOf(vehicle), planner_kind="dijkstra")


def test_link_loss_hovers_then_returns_and_lands():
    vehicle = KinematicVehicle(link_down_s=(8.0, 14.0))
    runner = _runner(
        vehicle, EstimateOf(vehicle), FailsafeConfig(link_lost_s=2.0, hover_s=1.0, action="return")
    )
    log = runner.run()
    assert runner.machine.failsafe_reason == "vehicle link lost"
    assert "hover" in log.phases and log.phases[-1] == "done"
    order = [p for k, p in enumerate(log.phases) if k == 0 or log.phases[k - 1] != p]
    assert order[order.index("hover") + 1] == "return"
    assert vehicle.landed()


def test_estimator_lost_lands_where_it_is():
    vehicle = KinematicVehicle()
    runner = _runner(
        vehicle, EstimateOf(vehicle, lost_s=(8.0, np.inf)), FailsafeConfig(estimator_lost_s=1.0, hover_s=0.5)
    )
    log = runner.run()
    assert runner.machine.failsafe_reason == "estimator lost"
    order = [p for k, p in enumerate(log.phases) if k == 0 or log.phases[k - 1] != p]
    assert order[-3:] == ["hover", "land", "done"]
    assert np.linalg.norm(vehicle.position[:2]) > 3.0  # it did not try to fly home blind


def _sloped_runner(slope: float, waypoint) -> MissionRunner:
    """A runner over open ground whose mapper's ground plane rises ``slope`` to the east; the estimate is
    exact."""
    from mapping.ground import GroundPlane

    vehicle = KinematicVehicle()
    runner = _runner(vehicle, EstimateOf(vehicle, offset=(0.0, 0.0, 0.0)), waypoints=(waypoint,), wall=False)
    normal = np.array([-slope, 0.0, 1.0]) / np.hypot(slope, 1.0)
    runner.mapper.ground = SimpleNamespace(plane=GroundPlane(normal, 0.0))
    return runner


def test_terrain_following_holds_the_height_over_a_slope_and_not_above_it():
    """A 20 % slope rising to the east, seen as the mapper's ground plane; the waypoint is 20 m uphill."""
    slope = 0.2
    runner = _sloped_runner(slope, (20.0, 0.0))
    log = runner.run()
    assert runner.machine.results[0].status == "reached" and log.phases[-1] == "done"
    true = np.array([s.position_world_m for s in log.estimated])  # the estimate is exact here
    phases = np.array(log.phases)
    height = true[:, 2] - slope * true[:, 0]
    speed = np.array([np.linalg.norm(s.velocity_world_mps[:2]) for s in log.estimated])
    cruise = np.isin(phases, ["transit", "survey", "return"]) & (speed > 1.0)
    assert cruise.sum() > 50
    # Read where the altitude loop's lag is cancelled, the plane keeps the height; read 6 m ahead it would
    # fly 1.2 m high uphill (and 1.2 m low downhill).
    assert np.all(np.abs(height[cruise] - 3.0) < 0.35)
    # Over home the slope ahead does not lift the take-off: nothing under the vehicle changed.
    assert true[phases == "takeoff", 2].max() < 3.0 + 0.1


def test_terrain_following_reads_the_ground_seen_not_the_plane_extrapolated_past_a_slope():
    """A 25 % climb to the east flattening at x = 12 m, the waypoint 2 m onto the flat: the ground plane
    (fitted on the slope ahead) goes on climbing, 0.5 m above the flat at the waypoint; the elevation map
    holds the ground the camera saw there, so the vehicle arrives, slows and turns at its height."""
    slope, top_x = 0.25, 12.0
    runner = _sloped_runner(slope, (14.0, 0.0))
    xs, ys = np.meshgrid(np.arange(-3.0, 20.0, 0.1), np.arange(-3.0, 3.0, 0.1))
    ground = np.column_stack([xs.ravel(), ys.ravel(), slope * np.clip(xs.ravel(), 0.0, top_x)])
    runner.mapper.terrain = TerrainMap()
    runner.mapper.terrain.add(ground, np.full(len(ground), 3.0))
    log = runner.run()
    assert runner.machine.results[0].status == "reached" and log.phases[-1] == "done"
    true = np.array([s.position_world_m for s in log.estimated])  # the estimate is exact here
    height = true[:, 2] - slope * np.clip(true[:, 0], 0.0, top_x)
    speed = np.array([np.linalg.norm(s.velocity_world_mps[:2]) for s in log.estimated])
    at_waypoint = (np.linalg.norm(true[:, :2] - [14.0, 0.0], axis=1) < 1.0) & (speed < 1.0)
    assert at_waypoint.sum() > 5
    # On the plane alone it flew 0.3-0.4 m high there.
    assert np.all(np.abs(height[at_waypoint] - 3.0) < 0.2)
    airborne = np.isin(np.array(log.phases), ["transit", "survey", "return"])
    assert np.all(np.abs(height[airborne] - 3.0) < 0.5)


class OdometryAndFused:
    """The estimator's two outputs: an odometry frame turned by 10° from world ENU (the map is in it) and a
    fused world estimate that jumps 0.6 m north at t = 6 s (a GPS correction)."""

    heading = np.radians(10.0)

    def __init__(self, vehicle) -> None:
        self.vehicle = vehicle
        self.odometry_state = None

    def to_odometry(self, xyz):
        c, s = np.cos(self.heading), np.sin(self.heading)
        return np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]]) @ np.asarray(xyz)

    def process(self, message):
        yaw = self.vehicle.yaw
        T = np.eye(4)
        T[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
        T[:3, 3] = self.vehicle.position + (np.array([0.0, 0.6, 0.0]) if message.t_ns > 6e9 else 0.0)
        T_odom = np.eye(4)
        T_odom[:3, :3] = self.to_odometry(T[:3, :3])
        T_odom[:3, 3] = self.to_odometry(self.vehicle.position)
        velocity = self.vehicle.velocity
        self.odometry_state = NavState(message.t_ns, T_odom, self.to_odometry(velocity))
        return NavState(message.t_ns, T, velocity)


def test_the_map_and_planner_work_in_the_odometry_frame_and_goals_are_carried_into_it():
    vehicle = KinematicVehicle()
    estimator = OdometryAndFused(vehicle)
    runner = _runner(vehicle, estimator)  # the wall at x = 6 m, |y| < 2 m in the map's (odometry) frame
    trail = []
    poll = vehicle.poll
    vehicle.poll = lambda: (trail.append(vehicle.position.copy()), poll())[1]
    log = runner.run()
    assert runner.machine.phase is Phase.DONE and runner.machine.results[0].status == "reached"
    # Where the vehicle really went, in the map's frame: round the wall with the inflation kept, although the
    # fused estimate jumped 0.6 m and the map is turned 10° from world ENU (1 m at the wall).
    path = np.array([estimator.to_odometry(p) for p in trail])
    near_wall = path[np.abs(path[:, 0] - 6.1) < 0.9]
    assert len(near_wall) and np.all(np.abs(near_wall[:, 1]) > 2.0 + 0.6 - 0.3)
    # The waypoint is reached in world ENU, by the fused estimate.
    fused = np.array([s.position_world_m[:2] for s in log.estimated])
    assert np.min(np.linalg.norm(fused - [12.0, 0.0], axis=1)) < 0.7


class LoopCorrected:
    """Odometry = the vehicle; the fused (map-frame) estimate moves 3 m south of it between t = 4 and 10 s,
    at 0.5 m/s, as the estimator moves a loop closure's correction (T_map_odom) onto its output."""

    loop_closer = "on"  # the runner re-anchors goals only for an estimator that closes loops

    def __init__(self, vehicle) -> None:
        self.vehicle = vehicle
        self.odometry_state = None

    def shift(self, t_s: float) -> np.ndarray:
        return np.array([0.0, -0.5 * float(np.clip(t_s - 4.0, 0.0, 6.0)), 0.0])

    def process(self, message):
        yaw = self.vehicle.yaw
        T = np.eye(4)
        T[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
        T[:3, 3] = self.vehicle.position
        self.odometry_state = NavState(message.t_ns, T.copy(), self.vehicle.velocity)
        T[:3, 3] += self.shift(message.t_ns * 1e-9)
        return NavState(message.t_ns, T, self.vehicle.velocity)


def test_a_loop_closure_moving_the_map_frame_re_anchors_the_goal_a_few_times():
    vehicle = KinematicVehicle()
    runner = _runner(vehicle, LoopCorrected(vehicle), waypoints=((3.0, 8.0),))  # clear of the wall
    log = runner.run()
    assert runner.machine.phase is Phase.DONE and runner.machine.results[0].status == "reached"
    # Reached in the map frame (the fused estimate), which moved 3 m against odom on the way; the goal was
    # carried again a few times (every 1 m of correction), not on every cycle.
    fused = np.array([s.position_world_m[:2] for s in log.estimated])
    assert np.min(np.linalg.norm(fused - [3.0, 8.0], axis=1)) < 0.7
    assert 1 <= log.goals_reanchored <= 6
    # The vehicle never jumped: its speed stayed within the follower's limit.
    speeds = np.array([np.linalg.norm(np.asarray(s.velocity_world_mps)[:2]) for s in log.odometry])
    assert speeds.max() < 5.0


def test_the_vehicle_stops_before_space_the_map_has_not_seen():
    # Seen free up to x = 8 m, the goal at 12 m beyond it, and a mapper that never sees more: the vehicle
    # must brake to a stop short of the unseen edge, whatever the mission speed, and say why.
    for speed_mps in (2.0, 6.0):
        vehicle = KinematicVehicle()
        runner = _runner(
            vehicle, EstimateOf(vehicle, offset=(0, 0, 0)), seen_to_m=8.0, wall=False, max_mission_s=30.0
        )
        runner.mission = runner.mission.model_copy(update={"speed_mps": speed_mps})
        runner.planner.config = runner.planner.config.model_copy(update={"max_speed_mps": speed_mps})
        runner.follower.config = runner.follower.config.model_copy(update={"max_speed_mps": speed_mps})
        log = runner.run()
        x = np.array([s.position_world_m[0] for s in log.estimated])
        # It came close, and its disc (0.6 m) never reached the unseen cells.
        assert 6.5 < x.max() < 8.0 - 0.6, speed_mps
        planned, held = np.array([(p, h) for _, p, h in log.speed_limits]).T
        assert np.any(held < planned - 0.5)  # the seen space, not the planner, held it back
        assert planned.max() == pytest.approx(speed_mps)


def test_ground_read_beyond_the_altitude_limits_turns_the_vehicle_home():
    """A 40 % slope to the east: the ground 40 m out lies 16 m above home's, beyond the 12 m band."""
    runner = _sloped_runner(0.4, (40.0, 0.0))
    log = runner.run()
    assert runner.machine.failsafe_reason == "terrain beyond the altitude limits"
    true = np.array([s.position_world_m for s in log.estimated])
    # turned about where the ground first lies past 12 m (30 m out: the reading's lag, 1 s of it and the
    # hover's braking beyond), 2.5 m or more above it there, and flew home
    assert 26.0 < true[:, 0].max() < 33.0
    assert np.linalg.norm(true[-1, :2]) < 1.0 and log.phases[-1] == "done"
