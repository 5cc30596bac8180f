"""The closed loop: sensors -> Estimator -> ObstacleMapper -> navigator (state machine, a local navigator,
follower) -> vehicle, plus the detector hook.

The runner only talks to a :class:`mapping.contracts.VehicleLink` (sensor messages and time in, setpoints
out, link, landed and crashed flags, the flight's phase changes) and a
:class:`mapping.contracts.StateEstimator`, so the same loop drives the in-process simulator
(:class:`mission.simulated.sim_vehicle.SimVehicle`) and a MAVLink vehicle
(:class:`mission.vehicle.vehicle_link.MavlinkVehicleLink`). It navigates on the ESTIMATED pose and the
ESTIMATED map only; the simulator's ground truth is read by an optional ``truth`` callable for the report,
never by the navigator.

One control cycle per stereo frame (10 Hz by default): every message goes to the estimator, the frame and the
estimate go to the mapper (not while the estimator is initialising or lost) and to the detector hook, then
the state machine and the planner decide the setpoint sent for the next cycle. A frame the estimator refused
as blank or frozen (its ``camera_ok`` False, :mod:`mapping.estimator`) is neither mapped nor given to the
detector, and the state machine holds the vehicle while the camera is out.

The local navigator is any of :data:`mission.onboard.navigators.NAVIGATOR_NAMES`
(``RunnerConfig.planner_kind``): tangent bug or Bug2 on the estimated map, the blind straight line, or a
learned policy of the seed papers. Each usable frame (estimator OK or degraded) also goes to the navigator's
``observe`` with the odometry-frame pose; a learned policy decides there, from the left image. A navigator
that reads no map (``uses_map`` False: the straight line and the learned policies) needs no obstacle grid,
so the mapper is skipped for it, except that with ``altitude_reference: terrain`` the mapper still runs for
the ground it sees: the altitude loop holds the height above that terrain estimate (without it a flight at
1.5 m over the worlds' 1.5 m relief meets the first hill). A learned navigator's checkpoint is loaded when
the runner is built, so a missing, wrong-policy or wrong-frame-size checkpoint is an error before take-off
(:class:`mission.onboard.learned.checkpoints.PolicyCheckpointError`).

Speed: a map navigator's speed limit is further bounded by the space the map has seen along the way
(:func:`mission.onboard.planning.seen_speed_limit`): the vehicle must be able to stop before what stereo
has not resolved yet. Each cycle's two limits are kept in ``FlightLog.speed_limits``, and a mission speed not
held for ``SLOW_WARNING_S`` is logged once per goal.

Frames: the waypoints, the state machine, the setpoints and the report are in world ENU (the fused
estimate); the obstacle map, the planner and the terrain height work in the estimator's odometry frame
(:attr:`mapping.estimator.Estimator.odometry_state`, VIO without GPS), which never jumps on a GPS
correction, so the map stays consistent with itself and with the vehicle's position in it (ROS REP 105's
"odom" and "map"). Each goal is carried into the odometry frame when it is set, and again when a loop
closure or a relocalisation (an estimator with a ``loop_closer``) has moved world ENU against odom by more
than ``goal_reanchor_m`` (the estimator moves that correction at a bounded rate, so the vehicle does not
jump); the planner's direction is turned back into world ENU.

Altitude: ``altitude_reference: terrain`` holds ``altitude_agl_m`` above the mapper's elevation map of the
ground seen so far, or where it has none, the ground plane its ground segmenter last fitted (read
``speed / kp_altitude`` ahead, which cancels the altitude loop's lag on slopes; home's ground level until
the ground is seen).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from mapping.contracts import StateEstimator, VehicleLink
from mapping.messages import Message, NavState, NavStatus, StereoFrame, VelocitySetpoint
from mapping.obstacle_map import ObstacleMapper
from mission.onboard.follower import FollowerConfig, WaypointFollower
from mission.onboard.learned.preprocess import FRAME_HW
from mission.onboard.mapview import GridView
from mission.onboard.mission_config import MissionConfig
from mission.onboard.navigators import make_navigator
from mission.onboard.planning import PlanStatus, TangentBugConfig, seen_speed_limit
from mission.onboard.state_machine import Action, MissionInputs, MissionStateMachine, Phase

logger = logging.getLogger(__name__)

DetectorHook = Callable[[StereoFrame, NavState], None]
SLOW_WARNING_S = 3.0  # a mission speed the seen space holds down this long is logged


def no_detector(frame: StereoFrame, state: NavState) -> None:
    """The detector hook of a flight without detection: ignores every frame and its estimate."""


@dataclass
class RunnerConfig:
    """Closed-loop settings beyond the mission file."""

    planner: TangentBugConfig = field(default_factory=TangentBugConfig)
    planner_kind: str = "tangent_bug"  # any of mission.onboard.navigators.NAVIGATOR_NAMES
    policy_weights: str | None = (
        None  # a learned navigator's checkpoint; None: mission/onboard/weights/NAME.pt
    )
    goal_term: bool = True  # a learned navigator's goal term; False: the policy as published (avoid only)
    policy_frame_hw: tuple[int, int] = FRAME_HW  # the camera frame (rows, columns) a learned policy sees
    policy_threads: int | None = 1  # torch threads for a learned policy (navigators.make_navigator)
    follower: FollowerConfig = field(default_factory=FollowerConfig)
    ready_s: float = 1.0  # the estimate must be usable this long before take-off
    land_speed_mps: float = 0.8  # the simulator counts a touchdown under 1 m/s as a landing
    climb_speed_mps: float = 1.0
    hold_gain: float = 0.8  # x, y hold during take-off and landing, 1/s
    max_mission_s: float = 1800.0  # hard deadline of the loop itself
    max_terrain_slope: float = 0.5  # terrain-following: ground estimate change per metre flown
    max_ground_tilt_deg: float = 25.0  # ground planes tilted more than this are not used
    ground_lookahead_m: float = 6.0  # the farthest ahead the plane is read (speed / kp_altitude ahead)
    # ... and its bound about home's ground level: the altitude limits are home's ground +- this + the
    # flight height. Ground read beyond it for terrain_beyond_s is the state machine's terrain failsafe
    # (a return); a mission whose known terrain leaves the band is refused before take-off
    # (mission_config.check_mission). The harder suite's 60 m x 40 m surveys span -11.6 to +10.2 m.
    max_terrain_offset_m: float = 12.0
    terrain_beyond_s: float = 1.0
    # A loop closure or relocalisation moves world ENU against odom (the estimator's T_map_odom, at a bounded
    # rate): once the goal set in odom is this far from where the goal now lies, it is carried again.
    goal_reanchor_m: float = 1.0


@dataclass
class FlightLog:
    """What happened, for the report (estimated states; truth only when a truth callable was given)."""

    estimated: list[NavState] = field(default_factory=list)
    truth: list[NavState] = field(default_factory=list)
    odometry: list[NavState] = field(default_factory=list)  # the estimates in the odometry (map) frame
    phases: list[str] = field(default_factory=list)
    setpoints: list[np.ndarray] = field(default_factory=list)
    cycle_ms: list[float] = field(default_factory=list)
    planner_ms: list[float] = field(default_factory=list)
    unreachable: list[tuple[int, str]] = field(default_factory=list)
    ground_estimate: list[tuple[float, float]] = field(default_factory=list)  # (t_s, terrain z believed)
    decision_ms: list[float] = field(default_factory=list)  # CPU ms of each observe of a map-less navigator
    map_updates: int = 0
    goals_reanchored: int = 0  # goals carried into odom again after world ENU moved against it
    # Each navigating cycle of a map navigator: (t_s, the planner's speed limit, the limit within the space
    # the map has seen ahead), m/s (planning.seen_speed_limit).
    speed_limits: list[tuple[float, float, float]] = field(default_factory=list)


class _Local:
    """The vehicle in the odometry frame, and the 2D map from world ENU into it, at one instant.

    Args:
        odometry: the estimator's odometry-frame state; fused: the world ENU state at the same time. The
            two differ by a heading rotation and a translation (the fused rotation is the odometry's turned
            about world up), so the 2D part of ``T_world_odom`` is exact.
    """

    def __init__(self, odometry: NavState, fused: NavState) -> None:
        T_odom, T_world = np.asarray(odometry.T_world_body), np.asarray(fused.T_world_body)
        self.xy = T_odom[:2, 3].copy()
        self.z = float(T_odom[2, 3])
        self.yaw = float(np.arctan2(T_odom[1, 0], T_odom[0, 0]))
        heading = float(np.arctan2(T_world[1, 0], T_world[0, 0])) - self.yaw
        self.R_world_odom_2d = np.array(
            [[np.cos(heading), -np.sin(heading)], [np.sin(heading), np.cos(heading)]]
        )
        self._t_world_odom = T_world[:2, 3] - self.R_world_odom_2d @ self.xy

    def from_world(self, xy_world_m: np.ndarray) -> np.ndarray:
        """World ENU x, y (m) -> odometry-frame x, y (m)."""
        return self.R_world_odom_2d.T @ (np.asarray(xy_world_m, dtype=float)[:2] - self._t_world_odom)


class MissionRunner:
    """Flies a mission over a vehicle link on the estimate.

    Args:
        vehicle: the vehicle link.
        estimator: the estimator (:class:`mapping.estimator.Estimator`; while its ``odometry_state`` is None
            the map and planner work in the frame of ``process``'s output).
        mapper: the :class:`ObstacleMapper` whose grid the planner flies on.
        mission: the mission (altitude, speed, failsafes).
        waypoints_xy_m: (N, 2) survey waypoints, ENU.
        home_xy_m: where to return.
        config: loop settings.
        detector: the detector hook, called with every frame and its estimate.
        truth: optional callable returning the true NavState now (report only).
    """

    def __init__(
        self,
        vehicle: VehicleLink,
        estimator: StateEstimator,
        mapper: ObstacleMapper,
        mission: MissionConfig,
        waypoints_xy_m: np.ndarray,
        home_xy_m=(0.0, 0.0),
        config: RunnerConfig | None = None,
        detector: DetectorHook = no_detector,
        truth: Callable[[], NavState] | None = None,
    ) -> None:
        self.vehicle = vehicle
        self.estimator = estimator
        self.mapper = mapper
        self.mission = mission
        self.config = config or RunnerConfig()
        self.detector = detector
        self.truth = truth
        planner_config = self.config.planner.model_copy(update={"max_speed_mps": mission.speed_mps})
        self.view = GridView(mapper.grid)
        self.planner = make_navigator(
            self.config.planner_kind,
            self.view,
            planner_config,
            weights=self.config.policy_weights,
            goal_term=self.config.goal_term,
            frame_hw=self.config.policy_frame_hw,
            torch_threads=self.config.policy_threads,
            rig=mapper.rig,
        )
        # A navigator without a map needs the mapper only for the terrain the altitude is held above.
        self._maps = self.planner.uses_map or mission.altitude_reference == "terrain"
        follower_config = self.config.follower.model_copy(update={"max_speed_mps": mission.speed_mps})
        self.follower = WaypointFollower(follower_config)
        self.machine = MissionStateMachine(
            np.asarray(waypoints_xy_m, dtype=float),
            np.asarray(home_xy_m, dtype=float),
            mission.altitude_agl_m,
            mission.failsafe,
            end=mission.end,
        )
        self.log = FlightLog()
        self.state: NavState | None = None
        self.odometry: NavState | None = None  # the same instant in the odometry frame (map, planner)
        self._ready_since: float | None = None
        self._goal: np.ndarray | None = None
        self._goal_odom: np.ndarray | None = None  # the goal as carried into odom when last set
        self._last_carried: np.ndarray | None = None  # ... and as carried at the previous cycle
        # Only an estimator that closes loops moves the map frame on purpose; GPS corrections (the EKF) keep
        # the goal carried once, as before.
        self._reanchors = getattr(estimator, "loop_closer", None) is not None
        self._goal_status = "active"
        self._hold_xy: np.ndarray | None = None
        self._ground_z = 0.0
        self._ground_xy: np.ndarray | None = None
        self._last_t_s: float | None = None
        self._phase = Phase.IDLE
        self._slow_since: float | None = None  # since when the seen space has held the speed down
        self._terrain_beyond_since: float | None = None  # since when the ground ahead reads beyond the band
        self._warned_goal: np.ndarray | None = None

    # ------------------------------------------------------------------------------------- sensing
    def _ground_height(self, xy: np.ndarray, yaw: float, speed_mps: float, t_s: float) -> float:
        """Terrain height the altitude is held above, from the mapper's elevation map, slope-limited.

        ``xy`` and ``yaw`` are the vehicle's in the odometry frame, where the map is. The terrain is read
        ``speed / kp_altitude`` ahead along the heading (at most ``ground_lookahead_m``):
        the altitude loop lags a climb of ``slope * speed`` by ``slope * speed / kp``, and reading the terrain
        that far ahead cancels the lag, so the vehicle holds its height above the ground under it on slopes
        (a reading farther ahead, or the higher of several, flies it high on every climb, into the canopies).
        It is read from the mapper's elevation map (:class:`mapping.terrain_map.TerrainMap`: the ground seen
        near, a moment earlier), and where that holds nothing, from the current frame's ground plane (one
        tilted more than ``max_ground_tilt_deg`` is not used): the plane, fitted from 2.4 m ahead on, misses
        the ground under the vehicle by its tilt error times that distance, and by the curvature at the
        bottom of a descent, where the vehicle slows for a waypoint and the estimate, rate-limited, stayed
        0.5-0.7 m low for seconds.
        A reading that jumps (canopy tops or a bush taken for the ground) must not make the vehicle climb
        either, so the estimate changes by at most ``max_terrain_slope`` per metre flown (none while the
        vehicle hovers or climbs over one spot) and stays within ``max_terrain_offset_m`` of home's ground.
        """
        c = self.config
        moved = 0.0 if self._ground_xy is None else float(np.linalg.norm(xy - self._ground_xy))
        self._ground_xy = np.asarray(xy, dtype=float).copy()
        if self.mission.altitude_reference != "terrain":
            return self._ground_z
        lookahead = min(c.ground_lookahead_m, speed_mps / self.follower.config.kp_altitude)
        p = xy + lookahead * np.array([np.cos(yaw), np.sin(yaw)])
        z = self.mapper.terrain.height_at(p[0], p[1])
        plane = getattr(self.mapper.ground, "plane", None)
        if not np.isfinite(z) and plane is not None:
            n, d = np.asarray(plane.normal_world, dtype=float), float(plane.offset_m)
            if abs(n[2]) > np.cos(np.radians(c.max_ground_tilt_deg)):
                z = -(n[0] * p[0] + n[1] * p[1] + d) / n[2]
        if np.isfinite(z):
            limit = c.max_terrain_slope * moved
            self._ground_z += float(np.clip(0.3 * (z - self._ground_z), -limit, limit))
            self._ground_z = float(np.clip(self._ground_z, -c.max_terrain_offset_m, c.max_terrain_offset_m))
            beyond = abs(z) > c.max_terrain_offset_m and abs(self._ground_z) >= c.max_terrain_offset_m - 1e-6
            self._terrain_beyond_since = (self._terrain_beyond_since or t_s) if beyond else None
        return self._ground_z

    def _terrain_ok(self, t_s: float) -> bool:
        """False once the ground ahead has read beyond ``max_terrain_offset_m`` (with the estimate held at
        that bound) for ``terrain_beyond_s``: the altitude limits cannot hold the flight height there."""
        since = self._terrain_beyond_since
        return since is None or t_s - since < self.config.terrain_beyond_s

    def _ingest(self, messages: list[Message]) -> None:
        for message in messages:
            if isinstance(message, StereoFrame) and self._maps and self._airborne():
                self.mapper.prefetch(message)  # the matching overlaps the estimator
            state = self.estimator.process(message)
            if state is None:
                continue
            self.state = state
            self.odometry = self.estimator.odometry_state or state
            self.log.estimated.append(state)
            self.log.odometry.append(self.odometry)
            if self.truth is not None:
                self.log.truth.append(self.truth())
            usable = state.status in (NavStatus.OK, NavStatus.DEGRADED) and self._camera_ok()
            if isinstance(message, StereoFrame) and usable:
                if self._maps and self._airborne():
                    update = self.mapper.update(message, self.odometry.T_world_body)
                    self.log.map_updates += int(update.applied)
                start = time.process_time()
                self.planner.observe(message, self.odometry.T_world_body)
                # A map-less navigator decides in observe; one that decides only every few frames says so.
                if not self.planner.uses_map and getattr(self.planner, "decided", True):
                    self.log.decision_ms.append(1000.0 * (time.process_time() - start))
                self.detector(message, state)

    def _airborne(self) -> bool:
        """Above the height where the camera sees the landing gear (by the latest estimate): frames map."""
        return self.odometry is not None and self.odometry.position_world_m[2] - self._ground_z > 0.8

    def _camera_ok(self) -> bool:
        """The estimator's frames are usable (an estimator without ``camera_ok`` always says so)."""
        return bool(getattr(self.estimator, "camera_ok", True))

    # --------------------------------------------------------------------------------------- cycle
    def step(self) -> Phase:
        """One control cycle; returns the mission phase."""
        start = time.perf_counter()
        self._ingest(self.vehicle.poll())
        t_s = self.vehicle.time_ns() * 1e-9
        dt = 0.1 if self._last_t_s is None else t_s - self._last_t_s
        self._last_t_s = t_s
        state = self.state
        if state is None or not np.all(np.isfinite(state.position_world_m)):
            self.vehicle.send(VelocitySetpoint(np.zeros(3)))
            self.log.cycle_ms.append(1000 * (time.perf_counter() - start))
            return self.machine.phase
        xy = state.position_world_m[:2]
        yaw = float(np.arctan2(state.T_world_body[1, 0], state.T_world_body[0, 0]))
        local = _Local(self.odometry, state)
        speed = float(np.linalg.norm(np.asarray(state.velocity_world_mps, dtype=float)[:2]))
        ground = self._ground_height(local.xy, local.yaw, speed if np.isfinite(speed) else 0.0, t_s)
        self.log.ground_estimate.append((t_s, ground))
        height = local.z - ground
        # The view at the height the altitude loop climbs to, when higher: a canopy over rising ground is an
        # obstacle before the climb reaches it, not once the vehicle is in it.
        self.view.set_vehicle_z(max(local.z, ground + self.mission.altitude_agl_m - self.planner.descent_m))
        if self.machine.phase is Phase.IDLE:
            usable = state.status in (NavStatus.OK, NavStatus.DEGRADED)
            self._ready_since = (self._ready_since or t_s) if usable else None
            if self._ready_since is not None and t_s - self._ready_since >= self.config.ready_s:
                self.machine.start(t_s)
                self._hold_xy = xy.copy()
                self.follower.reset(yaw)
        inputs = MissionInputs(
            t_s,
            xy,
            height,
            state.status,
            self.vehicle.link_ok(),
            self._goal_status,
            self.vehicle.landed(),
            self._camera_ok(),
            self._terrain_ok(t_s),
        )
        command = self.machine.update(inputs)
        self._announce(command.phase)
        t0 = time.perf_counter()
        setpoint = self._setpoint(command, xy, yaw, height, dt, local)
        self.log.planner_ms.append(1000 * (time.perf_counter() - t0))
        self.vehicle.send(setpoint)
        self.log.phases.append(command.phase.value)
        self.log.setpoints.append(np.concatenate([setpoint.velocity_world_mps, [setpoint.yaw_rad or 0.0]]))
        self.log.cycle_ms.append(1000 * (time.perf_counter() - start))
        return command.phase

    def _announce(self, phase: Phase) -> None:
        """Tells the vehicle, once each, that the take-off or the landing begins, or that the flight ends."""
        if phase is self._phase:
            return
        self._phase = phase
        if phase is Phase.TAKEOFF:
            self.vehicle.begin_takeoff(self.mission.altitude_agl_m)
        elif phase is Phase.LAND:
            self.vehicle.begin_landing()
        elif phase is Phase.DONE:
            self.vehicle.end_flight()

    def _hold(self, xy: np.ndarray) -> np.ndarray:
        if self._hold_xy is None:
            self._hold_xy = xy.copy()
        return np.clip(self.config.hold_gain * (self._hold_xy - xy), -0.5, 0.5)

    def _setpoint(self, command, xy, yaw, height, dt, local: _Local) -> VelocitySetpoint:
        c = self.config
        target_height = self.mission.altitude_agl_m
        if command.action is Action.NAVIGATE:
            goal = command.goal_xy
            carried = local.from_world(goal)
            if self._goal is None or not np.allclose(goal, self._goal):
                self._goal = goal.copy()
                self._goal_odom = carried
                self.planner.set_goal(carried, local.xy)
            elif self._reanchors:
                # The map frame moved against odom (a loop closed): the same goal, re-anchored every
                # goal_reanchor_m while the correction moves, and once more where it settles, so the planner
                # does not replan on every correction step.
                moved = float(np.linalg.norm(carried - self._goal_odom))
                settled = (
                    self._last_carried is not None and np.linalg.norm(carried - self._last_carried) < 1e-3
                )
                if moved > c.goal_reanchor_m or (settled and moved > 0.05):
                    self._goal_odom = carried
                    self.planner.set_goal(carried, local.xy)
                    self.log.goals_reanchored += 1
            self._last_carried = carried
            plan = self.planner.step(local.xy)
            self._goal_status = plan.status.value
            if plan.status is PlanStatus.UNREACHABLE:
                index = command.waypoint_index if command.waypoint_index is not None else -1
                self.log.unreachable.append((index, plan.reason))
            self._hold_xy = None
            speed = plan.speed_mps
            if self.planner.uses_map and plan.status is PlanStatus.ACTIVE:
                speed = self._within_seen(plan, local.xy, float(np.linalg.norm(carried - local.xy)))
            direction = local.R_world_odom_2d @ np.asarray(plan.direction_xy, dtype=float)
            target_height -= self.planner.descent_m  # a goal blocked at the flight height is tried lower
            return self.follower.update(direction, speed, target_height - height, dt, yaw)
        self._goal = None
        self._goal_status = "active"
        if command.action is Action.CLIMB:
            vz = float(np.clip(target_height - height, 0.2, c.climb_speed_mps))
            v = self._hold(xy)
            return VelocitySetpoint(np.array([v[0], v[1], vz]), yaw_rad=self.follower.state.yaw_rad)
        if command.action is Action.HOVER:
            sp = self.follower.update(np.zeros(2), 0.0, target_height - height, dt, yaw)
            return sp
        if command.action is Action.LAND:
            v = self._hold(xy)
            return VelocitySetpoint(
                np.array([v[0], v[1], -c.land_speed_mps]), yaw_rad=self.follower.state.yaw_rad
            )
        return VelocitySetpoint(np.zeros(3), yaw_rad=None)

    def _within_seen(self, plan, xy_odom: np.ndarray, d_goal_m: float) -> float:
        """The plan's speed, bounded by the space the map has seen ahead (logged in ``speed_limits``); a
        mission speed not held for ``SLOW_WARNING_S`` in a row is logged once per goal."""
        limit, seen_m = seen_speed_limit(self.planner.config, self.view, xy_odom, plan.direction_xy, d_goal_m)
        speed = min(plan.speed_mps, limit)
        t_s = self._last_t_s or 0.0
        self.log.speed_limits.append((t_s, plan.speed_mps, speed))
        if limit >= plan.speed_mps:
            self._slow_since = None
        elif self._slow_since is None:
            self._slow_since = t_s
        elif t_s - self._slow_since >= SLOW_WARNING_S and self._warned_goal is not self._goal:
            self._warned_goal = self._goal
            logger.warning(
                "mission speed %.1f m/s not held: the map has seen %.1f m ahead, flying %.1f m/s",
                self.mission.speed_mps,
                seen_m,
                speed,
            )
        return speed

    def run(self, on_cycle: Callable[[Phase], None] | None = None) -> FlightLog:
        """Cycles until the mission is done, the vehicle crashed, or ``max_mission_s`` of vehicle time."""
        deadline_ns = self.vehicle.time_ns() + int(self.config.max_mission_s * 1e9)
        while self.vehicle.time_ns() < deadline_ns:
            phase = self.step()
            if on_cycle is not None:
                on_cycle(phase)
            if phase is Phase.DONE:
                break
            if self.vehicle.crashed():
                logger.warning("the vehicle crashed; mission ends")
                break
        else:
            logger.warning("mission loop deadline (%.0f s) reached", self.config.max_mission_s)
        return self.log
