"""The suite file: which worlds a simulated-world suite flies, with which navigator and camera.

A suite file is YAML validated by :class:`SuiteConfig` (unknown fields refused), so a bad file fails with
the field named before any world flies::

    name: forest-10
    worlds:
      - seeds: 0-9            # seeded suite worlds (mission.simulated.suite_world), "A-B" or "A,B,C"
      - scenario: my.yaml     # a scenario file (relative to the suite file), its own seed unless seed: N
    navigators: [tangent_bug, bug2]
    camera: {width_px: 320, height_px: 240}
    max_mission_s: 240
    tolerances: {ate_rmse_m: 0.1}   # compare's tolerances over the defaults
    faults:                         # optional: one injected fault per world (mission.simulated.faults)
      kinds: [all]                  # or a list of FAULT_KINDS; the worlds take them in turn
      start_s: [12, 40]             # each start drawn from the world's seed in this window (s after take-off)
    recipe: harder                  # optional: the seeded worlds' recipe, suite (default) or harder
    world_type: moving              # optional: static (default) or moving (walking animals added)
    speeds_mps: [2, 4, 6]           # optional: each world flown at each mission speed (default [2])

:func:`suite_worlds` expands it into :class:`~mission.simulated.suite_world.WorldSpec` s;
:meth:`SuiteConfig.definition` is what must match for two suite runs to be compared (tolerances excluded).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from mapping.cli_args import parse_seed_range
from mapping.errors import ConfigError
from mission.simulated.faults import DEFAULT_START_WINDOW_S, FAULT_KINDS, draw_fault
from mission.simulated.suite_world import RECIPES, SURVEY_XY_M, WorldSpec

Navigator = Literal["tangent_bug", "bug2"]

# Fields added after suites were first run (left out of a definition at their defaults).
LATER_FIELDS = ("recipe", "world_type", "speeds_mps")
# Per metric: (direction, absolute tolerance). "higher" is better for success; "lower" for the others.
DEFAULT_TOLERANCES = {
    "success_rate": 0.0,
    "collisions": 0.0,
    "waypoints_reached": 0.0,
    "path_ratio": 0.05,
    "ate_rmse_m": 0.05,
}


class WorldsEntry(BaseModel):
    """One line of ``worlds``: a seed range of suite worlds, or one scenario file."""

    model_config = ConfigDict(extra="forbid")

    seeds: str | None = Field(None, description="'A-B' (inclusive) or 'A,B,C': seeded suite worlds")
    scenario: str | None = Field(None, description="a scenario YAML, relative to the suite file")
    seed: int | None = Field(None, description="with scenario: overrides the file's seed")

    @field_validator("seeds", mode="before")
    @classmethod
    def _seed_range(cls, value):
        if value is None:
            return None
        text = str(value)
        try:
            seeds = parse_seed_range(text)
        except ValueError as error:
            raise ValueError(str(error)) from None
        if min(seeds) < 0:
            raise ValueError(f"seeds {text!r}: seeds are >= 0")
        return text

    @model_validator(mode="after")
    def _one_kind(self):
        if (self.seeds is None) == (self.scenario is None):
            raise ValueError("give exactly one of 'seeds' or 'scenario'")
        if self.seeds is not None and self.seed is not None:
            raise ValueError("'seed' goes with 'scenario'; a seed range is 'seeds'")
        return self


class CameraSettings(BaseModel):
    """The render size of every world's camera."""

    model_config = ConfigDict(extra="forbid")

    width_px: int = Field(320, ge=16, le=4096)
    height_px: int = Field(240, ge=16, le=4096)


class FaultSettings(BaseModel):
    """One injected fault per world: the i-th world of the suite (in order) gets ``kinds[i % len(kinds)]``,
    its start drawn from the world's seed within ``start_s`` (:func:`mission.simulated.faults.draw_fault`)."""

    model_config = ConfigDict(extra="forbid")

    kinds: list[str] = Field(default_factory=lambda: ["all"], min_length=1)
    start_s: tuple[float, float] = Field(DEFAULT_START_WINDOW_S, description="s after the take-off begins")

    @field_validator("kinds")
    @classmethod
    def _known_kinds(cls, value: list[str]) -> list[str]:
        if value == ["all"]:
            return list(FAULT_KINDS)
        unknown = [k for k in value if k not in FAULT_KINDS]
        if unknown:
            raise ValueError(f"unknown fault kind(s) {unknown}; known: {list(FAULT_KINDS)} or [all]")
        return value

    @field_validator("start_s")
    @classmethod
    def _window(cls, value: tuple[float, float]) -> tuple[float, float]:
        if not 0.0 <= value[0] <= value[1]:
            raise ValueError(f"start_s {list(value)}: needs 0 <= first <= second")
        return value


