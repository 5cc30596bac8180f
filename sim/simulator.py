"""The simulation loop: one world, one quadrotor, its controller and its sensors, stepped at the IMU rate.

Each :meth:`Simulator.step` advances the vehicle by one IMU period and returns the messages the sensors
produced at the start of that period (an ``ImuSample`` always, a ``GpsFix`` and a ``StereoFrame`` at their own
rates). Ground truth (pose, velocity, IMU biases, collisions, the object list) is kept beside the messages and
never mixed into them, so the same consumers run on simulated and on recorded data.

Contact model: the vehicle is a sphere of ``vehicle.radius_m``. Touching an obstacle is a recorded collision
(:class:`mapping.messages.Collision`) and stops the vehicle where it is (a crash: it stays there). Touching
the terrain is a landing when the vehicle comes down slowly and nearly level, and a collision otherwise.

Walking animals (:mod:`sim.animals`) are moved to the time of each rendered frame before it is rendered and
to the time of each contact check before it is made (their poses are a pure function of ``t_ns``, so both
see the animal where it is at that time); an animal touching the flying vehicle is a collision of kind
``"animal"``, whoever moved into whom. A vehicle on the ground is not checked (as for every obstacle).
"""

from __future__ import annotations

import logging

import numpy as np
import pybullet as p

from mapping.frames import LocalTangentPlane
from mapping.messages import Collision, Message, NavState, StereoFrame
from sim.camera import StereoCamera
from sim.controller import GuidedController, PositionSetpoint, Setpoint
from sim.gps import GpsModel
from sim.imu import ImuModel
from sim.quadrotor import Quadrotor, QuadrotorState
from sim.scenario import Scenario
from sim.world import World, WorldObject

log = logging.getLogger(__name__)

# A touchdown gentler than this is a landing, anything harder a collision with the ground.
LANDING_MAX_DESCENT_MPS = 1.0
LANDING_MAX_HORIZONTAL_MPS = 1.0
LANDING_MAX_TILT_RAD = np.radians(20.0)
# Height of the body origin above the ground when standing on the landing gear.
GEAR_HEIGHT_M = 0.12


