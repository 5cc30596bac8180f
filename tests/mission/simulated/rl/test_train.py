"""The DQN agents learn in the forest environment: a short training on a tiny world turns a policy that
always turns away (and leaves the corridor) into one that flies to the goal, and its value of the start moves
to the return it really gets; training resumes where it stopped; every variant builds and steps."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mission.simulated.rl.agent import SylvanDQN, export_q_network
from mission.simulated.rl.env import ForestSurveyEnv
from mission.simulated.rl.evaluate import greedy
from mission.simulated.rl.train import VARIANTS, AgentTrainConfig, _vec_env, build_agent, train_agent

# A tiny world: static, a goal 8 m out (4 m of flight to its 3 m radius), at most 10 steps.
TINY = {"world_type": "static", "world_seeds": (40000, 40002), "goal_range_m": 8.0, "max_steps": 10}
GAMMA = 0.95


def _config(**fields) -> AgentTrainConfig:
    settings = dict(
        variant="dqn",
        steps=400,
        envs=1,
        learning_starts=100,
        train_freq=1,
        target_update=100,
        batch_size=16,
        buffer_size=1000,
        exploration_fraction=0.5,
        learning_rate=1e-3,
        checkpoint_every=10**6,
        env=TINY,
    )
    return AgentTrainConfig(**{**settings, **fields})


def _greedy_episodes(q_net, env, seeds):
    """Per episode: (discounted return, the end's reason, Q of the first state and action)."""
    act = greedy(q_net)
    out = []
    for seed in seeds:
        observation, _ = env.reset(seed=seed)
        with torch.inference_mode():
            q0 = q_net(
                torch.from_numpy(observation["depth"])[None], torch.from_numpy(observation["goal"])[None]
            )
        a0 = act(observation)
        g, discount, done, action = 0.0, 1.0, False, a0
        while not done:
            observation, reward, terminated, truncated, info = env.step(action)
            g, discount, done = g + discount * reward, discount * GAMMA, terminated or truncated
            action = act(observation)
        out.append((g, info["reason"], float(q0[0, a0])))
    return out


@pytest.fixture(scope="module")
def tiny_env():
    env = ForestSurveyEnv(**TINY)
    yield env
    env.close()


def test_a_short_training_turns_a_bad_policy_into_one_that_reaches_the_goal(tiny_env):
    torch.set_num_threads(1)
    config = _config()
    venv = _vec_env(config)
    try:
        model = build_agent(config, venv)
        with torch.no_grad():  # start from a policy that always turns left: it leaves the corridor
            for net in (model.q_net, model.q_net_target):
                net.q_net.advantage.bias.copy_(torch.tensor([0.0, 3.0, 0.0]))
        seeds = range(6)
        before = _greedy_episodes(export_q_network(model), tiny_env, seeds)
        model.learn(config.steps)
        after = _greedy_episodes(export_q_network(model), tiny_env, seeds)
    finally:
        venv.close()
    assert {reason for _, reason, _ in before} == {"corridor"}
    assert [reason for _, reason, _ in after].count("goal") >= 5
    assert np.mean([g for g, _, _ in after]) > np.mean([g for g, _, _ in before]) + 15.0

    # The value of the start moved toward the return the greedy policy really gets there (at least 30 % of
    # the way in 300 updates: the discounted return of 3 steps propagates through the target network).
    def value_error(episodes):
        return np.mean([abs(q - g) for (g, _, _), (_, _, q) in zip(after, episodes, strict=True)])

    assert value_error(after) < 0.7 * value_error(before)
    assert len(model.td_losses) == config.steps - config.learning_starts


def test_training_resumes_from_its_last_save(tmp_path):
    torch.set_num_threads(1)
    first, summary = train_agent(_config(steps=150, learning_starts=50), tmp_path, progress=False)
    assert (
        summary["steps"] == 150 and (tmp_path / "model.zip").is_file() and (tmp_path / "replay.pkl").is_file()
    )
    stored, first_s = first.replay_buffer.size(), summary["train_s"]
    resumed, summary = train_agent(
        _config(steps=220, learning_starts=50), tmp_path, resume=True, progress=False
    )
    assert summary["steps"] == 220 and resumed.num_timesteps == 220
    assert summary["train_s"] > first_s  # the training time adds up over the runs
    assert resumed.replay_buffer.size() == stored + 70  # the buffer came back and grew by the new steps
    with pytest.raises(Exception, match="another configuration"):
        train_agent(_config(steps=300, batch_size=8), tmp_path, resume=True, progress=False)


def test_environments_in_worker_processes_need_nothing_imported_by_their_parent():
    # Spawned workers import only what they are sent (pytest's main module imports nothing of Sylvan's).
    venv = _vec_env(_config(envs=2))
    try:
        observation = venv.reset()
        assert observation["depth"].shape == (2, 1, 60, 80) and observation["goal"].shape == (2, 3)
    finally:
        venv.close()


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_every_variant_builds_updates_and_exports(variant):
    torch.set_num_threads(1)
    config = _config(variant=variant, steps=40, learning_starts=20)
    venv = _vec_env(config)
    try:
        model = build_agent(config, venv)
        assert isinstance(model, SylvanDQN)
        model.learn(config.steps)
        net = export_q_network(model)
        observation = venv.reset()
        model.policy.set_training_mode(False)  # batch norm on its running statistics, as the export
        with torch.inference_mode():
            ours = net(torch.from_numpy(observation["depth"]), torch.from_numpy(observation["goal"]))
            theirs = model.q_net(model.policy.obs_to_tensor({k: v[0] for k, v in observation.items()})[0])
    finally:
        venv.close()
    torch.testing.assert_close(ours, theirs)
    assert model.double is (variant == "double")
    assert net.config.dueling is (variant == "dueling")
    assert bool(model.contrastive_losses) is (variant == "contrastive")
