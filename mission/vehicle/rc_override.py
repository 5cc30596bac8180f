"""Flying an ArduCopter by RC override, as a transmitter would, and the same flights in GUIDED mode.

The RC routines fly in ALT_HOLD: :func:`rc_takeoff` ramps the throttle up to 95 % of the target height,
easing off as it nears it, :class:`AltitudeHold` keeps the height in a thread with small throttle
corrections, :func:`rc_move` nudges roll (ch1), pitch (ch2) or yaw (ch4) for a time, and :func:`rc_land`
ramps the throttle down to 13 cm above home before switching to LAND. What keeps them safe:

* :class:`RcOverride` re-sends the overrides at ``rate_hz`` (ArduPilot drops an override after
  RC_OVERRIDE_TIME, 3 s by default, so a single message is not enough), and on leaving its ``with`` block,
  normally or by an exception, releases every channel (:meth:`mission.vehicle.rc_channels.RcChannels.release`)
  several times, because the link may drop one.
* Every loop has a deadline and raises :class:`mission.vehicle.connection.VehicleTimeoutError` naming
  what it waited for.
* The altitude-hold thread stops on :meth:`AltitudeHold.stop` (and on the context manager's exit).

Small nudges command no motion: ArduCopter's stick deadzone (RCx_DZ, 20 PWM on ch1/2/4) and the simulator's
(10 PWM) swallow a +-5 PWM move; the amplitude is a parameter.

GUIDED equivalents (:func:`guided_takeoff`, :func:`guided_hold`, :func:`guided_move`, :func:`guided_land`)
do the same flight with position targets.
"""

from __future__ import annotations

import logging
import threading
import time

import numpy as np

from mapping.errors import VehicleError
from mission.vehicle.connection import VehicleTimeoutError
from mission.vehicle.vehicle import Vehicle

log = logging.getLogger(__name__)

CENTRE_PWM = 1500
ROLL, PITCH, THROTTLE, YAW = 1, 2, 3, 4
TAKEOFF_FRACTION = 0.95
LANDING_FLOOR_M = 0.13
THROTTLE_DEADZONE_PWM = 100  # ArduCopter's THR_DZ default: a stick within it holds the height


