"""Scenario files: one YAML that says which world, vehicle and sensors a simulation uses.

A scenario has the sections ``world``, ``camera``, ``vehicle``, ``controller``, ``imu`` and ``gps`` (each
optional: defaults live in the section's pydantic model) and a ``seed``. Loading validates everything and
raises :class:`ScenarioError` naming the file and the dotted field path of the first bad values.
"""

from __future__ import annotations

from pathlib import Path

import pydantic
import yaml

from sim.camera import StereoCameraConfig
from sim.controller import ControllerConfig
from sim.gps import GpsConfig
from sim.imu import ImuConfig
from sim.quadrotor import QuadrotorConfig
from sim.world import WorldConfig

SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios"


class ScenarioError(ValueError):
    """A scenario file is missing, is not YAML, or holds invalid values (the message says which)."""


class Scenario(pydantic.BaseModel):
    """Everything a simulated run needs besides the commands flown."""

    model_config = pydantic.ConfigDict(extra="forbid")

    seed: int = 0
    world: WorldConfig = pydantic.Field(default_factory=WorldConfig)
    camera: StereoCameraConfig = pydantic.Field(default_factory=StereoCameraConfig)
    vehicle: QuadrotorConfig = pydantic.Field(default_factory=QuadrotorConfig)
    controller: ControllerConfig = pydantic.Field(default_factory=ControllerConfig)
    imu: ImuConfig = pydantic.Field(default_factory=ImuConfig)
    gps: GpsConfig = pydantic.Field(default_factory=GpsConfig)


def default_scenario_path() -> Path:
    """The scenario of the default world, shipped with the package."""
    return SCENARIO_DIR / "default.yaml"


def format_validation_error(source: str, error: pydantic.ValidationError) -> str:
    """One line per bad field: ``source: field a.b.c: message (got value)``."""
    lines = []
    for item in error.errors():
        field = ".".join(str(part) for part in item["loc"]) or "(top level)"
        got = f" (got {item['input']!r})" if "input" in item and not isinstance(item["input"], dict) else ""
        lines.append(f"{source}: field {field}: {item['msg']}{got}")
    return "\n".join(lines)


def scenario_from_dict(data: dict, source: str = "scenario") -> Scenario:
    """Validates a parsed scenario mapping; errors name ``source`` and the field."""
    if not isinstance(data, dict):
        raise ScenarioError(f"{source}: expected a mapping at the top level, got {type(data).__name__}")
    try:
        return Scenario.model_validate(data)
    except pydantic.ValidationError as error:
        raise ScenarioError(format_validation_error(source, error)) from None


def load_scenario(path: str | Path | None = None, seed: int | None = None) -> Scenario:
    """Reads and validates a scenario YAML (the default world when ``path`` is None).

    Args:
        path: scenario file.
        seed: overrides the file's seed when given.

    Raises:
        ScenarioError: the file is missing, unreadable, not YAML, or a field is invalid.
    """
    path = Path(path) if path is not None else default_scenario_path()
    if not path.is_file():
        raise ScenarioError(f"scenario file {path} does not exist")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as error:
        raise ScenarioError(f"{path}: not valid YAML: {error}") from None
    scenario = scenario_from_dict(data if data is not None else {}, str(path))
    if seed is not None:
        scenario = scenario.model_copy(update={"seed": int(seed)})
    return scenario
