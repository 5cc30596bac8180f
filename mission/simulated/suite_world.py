"""One world of a simulated-world suite: the world, the mission, the flight, and its row of figures.

Moved here from ``bench/mission_suite.py`` (which now calls it): a small world (60 m terrain, no specimens, a
few rocks and bushes) with a tree density from 20 to 120 per hectare (``seed % 10`` sets it), or a scenario
file, flown on the estimate over one survey without the detector and the station. :func:`fly_world` flies it
(deterministically, as every flight: :mod:`mission.simulated.determinism`) and returns the row a suite keeps:
the report's figures plus ``success``, ``flight_digest`` (SHA-256 of the true trajectory, full precision) and
``map_digest`` (SHA-256 of the estimated occupancy grid), so repeatability can be checked from outside.

:func:`moving_world` is the same seeded world with walking animals added (:mod:`sim.animals`): 96, 144 or
192 per hectare of survey area (24, 36 or 48 in the 50 m x 50 m area; ``(seed // 10) % 3`` sets it, apart from
the tree density), each on its own looping path across the area: a herd dense enough that a blind straight
28 m flight at 1.5 m meets an animal first in about one world in five to two in five
(``bench/animals_exposure.py``; at a tenth of that, one in thirty, the moving worlds were no harder than
the static ones). The trees, rocks and bushes are exactly those
of :func:`suite_world` of the same seed.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from mapping.errors import SimulationError
from mapping.messages import NavState
from mission.onboard.mission_config import MissionConfig
from mission.onboard.runner import RunnerConfig
from mission.onboard.survey import Route
from mission.simulated.faults import FaultSpec
from mission.simulated.fly import flight_scenario, fly_mission
from mission.simulated.navigator_metrics import traverse_figures
from sim.scenario import Scenario, load_scenario

SURVEY_XY_M = [(-6.0, -7.0), (16.0, -7.0), (16.0, 7.0), (-6.0, 7.0)]
# The harder recipe's survey (issue 23): 60 m x 40 m, home at its west edge.
HARDER_SURVEY_XY_M = [(-2.0, -20.0), (58.0, -20.0), (58.0, 20.0), (-2.0, 20.0)]
RECIPES = ("suite", "harder")
# Report fields measured on the wall clock: they differ run to run by nature and are kept out of digests.
WALL_CLOCK_FIELDS = ("planner_ms_median", "cycle_ms_median", "wall_s", "cpu_s")
# WorldSpec fields that change the report, not the flight.
PRESENTATION_FIELDS = ("figures",)


def density_per_ha(seed: int) -> float:
    """Tree density of the seeded suite world: 20 to 120 trees per hectare, set by ``seed % 10``."""
    return 20.0 + 100.0 * (seed % 10) / 9.0


def small_world(
    seed: int,
    density_per_ha: float,
    survey_half_m: float = 25.0,
    obstacle_count: int = 6,
    width_px: int = 320,
    height_px: int = 240,
) -> Scenario:
    """A small seeded world: 60 m terrain, no specimens, the survey area ``survey_half_m`` either side of the
    origin, trees at ``density_per_ha`` (4 m clear around the start), ``obstacle_count`` rocks and as many
    bushes; the camera rendered ``width_px`` x ``height_px``."""
    scenario = load_scenario(seed=seed)
    w = scenario.world
    half = float(survey_half_m)
    world = w.model_copy(
        update={
            "terrain": w.terrain.model_copy(update={"size_m": 60.0, "texture_px": 1024}),
            "survey_area": w.survey_area.model_copy(
                update={"xmin_m": -half, "xmax_m": half, "ymin_m": -half, "ymax_m": half}
            ),
            "specimens": w.specimens.model_copy(update={"count": 0}),
            "trees": w.trees.model_copy(update={"density_per_ha": density_per_ha, "clear_radius_m": 4.0}),
            "rocks": w.rocks.model_copy(update={"count": obstacle_count}),
            "bushes": w.bushes.model_copy(update={"count": obstacle_count}),
        }
    )
    camera = scenario.camera.model_copy(update={"width_px": width_px, "height_px": height_px})
    return scenario.model_copy(update={"world": world, "camera": camera})


def suite_world(seed: int, width_px: int = 320, height_px: int = 240) -> Scenario:
    """The seeded suite world (see the module docstring), its camera rendered ``width_px`` x ``height_px``."""
    return small_world(seed, density_per_ha(seed), width_px=width_px, height_px=height_px)


def harder_world(seed: int, width_px: int = 320, height_px: int = 240) -> Scenario:
    """The harder recipe's seeded world: a 140 m terrain with 2.0, 2.5 or 3.0 m of relief
    (``(seed // 4) % 3``) and 150, 200, 250 or 300 trees per hectare (``seed % 4``) over the 60 m x 40 m
    survey (:data:`HARDER_SURVEY_XY_M`) and 10 m around it, 4 m clear around home; 20 rocks and as many
    bushes."""
    scenario = small_world(
        seed, 150.0 + 50.0 * (seed % 4), obstacle_count=20, width_px=width_px, height_px=height_px
    )
    w = scenario.world
    world = w.model_copy(
        update={
            "terrain": w.terrain.model_copy(
                update={
                    "size_m": 140.0,
                    "texture_px": 2048,
                    "relief_amplitude_m": 2.0 + 0.5 * ((seed // 4) % 3),
                }
            ),
            "survey_area": w.survey_area.model_copy(
                update={"xmin_m": -12.0, "xmax_m": 68.0, "ymin_m": -30.0, "ymax_m": 30.0}
            ),
        }
    )
    return scenario.model_copy(update={"world": world})


def animals_per_ha(seed: int) -> float:
    """Animal density of the seeded moving world: 96, 144 or 192 per hectare of survey area, set by
    ``(seed // 10) % 3`` (so it varies apart from the tree density, which ``seed % 10`` sets)."""
    return 96.0 + 48.0 * ((seed // 10) % 3)


def moving_world(
    seed: int, width_px: int = 320, height_px: int = 240, per_ha: float | None = None
) -> Scenario:
    """The suite world of ``seed`` with walking animals (see the module docstring).

    Args:
        seed: the world seed.
        width_px, height_px: the camera's render size.
        per_ha: animals per hectare of survey area (None: :func:`animals_per_ha` of the seed).
    """
    return with_animals(suite_world(seed, width_px, height_px), seed, per_ha)


def with_animals(scenario: Scenario, seed: int, per_ha: float | None = None) -> Scenario:
    """``scenario`` with :func:`animals_per_ha` of ``seed`` (or ``per_ha``) walking animals per hectare of
    its survey area."""
    w = scenario.world
    a = w.survey_area
    area_ha = (a.xmax_m - a.xmin_m) * (a.ymax_m - a.ymin_m) / 1e4
    count = round((animals_per_ha(seed) if per_ha is None else per_ha) * area_ha)
    world = w.model_copy(update={"animals": w.animals.model_copy(update={"count": count})})
    return scenario.model_copy(update={"world": world})


def suite_mission(vertices_xy_m=None, line_spacing_m: float = 7.0, speed_mps: float = 2.0) -> MissionConfig:
    """The suite's survey: the polygon (world ENU m, default :data:`SURVEY_XY_M`) at ``speed_mps``."""
    return MissionConfig(
        area={"vertices": list(vertices_xy_m or SURVEY_XY_M)},
        line_spacing_m=line_spacing_m,
        inset_m=1.0,
        speed_mps=speed_mps,
    )


def success(row: dict) -> bool:
    """Every waypoint reachable on the true map visited, and zero collisions; with an injected fault, zero
    collisions and the documented reaction (a failsafe ends the survey early)."""
    if row.get("fault") is not None:
        return row["collisions"] == 0 and bool((row.get("fault_reaction") or {}).get("as_documented"))
    return row["collisions"] == 0 and row["waypoints_reached"] >= row["waypoints_reachable"]


def trajectory_digest(states: list[NavState]) -> str:
    """SHA-256 (hex) of the trajectory at full precision: each state's ``t_ns`` (int64) and pose (float64)."""
    digest = hashlib.sha256()
    for state in states:
        digest.update(np.int64(state.t_ns).tobytes())
        digest.update(np.ascontiguousarray(state.T_world_body, dtype="<f8").tobytes())
    return digest.hexdigest()


def grid_digest(grid) -> str:
    """SHA-256 (hex) of the occupancy grid's log-odds and origin."""
    log_odds, origin = grid.to_array()
    digest = hashlib.sha256(np.ascontiguousarray(log_odds, dtype="<f4").tobytes())
    digest.update(np.ascontiguousarray(origin, dtype="<f8").tobytes())
    digest.update(str(log_odds.shape).encode())
    return digest.hexdigest()


@dataclass(frozen=True)
class WorldSpec:
    """What one world of a suite is: picklable, so a worker process or a Ray task can fly it.

    Attributes:
        key: the world's name in the summary (``seed007_tangent_bug``): unique within a suite.
        seed: the world's seed (a seeded suite world, or the scenario file's seed override).
        planner: the navigator's local planner ("tangent_bug" or "bug2").
        scenario_file: a scenario YAML flown instead of the seeded suite world (None: seeded world).
        width_px, height_px: the camera's render size.
        max_mission_s: the mission loop's deadline, simulated seconds.
        survey_xy_m: the survey polygon, world ENU metres.
        line_spacing_m: the lawnmower's line spacing.
        world_type: "static" (the seeded suite world) or "moving" (the same world with animals walking:
            ``moving_world``).
        route_xy_m: fly these goals (world ENU metres, then home) instead of the lawnmower over the survey
            polygon (None: the survey), as the navigator bench does; the row then carries the traverse's
            figures (:func:`mission.simulated.navigator_metrics.traverse_figures`).
        altitude_agl_m: the flight height above the terrain (None: the mission's default).
        goal_term: False flies a learned policy as published (avoid only, no bearing to the goal).
        forest_half_m: with a route: the trees stand within this half-width of the origin (the forest
            distance of the traverse's figures).
        fault: the fault injected into the flight (None: none).
        end: after the last goal, "return" (home, then land) or "land" there (the mission's ``end``).
        figures: draw the report's PNGs (False for benches: the flight is the same, only its report is
            shorter; see :data:`PRESENTATION_FIELDS`).
        recipe: the seeded world's recipe, "suite" (:func:`suite_world`) or "harder" (:func:`harder_world`).
        speed_mps: the mission's speed.
    """

    key: str
    seed: int
    planner: str = "tangent_bug"
    scenario_file: str | None = None
    width_px: int = 320
    height_px: int = 240
    max_mission_s: float = 240.0
    survey_xy_m: tuple[tuple[float, float], ...] = tuple(SURVEY_XY_M)
    line_spacing_m: float = 7.0
    world_type: str = "static"
    route_xy_m: tuple[tuple[float, float], ...] | None = None
    altitude_agl_m: float | None = None
    goal_term: bool = True
    forest_half_m: float = 29.0
    fault: FaultSpec | None = None
    end: str = "return"
    figures: bool = True
    recipe: str = "suite"
    speed_mps: float = 2.0

    def mission(self) -> MissionConfig:
        """The mission flown: the suite's survey over ``survey_xy_m``, at ``altitude_agl_m`` when given,
        ending as ``end`` says."""
        mission = suite_mission(self.survey_xy_m, self.line_spacing_m, self.speed_mps)
        update = {"end": self.end}
        if self.altitude_agl_m is not None:
            update["altitude_agl_m"] = float(self.altitude_agl_m)
        return mission.model_copy(update=update)

    def runner_config(self) -> RunnerConfig:
        """The runner's settings: the navigator, the deadline, and the goal term only when it is off."""
        options = {} if self.goal_term else {"goal_term": False}
        return RunnerConfig(planner_kind=self.planner, max_mission_s=self.max_mission_s, **options)

    def scenario(self) -> Scenario:
        """The scenario flown (ScenarioError: a missing or invalid scenario file)."""
        if self.world_type not in ("static", "moving"):
            raise SimulationError(f"world_type must be 'static' or 'moving', got {self.world_type!r}")
        if self.recipe not in RECIPES:
            raise SimulationError(f"recipe must be one of {RECIPES}, got {self.recipe!r}")
        if self.scenario_file is None:
            build = harder_world if self.recipe == "harder" else suite_world
            scenario = build(self.seed, self.width_px, self.height_px)
            return with_animals(scenario, self.seed) if self.world_type == "moving" else scenario
        scenario = flight_scenario(self.scenario_file, self.seed, None)
        camera = scenario.camera.model_copy(update={"width_px": self.width_px, "height_px": self.height_px})
        return scenario.model_copy(update={"camera": camera})


def fly_world(spec: WorldSpec, out_dir: str | Path) -> dict:
    """Flies one world deterministically and returns its row (JSON-ready).

    Args:
        spec: the world.
        out_dir: the world's report folder (report.json, report.md, images).

    Returns:
        The report's fields (:class:`mission.simulated.report.FlightSummary`) plus ``key``, ``planner``,
        ``success``, ``flight_digest``, ``map_digest``, ``wall_s`` and ``cpu_s`` (this process).
    """
    start, cpu_start = time.perf_counter(), time.process_time()
    flight = fly_mission(
        out_dir,
        spec.scenario(),
        spec.mission(),
        route=None if spec.route_xy_m is None else Route(tuple(spec.route_xy_m)),
        progress=False,
        runner_config=spec.runner_config(),
        station=False,  # navigation only: the suite worlds hold no specimens
        fault=spec.fault,
        figures=spec.figures,
    )
    row = json.loads(json.dumps(asdict(flight.summary), default=float))
    row.update(
        key=spec.key,
        seed=spec.seed,
        planner=spec.planner,
        success=success(row),
        flight_digest=trajectory_digest(flight.log.truth),
        map_digest=grid_digest(flight.grid),
        wall_s=time.perf_counter() - start,
        cpu_s=time.process_time() - cpu_start,
    )
    if spec.route_xy_m is not None:
        row.update(
            world_type=spec.world_type,
            goal_term=spec.goal_term,
            **traverse_figures(flight, spec.forest_half_m),
        )
    return row