class RcOverride:
    """Holds RC overrides on a vehicle and always releases them.

    Args:
        vehicle: the connected vehicle.
        rate_hz: how often the current overrides are re-sent.
        release_repeats: how many release messages are sent on exit.
    """

    def __init__(self, vehicle: Vehicle, rate_hz: float = 10.0, release_repeats: int = 3) -> None:
        self.vehicle = vehicle
        self.period_s = 1.0 / rate_hz
        self.release_repeats = release_repeats
        self._channels: dict[int, int] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def __enter__(self) -> RcOverride:
        self._stop.clear()
        self._thread = threading.Thread(target=self._loop, name="rc-override", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.release()

    def set(self, **channels: int) -> None:
        """Sets channels by number or name: ``set(ch3=1600)`` or ``set(throttle=1600, yaw=1505)``."""
        names = {"roll": ROLL, "pitch": PITCH, "throttle": THROTTLE, "yaw": YAW}
        update = {}
        for key, pwm in channels.items():
            channel = names.get(key) or (int(key[2:]) if key.startswith("ch") and key[2:].isdigit() else None)
            if channel is None:
                raise ValueError(f"unknown RC channel {key!r}: use roll, pitch, throttle, yaw or chN")
            update[channel] = int(pwm)
        with self._lock:
            self._channels.update(update)
            snapshot = dict(self._channels)
        self.vehicle.rc.override(snapshot)

    def get(self, channel: int) -> int:
        with self._lock:
            return self._channels.get(channel, CENTRE_PWM)

    def release(self) -> None:
        """Stops re-sending and releases every channel (safe to call twice)."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(2.0)
        self._thread = None
        with self._lock:
            self._channels.clear()
        for _ in range(self.release_repeats):
            try:
                self.vehicle.rc.release()
            except OSError as error:  # the link may be gone; nothing more we can do but say so
                log.error("could not release RC overrides: %s", error)
            time.sleep(0.02)

    def _loop(self) -> None:
        while not self._stop.wait(self.period_s):
            with self._lock:
                snapshot = dict(self._channels)
            if snapshot:
                try:
                    self.vehicle.rc.override(snapshot)
                except OSError as error:
                    log.warning("RC override not sent: %s", error)


def _relative_altitude_m(vehicle: Vehicle) -> float:
    telemetry = vehicle.telemetry.snapshot()
    if telemetry.relative_altitude_m is None:
        raise VehicleTimeoutError("no GLOBAL_POSITION_INT from the vehicle: altitude unknown")
    return telemetry.relative_altitude_m


def rc_takeoff(
    vehicle: Vehicle,
    rc: RcOverride,
    target_altitude_m: float,
    step_pwm: int = 10,
    step_period_s: float = 0.05,
    max_throttle_pwm: int = 1800,
    deadzone_pwm: int = THROTTLE_DEADZONE_PWM,
    approach_pwm_per_m: float = 80.0,
    min_climb_pwm: int = 20,
    timeout_s: float = 60.0,
) -> float:
    """ALT_HOLD take-off: arm, ramp the throttle up until 95 % of the target height, then centre it.

    The throttle never exceeds ``1500 + deadzone_pwm + approach_pwm_per_m`` per metre still to climb (at
    least ``min_climb_pwm`` above the deadzone), so the vehicle arrives slowly: centring the stick at full
    climb rate overshoots by as much as the link and this loop are late, a metre or more on a busy machine.

    Returns:
        the height above home when the ramp stopped, m.
    """
    vehicle.action.set_mode("ALT_HOLD")
    rc.set(roll=CENTRE_PWM, pitch=CENTRE_PWM, yaw=CENTRE_PWM, throttle=CENTRE_PWM)
    vehicle.action.arm()
    throttle = CENTRE_PWM
    deadline = time.monotonic() + timeout_s
    while (altitude := _relative_altitude_m(vehicle)) < TAKEOFF_FRACTION * target_altitude_m:
        if time.monotonic() > deadline:
            raise VehicleTimeoutError(
                f"RC take-off: {altitude:.2f} m of {target_altitude_m} m after {timeout_s} s"
            )
        remaining_m = target_altitude_m - altitude
        approach = CENTRE_PWM + deadzone_pwm + max(min_climb_pwm, int(approach_pwm_per_m * remaining_m))
        throttle = min(throttle + step_pwm, max_throttle_pwm, approach)
        rc.set(throttle=throttle)
        time.sleep(step_period_s)
    rc.set(throttle=CENTRE_PWM)
    log.info("RC take-off done at %.2f m (throttle peaked at %d)", altitude, throttle)
    return altitude


class AltitudeHold:
    """Keeps a height above home with small throttle corrections, in its own thread (ALT_HOLD).

    Inside ``tolerance_m`` the throttle stays centred (ALT_HOLD holds by itself); outside, it is offset by
    the throttle deadzone plus ``gain_pwm_per_m`` per metre of error, at most ``max_correction_pwm``.
    """

    def __init__(
        self,
        vehicle: Vehicle,
        rc: RcOverride,
        target_altitude_m: float,
        tolerance_m: float = 0.3,
        deadzone_pwm: int = THROTTLE_DEADZONE_PWM,
        gain_pwm_per_m: float = 40.0,
        max_correction_pwm: int = 100,
        period_s: float = 0.1,
    ) -> None:
        self.vehicle, self.rc = vehicle, rc
        self.target_altitude_m = target_altitude_m
        self.tolerance_m, self.deadzone_pwm = tolerance_m, deadzone_pwm
        self.gain_pwm_per_m, self.max_correction_pwm = gain_pwm_per_m, max_correction_pwm
        self.period_s = period_s
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="altitude-hold", daemon=True)

    def __enter__(self) -> AltitudeHold:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)
        if self.error is not None:
            raise VehicleError(f"altitude hold failed: {self.error}") from self.error

    def throttle_for(self, altitude_m: float) -> int:
        """The throttle PWM the hold commands at this height above home."""
        error = self.target_altitude_m - altitude_m
        if abs(error) <= self.tolerance_m:
            return CENTRE_PWM
        extra = min(self.gain_pwm_per_m * abs(error), self.max_correction_pwm)
        return int(CENTRE_PWM + np.sign(error) * (self.deadzone_pwm + extra))

    def _loop(self) -> None:
        try:
            while not self._stop.wait(self.period_s):
                self.rc.set(throttle=self.throttle_for(_relative_altitude_m(self.vehicle)))
        except Exception as error:  # reported by stop(); the overrides are released by RcOverride
            log.error("altitude hold stopped: %s", error)
            self.error = error
            self.rc.set(throttle=CENTRE_PWM)


def rc_move(rc: RcOverride, channel: int, delta_pwm: int = 5, duration_s: float = 1.0) -> None:
    """A timed nudge on roll (1), pitch (2) or yaw (4): ``1500 + delta_pwm`` for ``duration_s``, centre."""
    if channel not in (ROLL, PITCH, YAW):
        raise ValueError(f"rc_move is for channels 1, 2 and 4, got {channel}")
    rc.set(**{f"ch{channel}": CENTRE_PWM + delta_pwm})
    try:
        time.sleep(duration_s)
    finally:
        rc.set(**{f"ch{channel}": CENTRE_PWM})


def rc_land(
    vehicle: Vehicle,
    rc: RcOverride,
    floor_m: float = LANDING_FLOOR_M,
    step_pwm: int = 10,
    step_period_s: float = 0.05,
    min_throttle_pwm: int = 1300,
    timeout_s: float = 90.0,
) -> None:
    """Ramps the throttle down to 13 cm above home, switches to LAND, releases the sticks, awaits disarm."""
    throttle = rc.get(THROTTLE)
    deadline = time.monotonic() + timeout_s
    while (altitude := _relative_altitude_m(vehicle)) > floor_m:
        if time.monotonic() > deadline:
            raise VehicleTimeoutError(f"RC landing: still {altitude:.2f} m above home after {timeout_s} s")
        throttle = max(throttle - step_pwm, min_throttle_pwm)
        rc.set(throttle=throttle)
        time.sleep(step_period_s)
    vehicle.action.land()
    rc.release()
    vehicle.telemetry.wait_disarmed(max(deadline - time.monotonic(), 5.0))


# ------------------------------------------------------------------------------------ GUIDED equivalents
def guided_takeoff(
    vehicle: Vehicle, altitude_m: float, tolerance_m: float = 0.3, timeout_s: float = 60.0
) -> float:
    """GUIDED, arm, MAV_CMD_NAV_TAKEOFF, wait until within ``tolerance_m`` of the height above home."""
    vehicle.action.set_mode("GUIDED")
    vehicle.action.arm()
    vehicle.action.takeoff(altitude_m)
    return vehicle.telemetry.wait_relative_altitude(altitude_m, tolerance_m, timeout_s)


def guided_hold(vehicle: Vehicle) -> np.ndarray:
    """Holds the current position (a position target where the vehicle is); returns it (ENU, m)."""
    position = vehicle.telemetry.snapshot().position_enu_m
    if position is None:
        raise VehicleTimeoutError("no LOCAL_POSITION_NED from the vehicle: position unknown")
    vehicle.offboard.set_position_enu(position)
    return position


def guided_move(
    vehicle: Vehicle, offset_enu_m, tolerance_m: float = 0.5, timeout_s: float = 60.0
) -> np.ndarray:
    """Flies ``offset_enu_m`` (world ENU, m) from the current position; returns the position reached."""
    start = vehicle.telemetry.snapshot().position_enu_m
    if start is None:
        raise VehicleTimeoutError("no LOCAL_POSITION_NED from the vehicle: position unknown")
    target = start + np.asarray(offset_enu_m, dtype=float)
    vehicle.offboard.set_position_enu(target)
    return vehicle.telemetry.wait_position_enu(target, tolerance_m, timeout_s)


def guided_land(vehicle: Vehicle, timeout_s: float = 120.0) -> None:
    """LAND mode, then wait until the vehicle disarms on the ground."""
    vehicle.action.land()
    vehicle.telemetry.wait_disarmed(timeout_s)