class Simulator:
    """Runs a scenario. Call :meth:`close` (or use ``with``) at the end.

    Args:
        scenario: the validated scenario.
        render_stereo: when False, no stereo frames are rendered (fast runs that only need IMU/GPS).
        truth_images: the frames carry the left depth and segmentation (False: images only, as a camera
            served over a link sends).
    """

    def __init__(self, scenario: Scenario, render_stereo: bool = True, truth_images: bool = True) -> None:
        self.scenario = scenario
        # Independent, reproducible streams: adding a sensor does not change another sensor's noise.
        imu_seed, gps_seed = np.random.SeedSequence(scenario.seed).spawn(2)
        self.world = World.build(scenario.world, scenario.seed)
        home = scenario.world.home
        self.tangent_plane = LocalTangentPlane(home.lat_deg, home.lon_deg, home.alt_m)
        self.camera = StereoCamera(scenario.camera, self.world) if render_stereo else None
        self.truth_images = truth_images
        self.quadrotor = Quadrotor(scenario.vehicle)
        self.controller = GuidedController(scenario.controller, scenario.vehicle)
        self.imu = ImuModel(scenario.imu, np.random.default_rng(imu_seed))
        self.gps = GpsModel(scenario.gps, np.random.default_rng(gps_seed), self.tangent_plane)
        self.dt_s = 1.0 / scenario.imu.rate_hz
        self.dt_ns = round(1e9 / scenario.imu.rate_hz)
        self.t_ns = 0
        self._next_frame_ns = 0
        self._next_gps_ns = 0
        self._frame_count = 0
        self._gps_count = 0
        self.collisions: list[Collision] = []
        self.crashed = False
        self.landed = True
        self.setpoint: Setpoint | None = None
        self._drone_body = self._make_collision_body(scenario.vehicle.radius_m)
        self._obstacles = self.world.obstacles()
        self._obstacle_xy = np.array([obj.position_world_m[:2] for obj in self._obstacles]).reshape(-1, 2)
        self._obstacle_radius = np.array([obj.radius_m for obj in self._obstacles])
        self._animals = self.world.animals
        self.reset_on_ground(0.0, 0.0, yaw_rad=0.0)

    def __enter__(self) -> Simulator:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self.camera is not None:
            self.camera.close()
        self.world.close()

    # ------------------------------------------------------------------------------------------ set-up
    def _make_collision_body(self, radius_m: float) -> int:
        client = self.world.client_id
        shape = p.createCollisionShape(p.GEOM_SPHERE, radius=radius_m, physicsClientId=client)
        # Mass 0: the body is moved kinematically to the integrated state; pybullet only answers contacts.
        return p.createMultiBody(0.0, shape, -1, [0, 0, -100.0], physicsClientId=client)

    def reset_on_ground(self, x_m: float, y_m: float, yaw_rad: float = 0.0) -> None:
        """Puts the vehicle at rest on its landing gear at (x, y) with the given ENU yaw."""
        z_m = self.world.terrain_height_m(x_m, y_m) + GEAR_HEIGHT_M
        c, s = np.cos(yaw_rad), np.sin(yaw_rad)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        self.quadrotor.reset(QuadrotorState(np.array([x_m, y_m, z_m]), np.zeros(3), R, np.zeros(3)))
        # The quadrotor rests on its gear too (reset() cleared its flag): else the first step with the
        # thrust commanded above hover integrates a free fall at the spooling motors' low thrust, and the IMU
        # reads ~0 g for that one step before the ground catches the vehicle again.
        self.quadrotor.land_at(z_m)
        self.landed = True
        self.setpoint = PositionSetpoint(np.array([x_m, y_m, z_m]), yaw_rad)

    # ---------------------------------------------------------------------------------------- queries
    @property
    def state(self) -> QuadrotorState:
        return self.quadrotor.state

    @property
    def t_s(self) -> float:
        return self.t_ns * 1e-9

    def ground_truth(self) -> NavState:
        """The true navigation state now (body FLU in world ENU), with the IMU's true biases."""
        s = self.quadrotor.state
        return NavState(
            self.t_ns,
            s.T_world_body,
            s.velocity_world_mps.copy(),
            angular_velocity_body_radps=s.angular_velocity_body_radps.copy(),
            gyro_bias_radps=self.imu.gyro_bias_radps.copy(),
            accel_bias_mps2=self.imu.accel_bias_mps2.copy(),
        )

    def height_above_ground_m(self) -> float:
        s = self.quadrotor.state
        return float(s.position_world_m[2] - self.world.terrain_height_m(*s.position_world_m[:2]))

    # ---------------------------------------------------------------------------------------- stepping
    def set_setpoint(self, setpoint: Setpoint) -> None:
        """Commands the guided-mode controller (position, velocity or RC sticks)."""
        self.setpoint = setpoint

    def step(self) -> list[Message]:
        """Advances one IMU period; returns the messages stamped at the start of the period."""
        messages: list[Message] = []
        state = self.quadrotor.state
        if self.camera is not None and self.t_ns >= self._next_frame_ns:
            if self._animals:
                self.world.move_animals(self.t_ns)
            messages.append(self._render_frame(state.T_world_body))
            self._frame_count += 1
            self._next_frame_ns = round(self._frame_count * 1e9 / self.scenario.camera.rate_hz)
        if self.t_ns >= self._next_gps_ns:
            fix = self.gps.measure(self.t_ns, state.position_world_m, state.velocity_world_mps)
            if fix is not None:
                messages.append(fix)
            self._gps_count += 1
            self._next_gps_ns = round(self._gps_count * 1e9 / self.scenario.gps.rate_hz)

        R_world_body = state.R_world_body.copy()
        acceleration_world_mps2, angular_velocity_body_radps = self._advance_vehicle()
        messages.append(
            self.imu.measure(self.t_ns, R_world_body, acceleration_world_mps2, angular_velocity_body_radps)
        )
        self.t_ns += self.dt_ns
        self._check_contacts()
        return messages

    def run(self, duration_s: float) -> list[Message]:
        """Steps for ``duration_s`` with the current setpoint; returns all messages."""
        messages: list[Message] = []
        for _ in range(round(duration_s / self.dt_s)):
            messages.extend(self.step())
        return messages

    def _advance_vehicle(self) -> tuple[np.ndarray, np.ndarray]:
        """Steps the dynamics; returns the (world acceleration, body rate) held over the step."""
        at_rest = (np.zeros(3), np.zeros(3))
        if self.crashed:
            return at_rest
        thrust_n, body_rate_cmd = self.controller.update(self.quadrotor.state, self.setpoint, self.dt_s)
        if self.landed and thrust_n <= self.quadrotor.hover_thrust_n:
            # Resting on the gear: the ground carries the weight and nothing moves.
            return at_rest
        self.landed = False
        self.quadrotor.step(self.dt_s, thrust_n, body_rate_cmd)
        return self.quadrotor.last_acceleration_world_mps2, self.quadrotor.last_angular_velocity_body_radps

    def _render_frame(self, T_world_body: np.ndarray) -> StereoFrame:
        rendered = self.camera.render(T_world_body, truth=self.truth_images)
        return StereoFrame(
            self.t_ns,
            rendered.image_left,
            rendered.image_right,
            depth_left_m=rendered.depth_left_m,
            segmentation_left=rendered.segmentation_left,
        )

    # ---------------------------------------------------------------------------------------- contacts
    def _check_contacts(self) -> None:
        if self.crashed or self.landed:
            return
        s = self.quadrotor.state
        position = s.position_world_m
        client = self.world.client_id
        p.resetBasePositionAndOrientation(
            self._drone_body, position.tolist(), [0, 0, 0, 1], physicsClientId=client
        )
        for obstacle in self._nearby_obstacles(position):
            if p.getClosestPoints(self._drone_body, obstacle.object_id, 0.0, physicsClientId=client):
                self._record_collision(obstacle.object_id, obstacle.kind)
                self.crashed = True
                self.quadrotor.stop()
                return
        if self._animals and self._touches_an_animal(position):
            return
        ground_z = self.world.terrain_height_m(*position[:2])
        if position[2] - ground_z <= GEAR_HEIGHT_M:
            tilt = np.arccos(np.clip(s.R_world_body[2, 2], -1.0, 1.0))
            gentle = (
                -s.velocity_world_mps[2] <= LANDING_MAX_DESCENT_MPS
                and np.linalg.norm(s.velocity_world_mps[:2]) <= LANDING_MAX_HORIZONTAL_MPS
                and tilt <= LANDING_MAX_TILT_RAD
            )
            if not gentle:
                self._record_collision(self.world.terrain_id, "terrain")
                self.crashed = True
            self.landed = gentle
            self.quadrotor.land_at(ground_z + GEAR_HEIGHT_M)

    def _nearby_obstacles(self, position: np.ndarray) -> list[WorldObject]:
        # A footprint test first, vectorised: exact pybullet queries only for the few obstacles close by.
        reach = self.scenario.vehicle.radius_m + 0.5
        distance = np.hypot(*(self._obstacle_xy - position[:2]).T)
        return [self._obstacles[i] for i in np.flatnonzero(distance <= self._obstacle_radius + reach)]

    def _touches_an_animal(self, position: np.ndarray) -> bool:
        """Checks the animals near the vehicle at the current time; a touch is a crash (True)."""
        # The footprint test needs only the animals' xy; their bodies are moved (all of them, so the world
        # stays at one time) only when one is close enough for an exact query.
        reach = self.scenario.vehicle.radius_m + 0.5
        near = []
        for animal in self._animals:
            xy, _ = animal.path.pose_at(self.t_ns)
            if np.hypot(*(xy - position[:2])) <= animal.shape.footprint_radius_m + reach:
                near.append(animal)
        if not near:
            return False
        self.world.move_animals(self.t_ns)
        client = self.world.client_id
        for animal in near:
            if p.getClosestPoints(self._drone_body, animal.object_id, 0.0, physicsClientId=client):
                self._record_collision(animal.object_id, "animal")
                self.crashed = True
                self.quadrotor.stop()
                return True
        return False

    def _record_collision(self, object_id: int, kind: str) -> None:
        s = self.quadrotor.state
        collision = Collision(
            self.t_ns,
            object_id,
            kind,
            tuple(float(v) for v in s.position_world_m),
            float(np.linalg.norm(s.velocity_world_mps)),
        )
        log.warning("collision with %s (body %d) at t=%.2f s", kind, object_id, self.t_s)
        self.collisions.append(collision)
