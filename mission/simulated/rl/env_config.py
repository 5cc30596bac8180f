"""The settings of :class:`mission.simulated.rl.env.ForestSurveyEnv` (one validated, frozen pydantic model).

Every field has the default the environment is registered with; a bad field is refused with a pydantic
``ValidationError`` naming it, before any world is built.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

OBSERVATION_KEYS = ("depth", "grey", "pose")


class ForestSurveyConfig(BaseModel):
    """What one environment simulates and observes.

    Attributes:
        world_type: "static" (the suite's seeded world, :func:`mission.simulated.suite_world.suite_world`),
            "moving" (the same world with walking animals, ``moving_world``), or "mixed" (each episode draws
            one of the two).
        world_seeds: half-open range [first, last) the episodes' world seeds are drawn from (the default is
            disjoint from the navigator bench's 0-999 and the supervised dataset's 10000+, 20000+, 30000+).
        worlds_cached: how many built worlds an environment keeps (least recently used evicted). A world
            costs about 1 s to build and ~175 MB of memory (``bench/rl_env_speed.py``); a seed range
            no longer than this never rebuilds one.
        episodes_per_world: a drawn world serves this many episodes in a row (each with its own start, goal
            and animals' clock) before the next world is drawn; a reset given a seed always draws, so
            ``reset(seed=s)`` replays an episode. Building a world costs ~1 s, 20-100 steps of this
            environment: at 1 (a new world every episode) early training's short episodes would be
            build-bound (``bench/rl_env_speed.py``).
        step_s: simulated seconds per step (the paper's 3 s is one setting).
        speed_mps: forward speed, m/s (discrete: every step; continuous: the action's top speed).
        actions: "discrete" (0 forward, 1 turn +45 deg then forward, 2 turn -45 deg then forward) or
            "continuous" (forward-speed fraction, yaw-rate fraction of 45 deg/s), see the env.
        observations: which images and vectors the observation holds besides "goal": "depth" (always),
            "grey", "pose".
        depth_hw: (height, width) of the depth (and grey) image, pixels.
        max_range_m: depth is clipped here and scaled by it to [0, 1].
        depth_source: "render" (the renderer's z-buffer of the left camera; no right image is rendered) or
            "stereo" (the left and right images rendered at ``stereo_render_scale`` times ``depth_hw`` and
            matched by :mod:`mapping.disparity` with the obstacle mapper's settings, as the drone measures
            depth; slower).
        stereo_render_scale: with "stereo", the pair is rendered this many times larger than ``depth_hw``
            (4: the flight camera's 320 x 240 for 80 x 60; at 80 x 60 the 0.12 m baseline gives under 1 px
            of disparity beyond 5 m).
        goal_range_m: start-to-goal distance of a drawn episode, metres.
        goal_radius_m: the episode succeeds within this distance of the goal.
        corridor_half_m: the episode ends when the vehicle is farther than this from the start-goal line.
        max_steps: the episode is truncated after this many steps.
        start_mode: "home" (start at the line's start) or "mid_path" (halfway along it, as the paper's
            evaluation).
        progress_per_m, step_penalty, collision_penalty, corridor_penalty, goal_bonus: the reward's weights.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    world_type: Literal["static", "moving", "mixed"] = "moving"
    world_seeds: tuple[int, int] = (40000, 41000)
    worlds_cached: int = Field(4, ge=1, le=64)
    episodes_per_world: int = Field(16, ge=1)
    step_s: float = Field(1.0, gt=0.0, le=10.0)
    speed_mps: float = Field(2.0, gt=0.0, le=10.0)
    actions: Literal["discrete", "continuous"] = "discrete"
    observations: tuple[str, ...] = ("depth",)
    depth_hw: tuple[int, int] = (60, 80)
    max_range_m: float = Field(10.0, gt=0.0, le=100.0)
    depth_source: Literal["render", "stereo"] = "render"
    stereo_render_scale: int = Field(4, ge=1, le=8)
    goal_range_m: float = Field(25.0, gt=0.0, le=45.0)
    goal_radius_m: float = Field(3.0, gt=0.0)
    corridor_half_m: float = Field(8.0, gt=0.0)
    max_steps: int = Field(60, ge=1)
    start_mode: Literal["home", "mid_path"] = "home"
    progress_per_m: float = 1.0
    step_penalty: float = 0.1
    collision_penalty: float = 10.0
    corridor_penalty: float = 10.0
    goal_bonus: float = 10.0

    @field_validator("world_seeds")
    @classmethod
    def _seed_range(cls, seeds: tuple[int, int]) -> tuple[int, int]:
        if not (0 <= seeds[0] < seeds[1]):
            raise ValueError(
                f"world_seeds must be a half-open range [first, last) of seeds >= 0, got {seeds}"
            )
        return seeds

    @field_validator("observations")
    @classmethod
    def _observations(cls, keys: tuple[str, ...]) -> tuple[str, ...]:
        unknown = [k for k in keys if k not in OBSERVATION_KEYS]
        if unknown or "depth" not in keys or len(set(keys)) != len(keys):
            raise ValueError(
                f"observations must be distinct keys of {OBSERVATION_KEYS} with 'depth' in them, got {keys}"
            )
        return keys

    @field_validator("depth_hw")
    @classmethod
    def _depth_hw(cls, hw: tuple[int, int]) -> tuple[int, int]:
        if not (16 <= hw[0] <= 480 and 16 <= hw[1] <= 640):
            raise ValueError(f"depth_hw must be (height 16-480, width 16-640) pixels, got {hw}")
        return hw

    @model_validator(mode="after")
    def _goal_outside_radius(self) -> ForestSurveyConfig:
        start_m = self.goal_range_m / 2.0 if self.start_mode == "mid_path" else self.goal_range_m
        if self.goal_radius_m >= start_m:
            raise ValueError(
                f"goal_radius_m ({self.goal_radius_m}) must be smaller than the start's distance to the goal "
                f"({start_m} m with start_mode {self.start_mode!r})"
            )
        return self
