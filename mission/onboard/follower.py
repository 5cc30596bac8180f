"""Waypoint follower: a planner's direction and speed limit -> a velocity + yaw setpoint for the vehicle.

Limits (world ENU, body heading = yaw CCW from east):

* horizontal acceleration: the commanded horizontal velocity moves towards the wanted one by at most
  ``max_accel_mps2 * dt`` per cycle;
* yaw rate: the commanded yaw turns towards the direction of travel by at most ``max_yaw_rate_radps * dt``;
* look where you go: the forward camera sees +-``camera_half_fov_rad``; the speed is scaled down as the
  heading error grows and is ``blind_speed_mps`` at most once the direction of travel leaves the view, so
  the vehicle never flies fast into space its map has not seen;
* altitude: a P loop on the altitude error, limited to the climb / descent rates; while the loop asks
  more than those rates (terrain rising or falling faster than the vehicle can follow at this speed), the
  horizontal speed is scaled down by the rate's share of what the loop asks, so the vehicle holds its
  height above the ground instead of flying low into a hillside or high into the canopies.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from mapping.frames import wrap_angle
from mapping.messages import VelocitySetpoint


class FollowerConfig(BaseModel):
    """Follower limits (m/s, m/s^2, rad/s, rad)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    max_speed_mps: float = Field(2.0, gt=0.0)
    max_accel_mps2: float = Field(2.5, gt=0.0)  # ArduCopter's WPNAV_ACCEL default, as the planner brakes
    max_yaw_rate_radps: float = Field(np.radians(60.0), gt=0.0)
    camera_half_fov_rad: float = Field(np.radians(40.0), gt=0.0, lt=np.pi)
    blind_speed_mps: float = Field(0.2, ge=0.0)
    kp_altitude: float = Field(1.0, gt=0.0)
    max_climb_mps: float = Field(1.0, gt=0.0)
    max_descent_mps: float = Field(0.8, gt=0.0)


@dataclass(slots=True)
class FollowerState:
    velocity_xy_mps: np.ndarray
    yaw_rad: float


class WaypointFollower:
    """Stateful: remembers the last command so the limits hold across cycles."""

    def __init__(self, config: FollowerConfig | None = None) -> None:
        self.config = config or FollowerConfig()
        self.state: FollowerState | None = None

    def reset(self, yaw_rad: float, velocity_xy_mps=(0.0, 0.0)) -> None:
        """Starts from the vehicle's current heading and horizontal velocity."""
        self.state = FollowerState(np.asarray(velocity_xy_mps, dtype=float)[:2].copy(), float(yaw_rad))

    def update(
        self,
        direction_xy,
        speed_mps: float,
        altitude_error_m: float,
        dt_s: float,
        yaw_now_rad: float,
    ) -> VelocitySetpoint:
        """One cycle.

        Args:
            direction_xy: unit direction of travel, world ENU (zeros: stop and hold the heading).
            speed_mps: the planner's speed limit.
            altitude_error_m: target minus current altitude (z up), metres.
            dt_s: time since the last cycle, seconds (clamped to [0, 0.5]).
            yaw_now_rad: the vehicle's (estimated) heading, for the view-cone speed scaling.
        """
        c = self.config
        if self.state is None:
            self.reset(yaw_now_rad)
        dt = float(np.clip(dt_s, 0.0, 0.5))
        direction = np.asarray(direction_xy, dtype=float)[:2]
        norm = float(np.linalg.norm(direction))
        yaw_cmd = self.state.yaw_rad
        if norm > 1e-9 and np.isfinite(norm):
            direction = direction / norm
            wanted_yaw = float(np.arctan2(direction[1], direction[0]))
            turn = float(
                np.clip(
                    wrap_angle(wanted_yaw - yaw_cmd), -c.max_yaw_rate_radps * dt, c.max_yaw_rate_radps * dt
                )
            )
            yaw_cmd = float(wrap_angle(yaw_cmd + turn))
            error = abs(wrap_angle(wanted_yaw - (yaw_now_rad if np.isfinite(yaw_now_rad) else yaw_cmd)))
            if error <= c.camera_half_fov_rad:
                scale = float(np.cos(error * (np.pi / 2) / c.camera_half_fov_rad)) ** 0.5
                speed = min(speed_mps, c.max_speed_mps) * max(scale, 0.0)
                speed = max(speed, min(c.blind_speed_mps, speed_mps))
            else:
                speed = min(c.blind_speed_mps, speed_mps)
            wanted = direction * max(speed, 0.0)
        else:
            wanted = np.zeros(2)
        vz_wanted = c.kp_altitude * altitude_error_m
        if np.isfinite(vz_wanted) and abs(vz_wanted) > 1e-9:
            rate = c.max_climb_mps if vz_wanted > 0 else c.max_descent_mps
            wanted = wanted * min(1.0, rate / abs(vz_wanted))
        change = wanted - self.state.velocity_xy_mps
        step = float(np.linalg.norm(change))
        if step > c.max_accel_mps2 * dt:
            change *= c.max_accel_mps2 * dt / step
        velocity_xy = self.state.velocity_xy_mps + change
        self.state = FollowerState(velocity_xy, yaw_cmd)
        vz = float(np.clip(vz_wanted, -c.max_descent_mps, c.max_climb_mps))
        if not np.isfinite(vz):
            vz = 0.0
        return VelocitySetpoint(np.array([velocity_xy[0], velocity_xy[1], vz]), yaw_rad=yaw_cmd)
