"""Scenario files: one YAML that says which world, vehicle and sensors a simulation uses.

A scenario has the sections ``world``, ``camera``, ``vehicle``, ``controller``, ``imu`` and ``gps`` (each
optional: defaults live in the section's pydantic model) and a ``seed``. Loading goes through
:mod:`mapping.config`: it validates everything and raises :class:`ScenarioError` with one line per bad
value, ``FILE:LINE: field a.b.c: message (got value)``.
"""

from __future__ import annotations

from pathlib import Path

import pydantic

from mapping.config import load_yaml_model, validate
from mapping.errors import ConfigError
from sim.camera import StereoCameraConfig
from sim.controller import ControllerConfig
from sim.gps import GpsConfig
from sim.imu import ImuConfig
from sim.quadrotor import QuadrotorConfig
from sim.world_config import WorldConfig

SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios"


class ScenarioError(ConfigError):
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


def scenario_from_dict(
    data: dict, source: str = "scenario", lines: dict[tuple, int] | None = None
) -> Scenario:
    """Validates a parsed scenario mapping.

    Args:
        data: the parsed mapping.
        source: the file (or a name) the errors name.
        lines: key path -> line in ``source`` (from :func:`mapping.config.read_yaml`), for the errors.

    Raises:
        ScenarioError: the top is not a mapping, or fields are invalid (one line each).
    """
    return validate(Scenario, data, source, lines, error=ScenarioError)


def load_scenario(path: str | Path | None = None, seed: int | None = None) -> Scenario:
    """Reads and validates a scenario YAML (the default world when ``path`` is None).

    Args:
        path: scenario file.
        seed: overrides the file's seed when given.

    Raises:
        ScenarioError: the file is missing, unreadable, not YAML, or a field is invalid.
    """
    path = Path(path) if path is not None else default_scenario_path()
    scenario = load_yaml_model(path, Scenario, ScenarioError)
    if seed is not None:
        scenario = scenario.model_copy(update={"seed": int(seed)})
    return scenario