class SuiteConfig(BaseModel):
    """A simulated-world suite (see the module docstring)."""

    model_config = ConfigDict(extra="forbid")

    name: str = Field("suite", min_length=1)
    worlds: list[WorldsEntry] = Field(min_length=1)
    navigators: list[Navigator] = Field(default_factory=lambda: ["tangent_bug"], min_length=1)
    camera: CameraSettings = Field(default_factory=CameraSettings)
    max_mission_s: float = Field(240.0, gt=0.0, description="each mission loop's deadline, simulated s")
    survey_xy_m: list[tuple[float, float]] = Field(default_factory=lambda: list(SURVEY_XY_M), min_length=3)
    line_spacing_m: float = Field(7.0, gt=0.0)
    tolerances: dict[str, float] = Field(default_factory=dict)
    faults: FaultSettings | None = None
    recipe: Literal[RECIPES] = "suite"
    world_type: Literal["static", "moving"] = "static"
    speeds_mps: list[float] = Field(default_factory=lambda: [2.0], min_length=1)

    @field_validator("speeds_mps")
    @classmethod
    def _speeds(cls, value: list[float]) -> list[float]:
        if any(not 0.0 < v <= 10.0 for v in value) or len(set(value)) < len(value):
            raise ValueError(f"speeds_mps {value}: distinct speeds in (0, 10] m/s")
        return value

    @field_validator("tolerances")
    @classmethod
    def _known_metrics(cls, value: dict[str, float]) -> dict[str, float]:
        unknown = sorted(set(value) - set(DEFAULT_TOLERANCES))
        if unknown:
            raise ValueError(f"unknown metric(s) {unknown}; known: {sorted(DEFAULT_TOLERANCES)}")
        if any(v < 0 for v in value.values()):
            raise ValueError("tolerances are >= 0")
        return value

    def definition(self) -> dict:
        """What two runs must share to be compared: everything but the tolerances and the name (the fields
        of :data:`LATER_FIELDS` only when set, so a baseline written before they existed still compares)."""
        definition = self.model_dump(mode="json", exclude={"tolerances", "name"})
        defaults = SuiteConfig.model_validate({"worlds": [{"seeds": "0"}]}).model_dump(mode="json")
        for key in LATER_FIELDS:
            if definition[key] == defaults[key]:
                del definition[key]
        return definition

    def all_tolerances(self) -> dict[str, float]:
        """The defaults, overridden by the file's ``tolerances``."""
        return {**DEFAULT_TOLERANCES, **self.tolerances}


def load_suite(path: str | Path) -> SuiteConfig:
    """Reads and validates a suite file; scenario paths are made absolute (relative to the file).

    Raises:
        ConfigError: a missing file, bad YAML, or a bad field (named, e.g. ``worlds.0.seeds``).
    """
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"suite file {path} does not exist", origin=str(path)) from None
    except yaml.YAMLError as error:
        raise ConfigError(f"suite file {path} is not YAML: {error}", origin=str(path)) from None
    if not isinstance(data, dict):
        raise ConfigError(f"suite file {path}: expected a mapping at the top", origin=str(path))
    config = validate_suite(data, origin=str(path))
    for entry in config.worlds:
        if entry.scenario is not None and not Path(entry.scenario).is_absolute():
            entry.scenario = str((path.parent / entry.scenario).resolve())
    for entry in config.worlds:
        if entry.scenario is not None and not Path(entry.scenario).is_file():
            raise ConfigError(f"scenario file {entry.scenario} does not exist", origin=f"{path}: worlds")
    return config


def validate_suite(data: dict, origin: str = "suite") -> SuiteConfig:
    """:class:`SuiteConfig` from a mapping; ConfigError naming the first bad field."""
    try:
        return SuiteConfig.model_validate(data)
    except ValidationError as error:
        first = error.errors()[0]
        field = ".".join(str(p) for p in first["loc"]) or "(top)"
        raise ConfigError(
            f"suite {origin}: field {field}: {first['msg']}"
            + (f" ({len(error.errors()) - 1} more)" if len(error.errors()) > 1 else ""),
            origin=f"{origin}: {field}",
        ) from None


def suite_worlds(config: SuiteConfig) -> list[WorldSpec]:
    """The worlds of the suite, in order: each world with each navigator."""
    common = dict(
        width_px=config.camera.width_px,
        height_px=config.camera.height_px,
        max_mission_s=config.max_mission_s,
        survey_xy_m=tuple(tuple(v) for v in config.survey_xy_m),
        line_spacing_m=config.line_spacing_m,
        recipe=config.recipe,
        world_type=config.world_type,
    )
    # A speed in the key only when the suite flies several.
    speeds = [(v, f"_{v:g}mps" if len(config.speeds_mps) > 1 else "") for v in config.speeds_mps]
    specs: list[WorldSpec] = []
    for entry in config.worlds:
        if entry.seeds is not None:
            worlds = [(f"seed{seed:03d}", seed, None) for seed in parse_seed_range(entry.seeds)]
        else:
            from sim.scenario import load_scenario

            seed = entry.seed if entry.seed is not None else load_scenario(entry.scenario).seed
            worlds = [(f"{Path(entry.scenario).stem}_seed{seed:03d}", seed, entry.scenario)]
        for name, seed, scenario_file in worlds:
            for planner in config.navigators:
                for speed, suffix in speeds:
                    key = f"{name}_{planner}{suffix}"
                    specs.append(WorldSpec(key, seed, planner, scenario_file, speed_mps=speed, **common))
    if config.faults is not None:
        specs = [_with_fault(spec, k, config.faults) for k, spec in enumerate(specs)]
    keys = [s.key for s in specs]
    duplicates = sorted({k for k in keys if keys.count(k) > 1})
    if duplicates:
        raise ConfigError(f"suite worlds repeat: {duplicates}", origin="worlds")
    return specs


def _with_fault(spec: WorldSpec, index: int, faults: FaultSettings) -> WorldSpec:
    """The ``index``-th world with its fault (its kind in turn, its start from the world's seed)."""
    kind = faults.kinds[index % len(faults.kinds)]
    return replace(spec, key=f"{spec.key}_{kind}", fault=draw_fault(kind, spec.seed, faults.start_s))
