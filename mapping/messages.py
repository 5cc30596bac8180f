"""The messages and commands that cross Sylvan's boundaries: sensor and state messages shared by the
simulator, dataset readers and the live drone; the velocity command the navigator sends a vehicle; the
ground-truth records a simulated flight's report reads.

Every sensor and state message carries ``t_ns`` (int nanoseconds; the simulator starts at 0). Vectors are
numpy arrays of float64 with their frame in the field name. Constructors check shapes and types and raise
``ValueError`` naming the field; they do not reject NaN values, because recorded data can hold them:
consumers call ``is_finite()`` and degrade as documented instead of crashing.
"""

from __future__ import annotations

import enum
import heapq
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field

import numpy as np


def _vector(name: str, value, size: int) -> np.ndarray:
    array = np.asarray(value, dtype=float)
    if array.shape != (size,):
        raise ValueError(f"{name} must have shape ({size},), got {array.shape}")
    return array


def _timestamp(t_ns) -> int:
    if isinstance(t_ns, bool) or not isinstance(t_ns, int | np.integer):
        raise ValueError(f"t_ns must be an integer number of nanoseconds, got {t_ns!r}")
    return int(t_ns)


def _image(name: str, value) -> np.ndarray:
    if not isinstance(value, np.ndarray) or value.ndim not in (2, 3) or value.size == 0:
        raise ValueError(f"{name} must be a non-empty HxW or HxWxC numpy array")
    return value


@dataclass(slots=True)
class StereoFrame:
    """A rectified (or raw) stereo pair taken at one instant.

    Attributes:
        t_ns: capture time, ns.
        image_left: cam0 image, HxW grey or HxWx3 RGB, uint8.
        image_right: cam1 image, same shape as ``image_left``.
        depth_left_m: optional ground-truth depth along the cam0 optical axis (z), metres, HxW float32.
        segmentation_left: optional ground-truth object id per cam0 pixel, HxW int32 (-1 = sky).
    """

    t_ns: int
    image_left: np.ndarray
    image_right: np.ndarray
    depth_left_m: np.ndarray | None = None
    segmentation_left: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.t_ns = _timestamp(self.t_ns)
        _image("image_left", self.image_left)
        _image("image_right", self.image_right)
        if self.image_left.shape != self.image_right.shape:
            raise ValueError(
                f"image_left {self.image_left.shape} and image_right {self.image_right.shape} differ in shape"
            )
        for name in ("depth_left_m", "segmentation_left"):
            extra = getattr(self, name)
            if extra is not None and extra.shape != self.image_left.shape[:2]:
                raise ValueError(
                    f"{name} shape {extra.shape} does not match image {self.image_left.shape[:2]}"
                )


@dataclass(slots=True)
class ImuSample:
    """One IMU sample in the body (FLU) frame.

    Attributes:
        t_ns: sample time, ns.
        angular_velocity_body_radps: gyro, rad/s, body FLU.
        specific_force_body_mps2: accelerometer (acceleration minus gravity), m/s^2, body FLU;
            +9.81 on z when level and at rest.
    """

    t_ns: int
    angular_velocity_body_radps: np.ndarray
    specific_force_body_mps2: np.ndarray

    def __post_init__(self) -> None:
        self.t_ns = _timestamp(self.t_ns)
        self.angular_velocity_body_radps = _vector(
            "angular_velocity_body_radps", self.angular_velocity_body_radps, 3
        )
        self.specific_force_body_mps2 = _vector("specific_force_body_mps2", self.specific_force_body_mps2, 3)

    def is_finite(self) -> bool:
        return bool(
            np.all(np.isfinite(self.angular_velocity_body_radps))
            and np.all(np.isfinite(self.specific_force_body_mps2))
        )


@dataclass(slots=True)
class GpsFix:
    """A GNSS position fix.

    Attributes:
        t_ns: fix time, ns.
        latitude_deg, longitude_deg: WGS84, degrees.
        altitude_m: metres above the WGS84 ellipsoid.
        horizontal_accuracy_m, vertical_accuracy_m: 1-sigma accuracy the receiver reports, metres.
        velocity_enu_mps: optional velocity in local ENU, m/s.
        num_satellites: satellites used, or 0 when unknown.
    """

    t_ns: int
    latitude_deg: float
    longitude_deg: float
    altitude_m: float
    horizontal_accuracy_m: float = 1.5
    vertical_accuracy_m: float = 3.0
    velocity_enu_mps: np.ndarray | None = None
    num_satellites: int = 0

    def __post_init__(self) -> None:
        self.t_ns = _timestamp(self.t_ns)
        if self.velocity_enu_mps is not None:
            self.velocity_enu_mps = _vector("velocity_enu_mps", self.velocity_enu_mps, 3)
        if not (self.horizontal_accuracy_m > 0.0 and self.vertical_accuracy_m > 0.0):
            raise ValueError("horizontal_accuracy_m and vertical_accuracy_m must be positive")

    def is_finite(self) -> bool:
        return bool(
            np.all(np.isfinite([self.latitude_deg, self.longitude_deg, self.altitude_m]))
            and abs(self.latitude_deg) <= 90.0
            and abs(self.longitude_deg) <= 180.0
        )


