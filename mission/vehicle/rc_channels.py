"""RC_CHANNELS_OVERRIDE: setting and releasing the vehicle's transmitter channels (MAVSDK manual control).

MAVLink conventions: on ch1-8, 0 releases and UINT16_MAX leaves the channel alone; on ch9-18, UINT16_MAX - 1
releases and 0 leaves it alone. ArduPilot drops an override after RC_OVERRIDE_TIME (3 s by default): hold
overrides with :class:`mission.vehicle.rc_override.RcOverride`, which re-sends them.
"""

from __future__ import annotations

from mission.vehicle.connection import Connection

UINT16_MAX = 65535
CHANNELS = range(1, 19)
PWM_RANGE_US = (800, 2200)


class RcChannels:
    """Sends RC overrides to the vehicle on ``connection`` (one message each; nothing is awaited)."""

    def __init__(self, connection: Connection) -> None:
        self.connection = connection

    def override(self, channels: dict[int, int | None]) -> None:
        """``{channel: pwm}`` sets (µs, 800-2200), ``{channel: None}`` releases; others are left alone.

        Raises:
            ValueError: a channel outside 1-18 or a PWM outside 800-2200 µs (nothing is sent).
        """
        values = {}
        for channel in CHANNELS:
            value = UINT16_MAX if channel <= 8 else 0
            if channel in channels:
                pwm = channels[channel]
                if pwm is None:
                    value = 0 if channel <= 8 else UINT16_MAX - 1
                else:
                    if not PWM_RANGE_US[0] <= int(pwm) <= PWM_RANGE_US[1]:
                        raise ValueError(f"RC channel {channel}: PWM {pwm} outside 800-2200 us")
                    value = int(pwm)
            values[f"chan{channel}_raw"] = value
        bad = set(channels) - set(CHANNELS)
        if bad:
            raise ValueError(f"RC channels must be 1-18, got {sorted(bad)}")
        self.connection.send_to_vehicle("RC_CHANNELS_OVERRIDE", **values)

    def release(self) -> None:
        """Releases every overridden RC channel (1-18)."""
        self.override({channel: None for channel in CHANNELS})
