"""The simulated ArduCopter's parameter protocol: PARAM_REQUEST_LIST / _READ / PARAM_SET, and persistence.

The table is :mod:`sim.autopilot.param_table`: ArduCopter's names, units and ranges over the fields of an
:class:`sim.autopilot.config.AutopilotConfig`, which PARAM_SET changes in place (so every behaviour reads
the new value on its next period). A value outside the parameter's range, NaN or an unknown name is
refused with a STATUSTEXT that says why (with the range), and the old value is sent back in PARAM_VALUE
(ArduPilot itself ignores such a PARAM_SET silently; a pilot deserves the reason).

With ``path`` the parameters are persisted per vehicle: read at start, written (atomically) on every
accepted PARAM_SET, as ArduPilot keeps them in its EEPROM.
"""

from __future__ import annotations

import json
import logging
import math
import os
from pathlib import Path

from mapping.errors import ConfigError
from sim.autopilot.param_table import BY_NAME, SPECS, ParamSpec

log = logging.getLogger(__name__)

NAMES = tuple(sorted(BY_NAME))
NO_INDEX = 65535
SEVERITY_WARNING = 4


class ParameterTable:
    """Parameters backed by an :class:`AutopilotConfig` (changed in place by PARAM_SET).

    Args:
        config: the vehicle's behaviour.
        path: JSON file of {name: value} to load at start and to save accepted changes to (None: none).

    Raises:
        ConfigError: ``path`` exists but is not a JSON object of numbers.
    """

    def __init__(self, config, path: str | Path | None = None) -> None:
        self.config = config
        self.path = None if path is None else Path(path)
        self.say = None  # callable(severity, text) for refusals, set by the autopilot
        if self.path is not None and self.path.is_file():
            self._load()

    def _load(self) -> None:
        try:
            stored = json.loads(self.path.read_text())
            if not isinstance(stored, dict):
                raise ValueError("not a JSON object")
        except (OSError, ValueError) as error:
            raise ConfigError(f"parameter file {self.path}: {error}") from None
        for name, value in stored.items():
            reason = self._apply(name, value)
            if reason:
                log.warning("parameter file %s: %s", self.path, reason)

    def _save(self) -> None:
        if self.path is None:
            return
        temporary = self.path.with_suffix(self.path.suffix + ".tmp")
        temporary.write_text(json.dumps(self.values(), indent=1, sort_keys=True))
        os.replace(temporary, self.path)

    def values(self) -> dict[str, float]:
        """Every parameter's value in ArduPilot's units."""
        return {spec.name: spec.to_param(getattr(self.config, spec.field)) for spec in SPECS}

    def _apply(self, name: str, value) -> str:
        """Applies one value; returns "" or why it was refused (the old value stays)."""
        spec: ParamSpec | None = BY_NAME.get(name)
        if spec is None:
            return f"{name}: no such parameter"
        if not isinstance(value, (int, float)) or not math.isfinite(value):
            return f"{name}: {value} is not a number"
        if not spec.minimum <= value <= spec.maximum:
            return f"{name} {value:g} out of range {spec.minimum:g} to {spec.maximum:g} {spec.units}".rstrip()
        current = getattr(self.config, spec.field)
        new = spec.to_field(float(value), current)
        try:  # the config's own validation (e.g. LAND_SPEED <= 1 m/s) has the last word
            self.config.__class__.model_validate({**self.config.model_dump(), spec.field: new})
        except ValueError as error:
            return f"{name} {value:g} refused: {str(error).splitlines()[-1].strip()}"
        setattr(self.config, spec.field, new)
        return ""

    def set(self, name: str, value: float) -> str:
        """Sets one parameter (and persists it); returns "" when accepted, else the reason it was refused."""
        reason = self._apply(name, value)
        if reason:
            log.warning("PARAM_SET refused: %s", reason)
        else:
            self._save()
        return reason

    def handle(self, msg, send) -> None:
        """Answers PARAM_REQUEST_LIST, PARAM_REQUEST_READ and PARAM_SET with PARAM_VALUE."""
        kind = msg.get_type()

        def value_message(name: str) -> None:
            spec = BY_NAME[name]
            send(
                "PARAM_VALUE",
                param_id=name.encode()[:16],
                param_value=spec.to_param(getattr(self.config, spec.field)),
                param_type=spec.param_type,
                param_count=len(NAMES),
                param_index=NAMES.index(name),
            )

        if kind == "PARAM_REQUEST_LIST":
            for name in NAMES:
                value_message(name)
        elif kind == "PARAM_REQUEST_READ":
            if msg.param_index >= 0:
                name = NAMES[msg.param_index] if msg.param_index < len(NAMES) else ""
            else:
                name = msg.param_id
            if name in BY_NAME:
                value_message(name)
            elif self.say is not None:
                self.say(SEVERITY_WARNING, f"Param {name or msg.param_index}: no such parameter")
        elif kind == "PARAM_SET":
            reason = self.set(msg.param_id, msg.param_value)
            if reason and self.say is not None:
                self.say(SEVERITY_WARNING, reason)
            if msg.param_id in BY_NAME:
                value_message(msg.param_id)  # the new value, or the old one when refused