class NavStatus(enum.Enum):
    """Health of a navigation estimate."""

    INITIALISING = "initialising"
    OK = "ok"
    DEGRADED = "degraded"  # running on IMU propagation or with few features; covariance is growing
    LOST = "lost"


@dataclass(slots=True)
class NavState:
    """A navigation state estimate (or ground truth) of the body in the world frame.

    Attributes:
        t_ns: state time, ns.
        T_world_body: 4x4 pose of the body (FLU) in the world (local ENU).
        velocity_world_mps: body velocity in world ENU, m/s.
        angular_velocity_body_radps: body rate, rad/s, body FLU (zeros when not estimated).
        covariance: optional 9x9 covariance of [position_m, rotation_rad (body-frame tangent), velocity_mps].
        gyro_bias_radps, accel_bias_mps2: IMU bias estimates (zeros when not estimated).
        status: health of the estimate.
    """

    t_ns: int
    T_world_body: np.ndarray
    velocity_world_mps: np.ndarray
    angular_velocity_body_radps: np.ndarray = field(default_factory=lambda: np.zeros(3))
    covariance: np.ndarray | None = None
    gyro_bias_radps: np.ndarray = field(default_factory=lambda: np.zeros(3))
    accel_bias_mps2: np.ndarray = field(default_factory=lambda: np.zeros(3))
    status: NavStatus = NavStatus.OK

    def __post_init__(self) -> None:
        self.t_ns = _timestamp(self.t_ns)
        self.T_world_body = np.asarray(self.T_world_body, dtype=float)
        if self.T_world_body.shape != (4, 4):
            raise ValueError(f"T_world_body must be 4x4, got {self.T_world_body.shape}")
        self.velocity_world_mps = _vector("velocity_world_mps", self.velocity_world_mps, 3)
        self.angular_velocity_body_radps = _vector(
            "angular_velocity_body_radps", self.angular_velocity_body_radps, 3
        )
        self.gyro_bias_radps = _vector("gyro_bias_radps", self.gyro_bias_radps, 3)
        self.accel_bias_mps2 = _vector("accel_bias_mps2", self.accel_bias_mps2, 3)
        if self.covariance is not None:
            self.covariance = np.asarray(self.covariance, dtype=float)
            if self.covariance.shape != (9, 9):
                raise ValueError(f"covariance must be 9x9, got {self.covariance.shape}")
        if not isinstance(self.status, NavStatus):
            raise ValueError(f"status must be a NavStatus, got {self.status!r}")

    @property
    def position_world_m(self) -> np.ndarray:
        return self.T_world_body[:3, 3]


Message = StereoFrame | ImuSample | GpsFix | NavState


def merge_by_time(*streams: Iterable[Message]) -> Iterator[Message]:
    """Merges time-ordered message streams into one stream ordered by ``t_ns`` (stable on ties)."""
    return heapq.merge(*streams, key=lambda message: message.t_ns)


@dataclass
class VelocitySetpoint:
    """The navigator's command to a vehicle: fly at a velocity (ArduCopter GUIDED velocity + yaw target).

    Attributes:
        velocity_world_mps: target velocity in world ENU, m/s (the vehicle clamps it to its speed limits).
        yaw_rate_radps: heading rate (ENU, CCW positive), rad/s; used when ``yaw_rad`` is None.
        yaw_rad: heading target (ENU, CCW from east), rad; overrides ``yaw_rate_radps``.
    """

    velocity_world_mps: np.ndarray
    yaw_rate_radps: float = 0.0
    yaw_rad: float | None = None


@dataclass(frozen=True, slots=True)
class Collision:
    """A contact of a simulated vehicle with something it should not have touched (ground truth, report only).

    Attributes:
        t_ns: time of first contact, ns.
        object_id: simulator body id of the obstacle (the terrain's id for ground strikes; -1 when unknown).
        kind: the obstacle's kind ("tree", "rock", "bush", "specimen", "terrain").
        position_world_m: vehicle position at contact, ENU.
        speed_mps: vehicle speed at contact.
    """

    t_ns: int
    object_id: int
    kind: str
    position_world_m: tuple[float, float, float]
    speed_mps: float


@dataclass(frozen=True, slots=True)
class TruthRecord:
    """A simulator's ground truth at one instant, for the flight report only: a navigator must never read it.

    Attributes:
        state: the true state (body FLU in world ENU: ``T_world_body``, ``velocity_world_mps``) at its
            ``t_ns``.
        collisions: every collision since the simulation started, oldest first.
        crashed: whether the vehicle has crashed (it stays where it hit).
    """

    state: NavState
    collisions: tuple[Collision, ...] = ()
    crashed: bool = False
