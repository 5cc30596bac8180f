"""A small ArduCopter parameter table for the simulated autopilot (PARAM_REQUEST_LIST / _READ / PARAM_SET).

Ground stations download parameters on connect; the table answers with the ArduPilot names of the
:class:`sim.autopilot.config.AutopilotConfig` fields (in ArduPilot's units) and applies PARAM_SET to them.
Unknown names in PARAM_SET are stored and echoed, so a ground station's own settings round-trip.
"""

from __future__ import annotations

import logging

log = logging.getLogger(__name__)

MAV_PARAM_TYPE_REAL32 = 9
# ArduPilot name -> (AutopilotConfig field, scale from the field's unit to ArduPilot's).
MAPPED = {
    "SYSID_THISMAV": ("system_id", 1.0),
    "RTL_ALT": ("rtl_alt_m", 100.0),
    "LAND_SPEED": ("land_speed_mps", 100.0),
    "LAND_SPEED_HIGH": ("land_speed_high_mps", 100.0),
    "LAND_ALT_LOW": ("land_alt_low_m", 100.0),
    "WPNAV_RADIUS": ("wp_radius_m", 100.0),
    "LOIT_SPEED": ("loiter_speed_mps", 100.0),
    "DISARM_DELAY": ("disarm_delay_s", 1.0),
    "FS_GCS_TIMEOUT": ("gcs_failsafe_timeout_s", 1.0),
    "RC_OVERRIDE_TIME": ("rc_override_timeout_s", 1.0),
    "THR_DZ": ("throttle_deadzone_pwm", 1.0),
    "FENCE_RADIUS": ("fence_radius_m", 1.0),
    "FENCE_ALT_MAX": ("fence_alt_max_m", 1.0),
}
FS_GCS_ACTIONS = {0: "none", 1: "rtl", 5: "land"}


class ParameterTable:
    """Parameters backed by an :class:`AutopilotConfig` (changed in place by PARAM_SET)."""

    def __init__(self, config) -> None:
        self.config = config
        self.extra: dict[str, float] = {}

    def values(self) -> dict[str, float]:
        table = {name: float(getattr(self.config, field)) * scale for name, (field, scale) in MAPPED.items()}
        inverse = {action: code for code, action in FS_GCS_ACTIONS.items()}
        table["FS_GCS_ENABLE"] = float(inverse[self.config.gcs_failsafe_action])
        table["FENCE_ENABLE"] = float(self.config.fence_enabled)
        table.update(self.extra)
        return table

    def set(self, name: str, value: float) -> bool:
        """Sets one parameter; returns False when the value is refused (the old value stays)."""
        try:
            if name in MAPPED:
                field, scale = MAPPED[name]
                current = getattr(self.config, field)
                new = type(current)(value / scale) if isinstance(current, int) else value / scale
                self.config.__class__.model_validate({**self.config.model_dump(), field: new})
                setattr(self.config, field, new)
            elif name == "FS_GCS_ENABLE":
                self.config.gcs_failsafe_action = FS_GCS_ACTIONS[round(value)]
            elif name == "FENCE_ENABLE":
                self.config.fence_enabled = bool(round(value))
            else:
                self.extra[name] = float(value)
        except (KeyError, ValueError) as error:
            log.warning("PARAM_SET %s=%s refused: %s", name, value, error)
            return False
        return True

    def handle(self, msg, send) -> None:
        """Answers PARAM_REQUEST_LIST, PARAM_REQUEST_READ and PARAM_SET with PARAM_VALUE."""
        table = self.values()
        names = sorted(table)
        kind = msg.get_type()

        def value_message(name: str) -> None:
            send(
                "PARAM_VALUE",
                param_id=name.encode()[:16],
                param_value=float(self.values()[name]),
                param_type=MAV_PARAM_TYPE_REAL32,
                param_count=len(names),
                param_index=names.index(name) if name in names else 65535,
            )

        if kind == "PARAM_REQUEST_LIST":
            for name in names:
                value_message(name)
        elif kind == "PARAM_REQUEST_READ":
            name = (
                msg.param_id
                if msg.param_index < 0
                else (names[msg.param_index] if msg.param_index < len(names) else "")
            )
            if name in table:
                value_message(name)
        elif kind == "PARAM_SET":
            self.set(msg.param_id, msg.param_value)
            names = sorted(self.values())
            value_message(msg.param_id) if msg.param_id in self.values() else None
