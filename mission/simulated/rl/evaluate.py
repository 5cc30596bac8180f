"""The seed paper's evaluation (its Tables 3 and 4): each agent, greedy, from a mid-path start, repeated, on
worlds no agent trained on -> the average distance from the goal when the bounded episode ends and the average
collisions.

An episode ends at the goal, at a collision (the environment terminates there: so an episode has 0 or 1
collision and "average collisions" is the share of episodes that crashed), on leaving the corridor or after
``max_steps``. Repeats differ by the reset seed: the animals' clock (moving worlds) and, for the paper's
classifier, nothing else: the agents are greedy.

:class:`ObstacleOverride` is the paper's obstacle classifier in the loop: when it says crash ahead, the
agent's action is replaced by a 90 degree turn in place (:meth:`ForestSurveyEnv.turn_in_place`) toward the
side of the depth image that is farther on average.
"""

from __future__ import annotations

from collections.abc import Callable

import gymnasium
import numpy as np
import torch

from mission.onboard.learned.depth_dqn import DepthQNet, ObstacleClassifier, farther_side_turn

EVAL_WORLD_SEEDS = (0, 1, 2)  # the navigator bench's worlds (seeds 0-999): no agent trains on them
EVAL_REPEATS = 10


def greedy(q_net: DepthQNet) -> Callable[[dict], int]:
    """The Q-network's greedy action for one observation dict."""
    q_net.eval()

    def act(observation: dict) -> int:
        with torch.inference_mode():
            depth = torch.from_numpy(observation["depth"])[None]
            goal = torch.from_numpy(observation["goal"])[None]
            return int(torch.argmax(q_net(depth, goal)[0]))

    return act


class ObstacleOverride(gymnasium.Wrapper):
    """Replaces the action with a 90 degree turn in place when ``classifier`` says crash ahead on the latest
    observation; ``overrides`` counts them."""

    def __init__(self, env, classifier: ObstacleClassifier, turn_rad: float = np.pi / 2) -> None:
        super().__init__(env)
        self.classifier = classifier.eval()
        self.turn_rad = float(turn_rad)
        self.overrides = 0
        self._depth: np.ndarray | None = None

    def reset(self, **kwargs):
        observation, info = self.env.reset(**kwargs)
        self._depth = observation["depth"]
        return observation, info

    def step(self, action):
        if self.classifier.crash_probability(self._depth) > self.classifier.config.crash_threshold:
            self.overrides += 1
            result = self.env.unwrapped.turn_in_place(farther_side_turn(self._depth, self.turn_rad))
        else:
            result = self.env.step(action)
        self._depth = result[0]["depth"]
        return result


def evaluate(
    act: Callable[[dict], int],
    env,
    world_seeds=EVAL_WORLD_SEEDS,
    repeats: int = EVAL_REPEATS,
    world_type: str = "moving",
) -> dict:
    """Flies ``act`` (observation -> action) from each world's mid-path start ``repeats`` times.

    Args:
        act: the agent.
        env: a :class:`~mission.simulated.rl.env.ForestSurveyEnv` with ``start_mode="mid_path"`` (or that
            wrapped in :class:`ObstacleOverride`).
        world_seeds: the worlds.
        repeats: reset seeds 0 .. repeats - 1 per world.
        world_type: "static" or "moving".

    Returns:
        ``episodes``, ``mean_final_distance_m``, ``mean_collisions``, ``goal_rate``, ``mean_steps`` and the
        ``reasons`` counted.
    """
    finals, collisions, goals, steps, reasons = [], [], [], [], {}
    for world_seed in world_seeds:
        for repeat in range(repeats):
            observation, info = env.reset(
                seed=repeat, options={"world_seed": int(world_seed), "world_type": world_type}
            )
            n, done = 0, False
            while not done:
                observation, _reward, terminated, truncated, info = env.step(act(observation))
                n, done = n + 1, terminated or truncated
            finals.append(info["distance_to_goal_m"])
            collisions.append(info["reason"] == "collision")
            goals.append(info["reason"] == "goal")
            steps.append(n)
            reasons[info["reason"]] = reasons.get(info["reason"], 0) + 1
    return {
        "episodes": len(finals),
        "mean_final_distance_m": float(np.mean(finals)),
        "mean_collisions": float(np.mean(collisions)),
        "goal_rate": float(np.mean(goals)),
        "mean_steps": float(np.mean(steps)),
        "reasons": reasons,
    }


def evaluate_agent(
    q_net: DepthQNet,
    classifier: ObstacleClassifier | None = None,
    world_seeds=EVAL_WORLD_SEEDS,
    repeats: int = EVAL_REPEATS,
) -> dict:
    """:func:`evaluate` of a greedy Q network in its own mid-path environment (defaults otherwise), with
    ``classifier`` in the loop (:class:`ObstacleOverride`; the result then counts its ``overrides``) when
    given."""
    from mission.simulated.rl.env import ForestSurveyEnv

    env = ForestSurveyEnv(start_mode="mid_path")
    if classifier is not None:
        env = ObstacleOverride(env, classifier)
    try:
        result = evaluate(greedy(q_net), env, world_seeds, repeats)
    finally:
        env.close()
    if classifier is not None:
        result["overrides"] = env.overrides
    return result
