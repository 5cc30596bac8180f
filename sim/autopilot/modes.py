"""ArduCopter-like flight logic on top of :class:`sim.simulator.Simulator`, independent of MAVLink.

:class:`CopterLogic` owns what an ArduCopter vehicle decides by itself: the flight mode, arming and its
pre-arm checks, home, the guided targets, RC overrides, the failsafes and the landing detector. Every
IMU period the simulated autopilot calls :meth:`CopterLogic.update`, which turns the mode and its inputs into
a setpoint of :mod:`sim.controller` (world ENU, body FLU). MAVLink and NED/FRD live in
:mod:`sim.autopilot.server`.

Behaviour (the subset of ArduCopter 4.x that Sylvan needs; parameter names in brackets):

* Modes (custom_mode numbers of ArduCopter): STABILIZE 0, ALT_HOLD 2, AUTO 3, GUIDED 4, LOITER 5, RTL 6,
  LAND 9, BRAKE 17. Others are refused ("unsupported").
* Arming: only in STABILIZE, ALT_HOLD, GUIDED, LOITER; needs a 3D GPS fix (when ``require_gps``), the
  vehicle inside the fence, throttle low for the RC modes, no injected pre-arm failure; ``force`` skips
  the checks (ArduPilot's magic 21196). Reasons come back as ArduPilot's ``PreArm:``/``Arm:`` texts.
  Home is set where the vehicle arms. Landed and idle for ``disarm_delay_s`` -> auto disarm [DISARM_DELAY].
* GUIDED: take-off to a height above home, then position / velocity targets (velocity targets time out
  after ``guided_velocity_timeout_s`` and the vehicle brakes, as ArduCopter does after 3 s).
* ALT_HOLD / STABILIZE: RC sticks (:class:`sim.controller.StickInput`). STABILIZE throttle is mapped like
  ArduCopter's (mid stick = hover thrust). LOITER: holds position, sticks move it.
* RTL: climb to ``rtl_alt_m`` above home (or stay higher), fly home, land, disarm. LAND: descend at
  ``land_speed_high_mps`` down to ``land_alt_low_m`` above ground, then ``land_speed_mps``; disarm on
  touchdown.
* RC override (RC_CHANNELS_OVERRIDE semantics are decoded by the caller): a channel keeps its override for
  ``rc_override_timeout_s`` of wall time after the last message [RC_OVERRIDE_TIME]. Without an override the
  simulated transmitter rests with sticks centred and the throttle at ``rc_rest_throttle_pwm`` (1500 = hold)
  in ALT_HOLD/LOITER and at 1000 (motors idle) in STABILIZE.
* Failsafes (GCS heartbeat loss, geofence, battery): :mod:`sim.autopilot.failsafes`. Waypoint speeds and
  the heading on the way (WPNAV_*, WP_YAW_BEHAVIOR): :mod:`sim.autopilot.navigation`, used by AUTO, RTL,
  DO_REPOSITION and GUIDED position targets.
* ARMING_CHECK 0 skips the ``PreArm:`` checks; the ``Arm:`` checks (mode, throttle) always run.

Link timeouts (GCS heartbeat, RC override, velocity targets) are wall-clock: a ground station sends in wall
time even when the simulation runs faster. Vehicle timers (auto disarm, telemetry) are simulated time.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from mapping.messages import VelocitySetpoint
from sim.autopilot.battery import Battery, BatteryLevel
from sim.autopilot.config import AutopilotConfig
from sim.autopilot.copter_enums import CopterMode, Severity
from sim.autopilot.failsafes import check_failsafes, fence_breach
from sim.autopilot.navigation import SpeedOverride, waypoint_setpoint
from sim.controller import PositionSetpoint, StickInput, StickMode
from sim.simulator import Simulator

log = logging.getLogger(__name__)

ARMING_FORCE_MAGIC = 21196
IDLE = StickInput(throttle_pwm=1000.0, mode=StickMode.STABILIZE)  # motors at idle: cannot lift off


ARMABLE_MODES = {CopterMode.STABILIZE, CopterMode.ALT_HOLD, CopterMode.GUIDED, CopterMode.LOITER}
RC_MODES = {CopterMode.STABILIZE, CopterMode.ALT_HOLD, CopterMode.LOITER}


@dataclass
class GuidedTarget:
    """The latest GUIDED target: a position (world ENU) or a velocity (world ENU) with its wall time."""

    position_world_m: np.ndarray | None = None
    velocity_world_mps: np.ndarray | None = None
    yaw_rad: float | None = None
    yaw_rate_radps: float = 0.0
    received_wall_s: float = 0.0
    auto_yaw: bool = False  # no heading given: WP_YAW_BEHAVIOR decides (DO_REPOSITION, GUIDED items)


class CopterLogic:
    """The ArduCopter-like decisions for one simulated vehicle (see the module docstring).

    Args:
        simulator: the vehicle's simulator (its setpoint is written every :meth:`update`).
        config: behaviour.
        clock: wall clock, s (injectable for tests).
    """

    def __init__(self, simulator: Simulator, config: AutopilotConfig, clock=time.monotonic) -> None:
        self.sim = simulator
        self.config = config
        self.clock = clock
        self.mode = CopterMode.STABILIZE
        self.armed = False
        self.home_world_m = simulator.state.position_world_m.copy()
        self.events: list[tuple[Severity, str]] = []
        self.injected_prearm_failures: list[str] = []
        self.gps_ok = True
        self.failsafe_active = False
        self.fence_breached: str | None = None
        self.battery = Battery(config.battery_capacity_mah)
        self.battery_level_acted = BatteryLevel.OK
        self.speed_override = SpeedOverride()
        self.last_gcs_heartbeat_wall_s: float | None = None
        self._rc: dict[int, tuple[int, float]] = {}  # channel -> (pwm, wall time of last message)
        self._guided = GuidedTarget()
        self._takeoff_alt_m: float | None = None
        self._hold_world_m: np.ndarray | None = None
        self._rtl_phase = ""
        self._land_xy: np.ndarray | None = None
        self._landed_idle_since_ns: int | None = None
        self.mission = None  # set by the autopilot: an object with .update(logic) -> setpoint | None

    # ------------------------------------------------------------------------------------ events
    def say(self, severity: Severity, text: str) -> None:
        """Queues a STATUSTEXT for the ground station (and logs it)."""
        log.info("autopilot: %s", text)
        self.events.append((severity, text))

    # --------------------------------------------------------------------------------------- RC
    def set_rc_override(self, channel: int, pwm: int | None) -> None:
        """Overrides channel 1-18 with ``pwm`` (microseconds), or releases it when ``pwm`` is None."""
        if pwm is None:
            self._rc.pop(channel, None)
        else:
            self._rc[channel] = (int(pwm), self.clock())

    def active_overrides(self) -> dict[int, int]:
        """Channels currently overridden (expired ones dropped): channel -> PWM."""
        now = self.clock()
        timeout = self.config.rc_override_timeout_s
        for channel in [c for c, (_, t) in self._rc.items() if now - t > timeout]:
            del self._rc[channel]
            log.info("RC override of channel %d expired", channel)
        return {c: pwm for c, (pwm, _) in self._rc.items()}

    def rc_value(self, channel: int, overrides: dict[int, int] | None = None) -> float:
        """Effective PWM of a channel: its override, else the simulated transmitter's rest position."""
        overrides = self.active_overrides() if overrides is None else overrides
        if channel in overrides:
            return float(np.clip(overrides[channel], 800, 2200))
        if channel == 3:
            return 1000.0 if self.mode is CopterMode.STABILIZE else self.config.rc_rest_throttle_pwm
        return 1500.0

    # ------------------------------------------------------------------------------------ queries
    @property
    def height_above_home_m(self) -> float:
        return float(self.sim.state.position_world_m[2] - self.home_world_m[2])

    @property
    def landed(self) -> bool:
        return bool(self.sim.landed or self.sim.crashed)

    def _outside_fence(self) -> str | None:
        return fence_breach(self)

    # --------------------------------------------------------------------------------- commands
    def set_mode(self, mode: int) -> tuple[bool, str]:
        """Changes the flight mode; returns (accepted, reason)."""
        try:
            new = CopterMode(int(mode))
        except ValueError:
            return False, f"Flight mode {mode} not supported"
        if new is CopterMode.AUTO and (self.mission is None or not self.mission.has_items()):
            return False, "AUTO needs an uploaded mission"
        if new in (CopterMode.RTL, CopterMode.AUTO, CopterMode.GUIDED, CopterMode.LOITER) and not self.gps_ok:
            return False, f"{new.name} needs a GPS position"
        self._enter(new)
        return True, ""

    def _enter(self, mode: CopterMode) -> None:
        position = self.sim.state.position_world_m.copy()
        self.mode = mode
        self._hold_world_m = position
        self._guided = GuidedTarget(position_world_m=position, received_wall_s=self.clock())
        self._takeoff_alt_m = None
        self._rtl_phase = "climb"
        self._land_xy = position[:2].copy()
        self.speed_override = SpeedOverride()
        if mode is CopterMode.AUTO:
            self.mission.start()
        log.info("mode %s", mode.name)

    def prearm_failures(self, overrides: dict[int, int] | None = None) -> list[str]:
        """ArduPilot-style reasons why arming would be refused now (empty when it may arm)."""
        reasons = [f"PreArm: {text}" for text in self.injected_prearm_failures]
        if self.config.require_gps and not self.gps_ok:
            reasons.append("PreArm: Need 3D Fix")
        if self._outside_fence():
            reasons.append("PreArm: Vehicle outside fence")
        if self.battery.level is not BatteryLevel.OK:
            reasons.append("PreArm: Battery failsafe")
        if self.config.arming_check == 0:  # ARMING_CHECK 0: no pre-arm checks, the arming checks still run
            reasons = []
        if self.mode not in ARMABLE_MODES:
            reasons.append("Arm: Mode not armable")
        throttle = self.rc_value(3, overrides)
        if self.mode is CopterMode.STABILIZE and throttle > 1100.0:
            reasons.append("Arm: Throttle too high")
        if (
            self.mode in (CopterMode.ALT_HOLD, CopterMode.LOITER)
            and throttle > 1500.0 + self.config.throttle_deadzone_pwm
        ):
            reasons.append("Arm: Throttle too high")
        if self.sim.crashed:
            reasons.append("PreArm: Vehicle crashed")
        return reasons

    def arm(self, force: bool = False) -> tuple[bool, list[str]]:
        """Arms (after the pre-arm checks unless ``force``); returns (armed, reasons)."""
        if self.armed:
            return True, []
        reasons = [] if force else self.prearm_failures()
        if reasons:
            for reason in reasons:
                self.say(Severity.CRITICAL, reason)
            return False, reasons
        self.armed = True
        self.home_world_m = self.sim.state.position_world_m.copy()
        self._landed_idle_since_ns = self.sim.t_ns
        self._enter(self.mode)
        self.say(Severity.INFO, "Arming motors")
        return True, []

    def disarm(self, reason: str = "Disarming motors", force: bool = False) -> tuple[bool, str]:
        """Disarms; in flight only with ``force`` (motors stop: the vehicle falls)."""
        if not self.armed:
            return True, ""
        if not self.landed and not force:
            return False, "Disarm: vehicle is flying (use force)"
        self.armed = False
        self._takeoff_alt_m = None
        self.say(Severity.INFO, reason)
        return True, ""

    def takeoff(self, altitude_m: float) -> tuple[bool, str]:
        """GUIDED take-off to ``altitude_m`` above home."""
        if self.mode is not CopterMode.GUIDED:
            return False, "Takeoff needs GUIDED mode"
        if not self.armed:
            return False, "Takeoff needs an armed vehicle"
        if not self.landed:
            return False, "Takeoff: already flying"
        if not (0.5 <= altitude_m <= 500.0) or not np.isfinite(altitude_m):
            return False, f"Takeoff altitude {altitude_m} m is out of range"
        self._takeoff_alt_m = float(altitude_m)
        target = self.home_world_m.copy()
        target[:2] = self.sim.state.position_world_m[:2]
        target[2] += altitude_m
        self._guided = GuidedTarget(position_world_m=target, received_wall_s=self.clock())
        return True, ""

    def guided_position(
        self,
        position_world_m: np.ndarray,
        yaw_rad: float | None,
        auto_yaw: bool = False,
        velocity_world_mps: np.ndarray | None = None,
    ) -> bool:
        """A GUIDED position target (world ENU, m); ignored outside GUIDED or on the ground.

        Args:
            yaw_rad: heading to hold (ENU, rad); None keeps the heading, or with ``auto_yaw`` lets
                WP_YAW_BEHAVIOR turn the vehicle toward the target (DO_REPOSITION, GUIDED mission items).
            velocity_world_mps: velocity feed-forward (SET_POSITION_TARGET with position and velocity).
        """
        if self.mode is not CopterMode.GUIDED or (self.landed and self._takeoff_alt_m is None):
            return False
        self._guided = GuidedTarget(
            np.asarray(position_world_m, float), velocity_world_mps, yaw_rad, 0.0, self.clock(), auto_yaw
        )
        return True

    def guided_target_world_m(self) -> np.ndarray:
        """The GUIDED position target now (world ENU, m); the vehicle's position when it has none."""
        target = self._guided.position_world_m
        return (self.sim.state.position_world_m if target is None else target).copy()

    def change_speed(self, speed_type: int, speed_mps: float) -> tuple[bool, str]:
        """DO_CHANGE_SPEED: 0/1 horizontal (air/ground speed), 2 climb, 3 descent; -1 or -2 = the parameter's.

        Returns:
            (accepted, reason). Kept until the next mode change, as ArduCopter does.
        """
        if speed_type not in (0, 1, 2, 3) or not np.isfinite(speed_mps):
            return False, f"Change speed: type {speed_type} unsupported"
        value = None if speed_mps in (-1.0, -2.0) else float(speed_mps)
        if value is not None and value <= 0.0:
            return False, f"Change speed: {speed_mps:g} m/s refused"
        if speed_type in (0, 1):
            self.speed_override.xy_mps = value
        elif speed_type == 2:
            self.speed_override.up_mps = value
        else:
            self.speed_override.down_mps = value
        return True, ""

    def guided_velocity(
        self, velocity_world_mps: np.ndarray, yaw_rad: float | None, yaw_rate_radps: float
    ) -> bool:
        """A GUIDED velocity target (world ENU, m/s); ignored outside GUIDED or on the ground."""
        if self.mode is not CopterMode.GUIDED or (self.landed and self._takeoff_alt_m is None):
            return False
        self._guided = GuidedTarget(
            None, np.asarray(velocity_world_mps, float), yaw_rad, float(yaw_rate_radps), self.clock()
        )
        return True

    def gcs_heartbeat(self) -> None:
        self.last_gcs_heartbeat_wall_s = self.clock()
        if self.failsafe_active:
            self.failsafe_active = False
            self.say(Severity.NOTICE, "GCS Failsafe Cleared")

    # ------------------------------------------------------------------------------------ update
    def update(self) -> None:
        """Decides the setpoint for the next IMU period and runs the failsafes and auto-disarm."""
        self._check_failsafes()
        overrides = self.active_overrides() if self._rc else {}
        setpoint = self._setpoint(overrides) if self.armed else IDLE
        self.sim.set_setpoint(setpoint)
        self._auto_disarm(setpoint)

    def _check_failsafes(self) -> None:
        hover = self.sim.quadrotor.hover_thrust_n
        self.battery.capacity_mah = self.config.battery_capacity_mah  # BATT_CAPACITY may change in flight
        self.battery.update(self.sim.state.thrust_n / hover, self.armed, self.sim.dt_s)
        check_failsafes(self)

    def _auto_disarm(self, setpoint) -> None:
        if not self.armed:
            return
        if not self.sim.landed:
            self._landed_idle_since_ns = None
            return
        if self.mode is CopterMode.LAND or (self.mode is CopterMode.RTL and self._rtl_phase == "land"):
            self.disarm("Land complete: Disarming")
            return
        if setpoint is not IDLE:
            self._landed_idle_since_ns = None
            return
        if self._landed_idle_since_ns is None:
            self._landed_idle_since_ns = self.sim.t_ns
        delay = self.config.disarm_delay_s
        if delay > 0.0 and (self.sim.t_ns - self._landed_idle_since_ns) * 1e-9 >= delay:
            self.disarm("Disarming motors (auto disarm)")

    # ---------------------------------------------------------------------------------- setpoints
    def _setpoint(self, overrides: dict[int, int]):
        mode = self.mode
        if mode is CopterMode.GUIDED:
            return self._guided_setpoint()
        if mode is CopterMode.STABILIZE:
            return self._sticks(overrides, StickMode.STABILIZE)
        if mode is CopterMode.ALT_HOLD:
            return self._sticks(overrides, StickMode.ALT_HOLD)
        if mode is CopterMode.LOITER:
            return self._loiter(overrides)
        if mode is CopterMode.LAND:
            return self._land(self._land_xy)
        if mode is CopterMode.RTL:
            return self._rtl()
        if mode is CopterMode.AUTO:
            setpoint = self.mission.update(self)
            return setpoint if setpoint is not None else IDLE
        return PositionSetpoint(self._hold_world_m.copy())  # BRAKE

    def _guided_setpoint(self):
        g = self._guided
        if self.landed and self._takeoff_alt_m is None:
            return IDLE
        if g.velocity_world_mps is not None and g.position_world_m is None:
            if self.clock() - g.received_wall_s > self.config.guided_velocity_timeout_s:
                self._guided = GuidedTarget(
                    self.sim.state.position_world_m.copy(), received_wall_s=self.clock()
                )
                return PositionSetpoint(self._guided.position_world_m.copy())
            return VelocitySetpoint(g.velocity_world_mps.copy(), g.yaw_rate_radps, g.yaw_rad)
        if self._takeoff_alt_m is not None and self.height_above_home_m >= 0.95 * self._takeoff_alt_m:
            self._takeoff_alt_m = None  # take-off complete: position targets from now on
        if g.auto_yaw:
            return waypoint_setpoint(self, g.position_world_m)
        setpoint = waypoint_setpoint(self, g.position_world_m, g.yaw_rad)
        setpoint.yaw_rad = g.yaw_rad  # an explicit target's heading (or none): no auto yaw
        setpoint.velocity_world_mps = g.velocity_world_mps
        return setpoint

    def _stabilize_throttle(self, pwm: float) -> float:
        """ArduCopter throttle curve (mid stick = hover) re-expressed as the sim's linear throttle PWM."""
        stick = float(np.clip((pwm - 1000.0) / 1000.0, 0.0, 1.0))
        hover = self.sim.quadrotor.hover_thrust_n / self.sim.quadrotor.max_thrust_n
        thrust = stick / 0.5 * hover if stick <= 0.5 else hover + (stick - 0.5) / 0.5 * (1.0 - hover)
        return 1000.0 + 1000.0 * thrust

    def _sticks(self, overrides: dict[int, int], mode: StickMode):
        throttle = self.rc_value(3, overrides)
        if self.landed and (
            (mode is StickMode.ALT_HOLD and throttle <= 1500.0 + self.config.throttle_deadzone_pwm)
            or (mode is StickMode.STABILIZE and throttle <= 1100.0)
        ):
            return IDLE
        if mode is StickMode.STABILIZE:
            throttle = self._stabilize_throttle(throttle)
        return StickInput(
            throttle_pwm=throttle,
            roll_pwm=self.rc_value(1, overrides),
            pitch_pwm=self.rc_value(2, overrides),
            yaw_pwm=self.rc_value(4, overrides),
            mode=mode,
        )

    def _loiter(self, overrides: dict[int, int]):
        cfg = self.config
        throttle = self.rc_value(3, overrides)
        if self.landed and throttle <= 1500.0 + cfg.throttle_deadzone_pwm:
            self._hold_world_m = self.sim.state.position_world_m.copy()
            return IDLE

        def fraction(pwm: float, deadzone: float) -> float:
            offset = float(np.clip(pwm, 1000.0, 2000.0)) - 1500.0
            return (
                0.0
                if abs(offset) <= deadzone
                else float(np.sign(offset) * (abs(offset) - deadzone) / (500.0 - deadzone))
            )

        right = fraction(self.rc_value(1, overrides), 20.0)
        forward = -fraction(self.rc_value(2, overrides), 20.0)
        climb = fraction(throttle, cfg.throttle_deadzone_pwm)
        yaw_stick = fraction(self.rc_value(4, overrides), 20.0)
        if right == forward == climb == yaw_stick == 0.0:
            return PositionSetpoint(self._hold_world_m.copy())
        yaw = self.sim.state.yaw_rad
        c, s = np.cos(yaw), np.sin(yaw)
        # Body forward / right (FLU: right is -y) into world ENU.
        v_xy = cfg.loiter_speed_mps * (forward * np.array([c, s]) + right * np.array([s, -c]))
        controller = self.sim.scenario.controller
        vz = climb * (controller.max_speed_up_mps if climb > 0 else controller.max_speed_down_mps)
        self._hold_world_m = self.sim.state.position_world_m.copy()
        return VelocitySetpoint(np.array([v_xy[0], v_xy[1], vz]), -yaw_stick * controller.max_yaw_rate_radps)

    def _land(self, xy: np.ndarray):
        position = self.sim.state.position_world_m
        agl = self.sim.height_above_ground_m()
        speed = (
            self.config.land_speed_high_mps
            if agl > self.config.land_alt_low_m
            else self.config.land_speed_mps
        )
        target = np.array([xy[0], xy[1], position[2]])
        return PositionSetpoint(target, None, np.array([0.0, 0.0, -speed]))

    def _rtl(self):
        position = self.sim.state.position_world_m
        home = self.home_world_m
        return_z = max(home[2] + self.config.rtl_alt_m, float(self._hold_world_m[2]))
        if self.landed:
            return IDLE
        if self._rtl_phase == "climb":
            if position[2] >= return_z - 0.5:
                self._rtl_phase = "return"
            climb_to = np.array([self._hold_world_m[0], self._hold_world_m[1], return_z])
            return waypoint_setpoint(self, climb_to, rtl=True)  # at WPNAV_SPEED_UP, heading kept
        if self._rtl_phase == "return":
            target = np.array([home[0], home[1], return_z])
            close = np.linalg.norm(position[:2] - home[:2]) < 0.5 * self.config.wp_radius_m
            if close and np.linalg.norm(self.sim.state.velocity_world_mps) < 0.5:
                self._rtl_phase = "land"
                self.say(Severity.INFO, "RTL: landing")
            return waypoint_setpoint(self, target, rtl=True, speed_xy_mps=self.config.rtl_speed_mps or None)
        return self._land(home[:2])
