"""``Sylvan/ForestSurvey-v0``: fly from a start to a goal through a seeded Sylvan forest on depth images.

The world is the navigator bench's: the suite's seeded world (:func:`mission.simulated.suite_world.
suite_world`, trees, rocks, bushes) or the same world with walking animals (``moving_world``); the vehicle is
kinematic (:mod:`mission.simulated.rl.kinematics`: why, and the swept collision check) at
:data:`~mission.simulated.learning.dataset.FLIGHT_ALTITUDE_AGL_M` above the terrain; the episode's start and
goal are drawn clear and reachable (:mod:`mission.simulated.rl.episodes`); the depth image is rendered or
stereo-matched (:mod:`mission.simulated.rl.observe`). Settings: :class:`~mission.simulated.rl.env_config.
ForestSurveyConfig` (keyword arguments of ``gymnasium.make`` are its fields).

Observation (``spaces.Dict``):

* ``"depth"``: (1, H, W) float32 in [0, 1], ``min(z, max_range_m) / max_range_m`` along the left camera's
  optical axis; 1.0 is no return within range (sky, far, a stereo hole);
* ``"goal"``: (3,) float32, (distance to the goal / ``goal_range_m`` clipped to 1, cos and sin of the goal's
  bearing relative to the vehicle's heading);
* with "grey" in ``observations``, ``"grey"``: (1, H, W) uint8, the left image in grey;
* with "pose", ``"pose"``: (3,) float32, (x_m, y_m, yaw_rad) in the world ENU frame: the TRUE pose (the
  simulator's, not an estimate).

Actions: ``Discrete(3)`` (0 forward, 1 turn +45 deg (left) then forward, 2 turn -45 deg then forward, each
flying ``speed_mps * step_s`` metres), or with ``actions="continuous"`` ``Box([-1, -1], [1, 1])`` (forward
speed from 0 to ``speed_mps``, yaw rate as a fraction of 45 deg/s, held over ``step_s``). An action outside
the space, NaN included, raises :class:`gymnasium.error.InvalidAction`; a step before :meth:`reset` (or after
the episode ended) raises :class:`gymnasium.error.ResetNeeded`.

Reward (the paper's): metres of distance to the goal gained times ``progress_per_m``, minus ``step_penalty``
per step; the episode terminates on a collision (minus ``collision_penalty``), on leaving the corridor
(farther than ``corridor_half_m`` from the start-goal line, behind the line's start, or off the terrain:
minus ``corridor_penalty``) and within ``goal_radius_m`` of the goal (plus ``goal_bonus``), at the sub-step
where it happens (the vehicle stops there); it is truncated after ``max_steps``.

Time: the episode's clock starts at 0 and advances ``step_s`` per step (less on the step that ends it); the
animals walk on the world's clock, which starts at ``t0_s`` (drawn in [0, 600) s for a moving world).

``info`` after reset and each step: ``world_seed`` (replay an episode with ``options={"world_seed": ...}`` or
the same reset seed), ``world_type``, ``start_xy_m`` (the start-goal line's start; the vehicle starts there,
or halfway with ``start_mode="mid_path"``), ``goal_xy_m``, ``position_xy_m``, ``yaw_rad``,
``distance_to_goal_m``, ``t_s``, ``reason`` (None while running; "goal", "collision", "corridor", "max
steps", "goal unreachable": an unreachable episode says so from its reset and is truncated at its first
step), ``collision_kind`` (None or "tree", "rock", "bush", "animal"), ``forward_blocked`` (whether flying
straight on for one step from here would collide, the animals held where they are now: the crash / no-crash
label), ``seed`` (= ``world_seed``), ``t0_s`` and ``blocked_line`` (whether a blind straight flight from the
start would hit a static obstacle).

Worlds: a reset draws the world type ("mixed") and seed (``world_seeds``); a drawn world serves
``episodes_per_world`` episodes in a row before the next is drawn (a reset given a seed always draws), and the
environment keeps the last ``worlds_cached`` built worlds.

``reset(options=...)`` may pin an episode: ``world_seed`` (int), ``world_type`` ("static" or "moving"),
``start_xy_m`` and ``goal_xy_m`` (both or neither; the line as given, any length).
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.error import InvalidAction, ResetNeeded

from mission.onboard.learned.depth_dqn import goal_observation
from mission.simulated.learning.dataset import FLIGHT_ALTITUDE_AGL_M
from mission.simulated.learning.expert import level_pose
from mission.simulated.learning.poses import MAX_START_S
from mission.simulated.rl import episodes
from mission.simulated.rl.env_config import ForestSurveyConfig
from mission.simulated.rl.kinematics import CollisionModel, continuous_motion, discrete_motion, turn_motion
from mission.simulated.rl.observe import DepthEye

OPTION_KEYS = ("world_seed", "world_type", "start_xy_m", "goal_xy_m")
TERRAIN_MARGIN_M = 0.5


@dataclass
class _BuiltWorld:
    scenario: object
    world: object
    collision: CollisionModel
    eye: DepthEye

    def close(self) -> None:
        self.eye.close()
        self.world.close()


class ForestSurveyEnv(gymnasium.Env):
    """See the module docstring.

    Args:
        config: the settings (None: the defaults); keyword arguments override its fields.
        render_mode: None or "rgb_array" (the left camera's RGB image at the depth size).

    Raises:
        pydantic.ValidationError: a bad setting (before anything is built).
        ValueError: an unknown render mode.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 1}

    def __init__(
        self, config: ForestSurveyConfig | dict | None = None, render_mode: str | None = None, **fields
    ):
        if isinstance(config, ForestSurveyConfig):
            config = config.model_dump()
        self.config = ForestSurveyConfig(**{**(config or {}), **fields})
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}"
            )
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": 1.0 / self.config.step_s}
        c = self.config
        height, width = c.depth_hw
        observation = {
            "depth": spaces.Box(0.0, 1.0, (1, height, width), np.float32),
            "goal": spaces.Box(-1.0, 1.0, (3,), np.float32),
        }
        if "grey" in c.observations:
            observation["grey"] = spaces.Box(0, 255, (1, height, width), np.uint8)
        if "pose" in c.observations:
            observation["pose"] = spaces.Box(-np.inf, np.inf, (3,), np.float32)
        self.observation_space = spaces.Dict(observation)
        if c.actions == "discrete":
            self.action_space = spaces.Discrete(3)
        else:
            self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self._worlds: OrderedDict[tuple[str, int], _BuiltWorld] = OrderedDict()
        self._built: _BuiltWorld | None = None
        self._running = False
        self._drawn: tuple[str, int] | None = None  # the world drawn last, and how many episodes it served
        self._drawn_episodes = 0

    # ----------------------------------------------------------------------------------------- worlds
    def _world(self, world_type: str, seed: int) -> _BuiltWorld:
        from mission.simulated.suite_world import moving_world, suite_world
        from sim.world import World

        key = (world_type, int(seed))
        if key in self._worlds:
            self._worlds.move_to_end(key)
            return self._worlds[key]
        height, width = self.config.depth_hw
        scenario = (moving_world if world_type == "moving" else suite_world)(int(seed), width, height)
        world = World.build(scenario.world, scenario.seed)
        try:
            collision = CollisionModel(world, scenario.vehicle.radius_m, FLIGHT_ALTITUDE_AGL_M)
            c = self.config
            eye = DepthEye(scenario, world, c.depth_hw, c.max_range_m, c.depth_source, c.stereo_render_scale)
        except Exception:
            world.close()
            raise
        self._worlds[key] = built = _BuiltWorld(scenario, world, collision, eye)
        while len(self._worlds) > self.config.worlds_cached:
            _, old = self._worlds.popitem(last=False)
            old.close()
        return built

    # ------------------------------------------------------------------------------------------ reset
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = sorted(set(options) - set(OPTION_KEYS))
        if unknown:
            raise ValueError(f"reset options: unknown keys {unknown}; known: {OPTION_KEYS}")
        if ("start_xy_m" in options) != ("goal_xy_m" in options):
            raise ValueError("reset options: give start_xy_m and goal_xy_m together (or neither)")
        c, rng = self.config, self.np_random
        # Every draw is made whatever the options pin, so a seed gives the same rest of the episode.
        drawn_type = ("static", "moving")[int(rng.integers(2))] if c.world_type == "mixed" else c.world_type
        drawn_seed = int(rng.integers(*c.world_seeds))
        keep = self._drawn is not None and seed is None and self._drawn_episodes < c.episodes_per_world
        if keep:  # the drawn world serves another episode
            drawn_type, drawn_seed = self._drawn
            self._drawn_episodes += 1
        else:
            self._drawn, self._drawn_episodes = (drawn_type, drawn_seed), 1
        world_type = str(options.get("world_type", drawn_type))
        if world_type not in ("static", "moving"):
            raise ValueError(f"reset options: world_type must be 'static' or 'moving', got {world_type!r}")
        world_seed = int(options.get("world_seed", drawn_seed))
        if world_seed < 0:
            raise ValueError(f"reset options: world_seed must be >= 0, got {world_seed}")
        self._built = built = self._world(world_type, world_seed)
        self._t0_ns = int(rng.integers(0, round(MAX_START_S * 1e9))) if built.collision.moving else 0
        if "goal_xy_m" in options:
            line = episodes.pinned_line(
                built.collision, c, options["start_xy_m"], options["goal_xy_m"], self._t0_ns
            )
        else:
            line = episodes.draw_line(built.collision, built.world.config.survey_area, c, rng, self._t0_ns)
        self._world_type, self._world_seed, self._line = world_type, world_seed, line
        self._xy = line.start_xy_m.astype(float).copy()
        direction = line.goal_xy_m - line.start_xy_m
        self._yaw = float(np.arctan2(direction[1], direction[0])) if np.any(direction) else 0.0
        self._t_s, self._steps = 0.0, 0
        self._reason = None if line.reachable else "goal unreachable"
        self._collision_kind = None
        self._running = True
        return self._observe(), self._info()

    # ------------------------------------------------------------------------------------------- step
    def step(self, action):
        if not self._running:
            raise ResetNeeded("ForestSurveyEnv: call reset() before step() (and after an episode ends)")
        c = self.config
        command = self._discrete(action) if c.actions == "discrete" else self._continuous(action)
        if not self._line.reachable:
            return self._truncate_unreachable()
        if c.actions == "discrete":
            motion = discrete_motion(self._xy, self._yaw, command, c.speed_mps, c.step_s)
        else:
            motion = continuous_motion(self._xy, self._yaw, *command, c.speed_mps, c.step_s)
        return self._advance(motion)

    def turn_in_place(self, angle_rad: float):
        """One step that turns the vehicle by ``angle_rad`` (left +) where it is, over ``step_s`` (the
        animals walk on; one may walk into it): the seed paper's obstacle-classifier override. Returns what
        :meth:`step` returns.

        Raises:
            ResetNeeded: before :meth:`reset` or after the episode ended.
            InvalidAction: an angle that is not finite.
        """
        if not self._running:
            raise ResetNeeded("ForestSurveyEnv: call reset() before turn_in_place()")
        if not np.isfinite(angle_rad):
            raise InvalidAction(f"turn_in_place: the angle must be finite, got {angle_rad!r}")
        if not self._line.reachable:
            return self._truncate_unreachable()
        return self._advance(turn_motion(self._xy, self._yaw, float(angle_rad), self.config.step_s))

    def _truncate_unreachable(self):
        """The one step of an episode whose goal is unreachable: truncated where it stands."""
        self._running = False
        self._steps += 1
        return self._observe(), 0.0, False, True, self._info()

    def _advance(self, motion):
        """Moves the vehicle along ``motion`` to its first event (collision, corridor, goal) -> step()'s
        result."""
        c = self.config
        collision = self._built.collision
        now_ns = self._animals_t_ns()
        times = now_ns + np.round(motion.t_s * 1e9).astype(np.int64) if collision.moving else None
        events = []  # (sub-step index, priority, reason, kind)
        contact = collision.first_contact(motion.xy_m, times)
        if contact is not None:
            events.append((contact[0], 0, "collision", contact[1]))
        outside = np.flatnonzero(self._outside(motion.xy_m))
        if outside.size:
            events.append((int(outside[0]), 1, "corridor", None))
        near = np.flatnonzero(np.linalg.norm(motion.xy_m - self._line.goal_xy_m, axis=1) <= c.goal_radius_m)
        if near.size:
            events.append((int(near[0]), 2, "goal", None))
        k, _, reason, kind = min(events) if events else (len(motion.t_s) - 1, 3, None, None)
        before_m = self._distance_m()
        self._xy = motion.xy_m[k].copy()
        self._yaw = float(motion.yaw_rad[k])
        self._t_s += float(motion.t_s[k])
        self._steps += 1
        reward = c.progress_per_m * (before_m - self._distance_m()) - c.step_penalty
        reward += {
            "collision": -c.collision_penalty,
            "corridor": -c.corridor_penalty,
            "goal": c.goal_bonus,
        }.get(reason, 0.0)
        terminated = reason is not None
        truncated = not terminated and self._steps >= c.max_steps
        if truncated:
            reason = "max steps"
        self._reason, self._collision_kind = reason, kind
        self._running = not (terminated or truncated)
        return self._observe(), float(reward), terminated, truncated, self._info()

    def _discrete(self, action) -> int:
        if isinstance(action, np.ndarray) and action.shape == (1,):
            action = action[0]  # a vector env's or SB3's single action
        if isinstance(action, bool | np.bool_) or not self.action_space.contains(action):
            raise InvalidAction(f"action must be 0, 1 or 2 (Discrete(3)), got {action!r}")
        return int(action)

    def _continuous(self, action) -> tuple[float, float]:
        try:
            values = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError):
            raise InvalidAction(f"action must be 2 numbers in [-1, 1], got {action!r}") from None
        if values.shape != (2,) or not np.all(np.isfinite(values)) or np.any(np.abs(values) > 1.0 + 1e-6):
            raise InvalidAction(
                f"action must be 2 finite numbers in [-1, 1] (forward, yaw rate), got {action!r}"
            )
        return float(np.clip(values[0], -1.0, 1.0)), float(np.clip(values[1], -1.0, 1.0))

    def _outside(self, xy_m: np.ndarray) -> np.ndarray:
        along, cross = episodes.corridor_coordinates(self._line.line_start_xy_m, self._line.goal_xy_m, xy_m)
        half = self._built.world.config.terrain.size_m / 2.0 - TERRAIN_MARGIN_M
        off = np.any(np.abs(xy_m) > half, axis=1)
        return (np.abs(cross) > self.config.corridor_half_m) | (along < 0.0) | off

    # -------------------------------------------------------------------------------- observing
    def _animals_t_ns(self) -> int:
        return self._t0_ns + round(self._t_s * 1e9)

    def _distance_m(self) -> float:
        return float(np.linalg.norm(self._line.goal_xy_m - self._xy))

    def _observe(self) -> dict[str, np.ndarray]:
        built = self._built
        if built.world.animals:
            built.world.move_animals(self._animals_t_ns())
        z_m = built.world.terrain_height_m(*self._xy) + FLIGHT_ALTITUDE_AGL_M
        T_world_body = level_pose(self._xy[0], self._xy[1], z_m, self._yaw)
        observation = {
            "depth": built.eye.observe(T_world_body),
            "goal": goal_observation(self._line.goal_xy_m - self._xy, self._yaw, self.config.goal_range_m),
        }
        if "grey" in self.config.observations:
            observation["grey"] = built.eye.grey()
        if "pose" in self.config.observations:
            yaw = (self._yaw + np.pi) % (2.0 * np.pi) - np.pi
            observation["pose"] = np.array([self._xy[0], self._xy[1], yaw], dtype=np.float32)
        return observation

    def forward_blocked(self) -> bool:
        """Whether flying straight on for one step from the current state would collide (the swept check,
        the animals held where they are now)."""
        c = self.config
        motion = discrete_motion(self._xy, self._yaw, 0, c.speed_mps, c.step_s)
        moving = self._built.collision.moving
        held = self._animals_t_ns() if moving else None
        return self._built.collision.first_contact(motion.xy_m, held) is not None

    def _info(self) -> dict:
        line = self._line
        return {
            "world_seed": self._world_seed,
            "world_type": self._world_type,
            "start_xy_m": (float(line.line_start_xy_m[0]), float(line.line_start_xy_m[1])),
            "goal_xy_m": (float(line.goal_xy_m[0]), float(line.goal_xy_m[1])),
            "position_xy_m": (float(self._xy[0]), float(self._xy[1])),
            "yaw_rad": float((self._yaw + np.pi) % (2.0 * np.pi) - np.pi),
            "distance_to_goal_m": self._distance_m(),
            "t_s": float(self._t_s),
            "reason": self._reason,
            "collision_kind": self._collision_kind,
            "forward_blocked": bool(self.forward_blocked()),
            "seed": self._world_seed,
            "t0_s": self._t0_ns / 1e9,
            "blocked_line": bool(line.blocked),
        }

    @property
    def world(self):
        """The current episode's :class:`sim.world.World` (ground truth for evaluation and tests; None before
        the first reset). Its animals stand where they are at the episode's current time."""
        return None if self._built is None else self._built.world

    # ------------------------------------------------------------------------------------- render
    def render(self):
        """The left camera's RGB image (H, W, 3) uint8 at the depth size, with ``render_mode="rgb_array"``
        (None otherwise)."""
        if self.render_mode != "rgb_array":
            return None
        if self._built is None:
            raise ResetNeeded("ForestSurveyEnv: call reset() before render()")
        return self._built.eye.rgb.copy()

    def close(self) -> None:
        """Frees every built world's pybullet client (idempotent)."""
        while self._worlds:
            _, built = self._worlds.popitem()
            built.close()
        self._built = None
        self._running = False
        super().close()
