"""The paper's evaluation pieces: a turn in place (the obstacle classifier's override) turns without moving,
the override wrapper takes over when its classifier says crash, and the evaluation's figures are its
episodes' ends."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from gymnasium.error import InvalidAction, ResetNeeded

from mission.onboard.learned.depth_dqn import ObstacleClassifier
from mission.simulated.rl.env import ForestSurveyEnv
from mission.simulated.rl.evaluate import ObstacleOverride, evaluate

SMALL = {"world_type": "static", "world_seeds": (40000, 40002), "goal_range_m": 8.0, "max_steps": 6}


@pytest.fixture(scope="module")
def env():
    env = ForestSurveyEnv(**SMALL)
    yield env
    env.close()


def _classifier(crash: bool) -> ObstacleClassifier:
    torch.manual_seed(0)
    net = ObstacleClassifier()
    with torch.no_grad():
        net.net[-1].weight.zero_()
        net.net[-1].bias.copy_(torch.tensor([-5.0, 5.0] if crash else [5.0, -5.0]))
    return net


def test_a_turn_in_place_turns_over_one_step_without_moving(env):
    with pytest.raises(ResetNeeded):
        ForestSurveyEnv(**SMALL).turn_in_place(1.0)
    _, info = env.reset(seed=3)
    _, reward, terminated, truncated, after = env.turn_in_place(np.pi / 2)
    assert after["position_xy_m"] == info["position_xy_m"] and after["t_s"] == pytest.approx(1.0)
    turned = (after["yaw_rad"] - info["yaw_rad"] + np.pi) % (2 * np.pi) - np.pi
    assert turned == pytest.approx(np.pi / 2) and not (terminated or truncated)
    assert reward == pytest.approx(-0.1)  # no progress, one step's penalty
    with pytest.raises(InvalidAction):
        env.turn_in_place(float("nan"))


def test_the_override_turns_whenever_its_classifier_says_crash(env):
    wrapped = ObstacleOverride(env, _classifier(crash=True))
    _, info = wrapped.reset(seed=3)
    infos = []
    for _ in range(4):
        _, _, terminated, truncated, step_info = wrapped.step(0)  # "forward", overridden each time
        infos.append(step_info)
    assert wrapped.overrides == 4
    assert {i["position_xy_m"] for i in infos} == {info["position_xy_m"]}  # it never moved
    assert infos[-1]["yaw_rad"] == pytest.approx(info["yaw_rad"], abs=1e-9)  # four quarter turns
    calm = ObstacleOverride(env, _classifier(crash=False))
    calm.reset(seed=3)
    _, _, _, _, moved = calm.step(0)
    assert calm.overrides == 0 and moved["position_xy_m"] != info["position_xy_m"]


def test_the_evaluation_counts_its_episodes_ends():
    env = ForestSurveyEnv(**SMALL, start_mode="mid_path")
    forward = evaluate(lambda observation: 0, env, world_seeds=(40000,), repeats=3, world_type="static")
    spinning = evaluate(
        lambda observation: 0,
        ObstacleOverride(env, _classifier(crash=True)),
        world_seeds=(40000,),
        repeats=3,
        world_type="static",
    )
    assert forward["episodes"] == spinning["episodes"] == 3
    assert sum(forward["reasons"].values()) == 3 and spinning["reasons"] == {"max steps": 3}
    assert spinning["mean_collisions"] == 0.0 and spinning["goal_rate"] == 0.0
    assert spinning["mean_steps"] == SMALL["max_steps"]
    # Spinning in place ends where it started (the mid-path start: half the line from the goal).
    assert spinning["mean_final_distance_m"] == pytest.approx(SMALL["goal_range_m"] / 2, abs=0.01)
    assert forward["mean_final_distance_m"] < spinning["mean_final_distance_m"]
    env.close()
