"""A simulated 3S LiPo battery and ArduCopter's battery failsafe levels (BATT_* parameters).

The current follows the thrust (``IDLE_CURRENT_A`` disarmed, ``HOVER_CURRENT_A`` at hover thrust, growing with
thrust^1.5 as a propeller's power does); the consumed charge is the integral of the current over simulated
time; the voltage is the cells' open-circuit curve at the remaining charge less the sag across the internal
resistance. The failsafe levels are ArduCopter's: "low" when the voltage stays under BATT_LOW_VOLT for
BATT_LOW_TIMER or the remaining charge falls under BATT_LOW_MAH, "critical" likewise with BATT_CRT_*;
a level once reached is kept until the battery is replaced (a new simulation), as on ArduCopter.
"""

from __future__ import annotations

import enum

import numpy as np

CELLS = 3
IDLE_CURRENT_A = 0.5
HOVER_CURRENT_A = 12.0
INTERNAL_RESISTANCE_OHM = 0.02
# Open-circuit voltage of one LiPo cell at remaining charge 0, 10, ..., 100 %.
CELL_CURVE_V = np.array([3.27, 3.61, 3.69, 3.71, 3.73, 3.75, 3.77, 3.79, 3.85, 3.95, 4.20])


class BatteryLevel(enum.IntEnum):
    """ArduPilot's battery failsafe levels (the order matters: higher is worse)."""

    OK = 0
    LOW = 1
    CRITICAL = 2


class Battery:
    """The simulated battery of one vehicle.

    Args:
        capacity_mah: full charge, mAh.
    """

    def __init__(self, capacity_mah: float) -> None:
        self.capacity_mah = float(capacity_mah)
        self.consumed_mah = 0.0
        self.current_a = IDLE_CURRENT_A
        self.level = BatteryLevel.OK
        self._low_since_s: dict[BatteryLevel, float | None] = {
            BatteryLevel.LOW: None,
            BatteryLevel.CRITICAL: None,
        }

    @property
    def remaining_fraction(self) -> float:
        """Charge left, 0..1."""
        return float(np.clip(1.0 - self.consumed_mah / self.capacity_mah, 0.0, 1.0))

    @property
    def voltage_v(self) -> float:
        """Terminal voltage under the present current, V."""
        cell = np.interp(self.remaining_fraction * 100.0, np.arange(0.0, 101.0, 10.0), CELL_CURVE_V)
        return float(CELLS * cell - self.current_a * INTERNAL_RESISTANCE_OHM)

    def update(self, thrust_fraction_of_hover: float, armed: bool, dt_s: float) -> None:
        """Draws current for ``dt_s`` seconds of simulated time at the given thrust (1 = hover)."""
        if armed:
            self.current_a = IDLE_CURRENT_A + HOVER_CURRENT_A * max(thrust_fraction_of_hover, 0.0) ** 1.5
        else:
            self.current_a = IDLE_CURRENT_A
        self.consumed_mah += self.current_a * dt_s / 3.6  # A * s -> mAh

    def check(self, config, t_s: float) -> BatteryLevel:
        """The failsafe level now under the config's BATT_* thresholds (never goes back to a better one)."""
        remaining_mah = self.capacity_mah - self.consumed_mah
        thresholds = (
            (BatteryLevel.CRITICAL, config.battery_critical_volt, config.battery_critical_mah),
            (BatteryLevel.LOW, config.battery_low_volt, config.battery_low_mah),
        )
        for level, volts, mah in thresholds:
            if level <= self.level:
                break
            under_voltage = volts > 0.0 and self.voltage_v < volts
            since = self._low_since_s[level]
            if under_voltage and since is None:
                self._low_since_s[level] = since = t_s
            elif not under_voltage:
                self._low_since_s[level] = since = None
            timed_out = since is not None and t_s - since >= config.battery_low_timer_s
            if timed_out or (mah > 0.0 and remaining_mah < mah):
                self.level = level
                break
        return self.level
