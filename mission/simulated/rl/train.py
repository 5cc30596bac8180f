"""Training the reinforcement-learning seed's agents in the forest environment: DQN and its variants
(:mod:`mission.simulated.rl.agent`), and the obstacle classifier (:mod:`mission.simulated.rl.obstacle`).

:func:`train_agent` trains one variant (:data:`VARIANTS`) for ``steps`` environment steps on ``envs``
environments in worker processes (SB3's ``SubprocVecEnv``), seeded, with a tqdm bar, and keeps its state in
``work_dir`` (the model and its replay buffer every ``checkpoint_every`` steps): ``resume=True`` continues
from the last one, so an interrupted run ends where an uninterrupted one would have (up to the steps since
that save).

:func:`train_shipped` is ``sylvan train policy dqn_contrastive``: the self-supervised DQN, then the obstacle
classifier, written as the navigator's one checkpoint (:class:`~mission.onboard.learned.depth_dqn.DQNAgent`).
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import torch
from pydantic import BaseModel, ConfigDict, Field
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv
from tqdm import tqdm

from mapping.errors import ConfigError
from mission.simulated.rl.agent import DepthQPolicy, SylvanDQN

logger = logging.getLogger(__name__)

# variant -> SylvanDQN keyword arguments (the policy's q_config under "q_config").
VARIANTS: dict[str, dict] = {
    "dqn": {},
    "double": {"double": True},
    "dueling": {"q_config": {"dueling": True}},
    "contrastive": {"contrastive": {}},
}


class AgentTrainConfig(BaseModel):
    """One training run. The DQN settings are SB3's (``buffer_size`` transitions, ``train_freq`` environment
    steps per update, ``target_update`` steps between target-network copies, epsilon annealed from 1 to
    ``final_epsilon`` over ``exploration_fraction`` of the steps)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    variant: str = "contrastive"
    steps: int = Field(30_000, ge=1)
    seed: int = 0
    envs: int = Field(2, ge=1)
    env: dict = Field(default_factory=dict, description="ForestSurveyConfig fields")
    buffer_size: int = Field(20_000, ge=100)
    learning_starts: int = Field(1_000, ge=0)
    batch_size: int = Field(32, ge=2)
    train_freq: int = Field(4, ge=1)
    target_update: int = Field(1_000, ge=1)
    exploration_fraction: float = Field(0.3, gt=0.0, le=1.0)
    final_epsilon: float = Field(0.05, ge=0.0, le=1.0)
    gamma: float = Field(0.95, gt=0.0, le=1.0)
    learning_rate: float = Field(5e-4, gt=0.0)
    checkpoint_every: int = Field(5_000, ge=1)
    threads: int = Field(1, ge=1)


class _Progress(BaseCallback):
    """A tqdm bar over the environment steps, with the last episodes' mean return; saves every
    ``checkpoint_every`` steps."""

    def __init__(self, total: int, save, every: int, enabled: bool) -> None:
        super().__init__()
        self.bar = tqdm(total=total, desc="rl steps", unit="step", disable=not enabled)
        self.save, self.every, self._next_save = save, every, every

    def _on_training_start(self) -> None:
        self.bar.n = self.num_timesteps
        self._next_save = (self.num_timesteps // self.every + 1) * self.every
        self.bar.refresh()

    def _on_step(self) -> bool:
        self.bar.update(self.num_timesteps - self.bar.n)
        episodes = self.model.ep_info_buffer
        if episodes:
            mean = sum(e["r"] for e in episodes) / len(episodes)
            self.bar.set_postfix_str(f"return {mean:.2f} over {len(episodes)} episodes", refresh=False)
        if self.num_timesteps >= self._next_save:
            self.save()
            self._next_save += self.every
        return True

    def _on_training_end(self) -> None:
        self.bar.close()


def _vec_env(config: AgentTrainConfig):
    """``config.envs`` environments: in this process for one, else each in a worker process (spawned: the
    environment class travels by reference, so a worker imports it whatever its parent imported)."""
    from mission.simulated.rl.env import ForestSurveyEnv

    cls = SubprocVecEnv if config.envs > 1 else DummyVecEnv
    kwargs = {"start_method": "spawn"} if config.envs > 1 else None
    return make_vec_env(
        ForestSurveyEnv,
        n_envs=config.envs,
        seed=config.seed,
        env_kwargs=dict(config.env),
        vec_env_cls=cls,
        vec_env_kwargs=kwargs,
    )


def build_agent(config: AgentTrainConfig, env) -> SylvanDQN:
    """An untrained agent of ``config.variant`` on ``env`` (a vector env)."""
    if config.variant not in VARIANTS:
        raise ConfigError(f"unknown DQN variant {config.variant!r}; known: {', '.join(VARIANTS)}")
    from mission.simulated.rl.env_config import ForestSurveyConfig

    options = dict(VARIANTS[config.variant])
    env_config = ForestSurveyConfig(**config.env)
    q_config = {  # the networks read the environment's observation as it is
        "depth_hw": env_config.depth_hw,
        "max_range_m": env_config.max_range_m,
        "goal_range_m": env_config.goal_range_m,
        **options.pop("q_config", {}),
    }
    return SylvanDQN(
        DepthQPolicy,
        env,
        learning_rate=config.learning_rate,
        buffer_size=config.buffer_size,
        learning_starts=config.learning_starts,
        batch_size=config.batch_size,
        gamma=config.gamma,
        train_freq=config.train_freq,
        target_update_interval=config.target_update,
        exploration_fraction=config.exploration_fraction,
        exploration_final_eps=config.final_epsilon,
        policy_kwargs={"q_config": q_config},
        seed=config.seed,
        verbose=0,
        device="cpu",
        **options,
    )


def train_agent(config: AgentTrainConfig, work_dir: Path, *, resume: bool = False, progress: bool = True):
    """Trains (or, with ``resume``, continues) one agent -> (the model, a summary dict).

    Files in ``work_dir``: ``model.zip`` and ``replay.pkl`` (the last save), ``config.json``.

    Raises:
        ConfigError: an unknown variant, or ``resume`` with a saved run of another configuration.
    """
    work_dir = Path(work_dir)
    work_dir.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(config.threads)
    model_path, replay_path, config_path = (
        work_dir / "model.zip",
        work_dir / "replay.pkl",
        work_dir / "config.json",
    )
    resuming = resume and model_path.is_file()
    if resuming:  # before any environment is started
        saved = AgentTrainConfig.model_validate_json(config_path.read_text())
        if saved.model_dump(mode="json", exclude={"steps"}) != config.model_dump(
            mode="json", exclude={"steps"}
        ):
            raise ConfigError(f"{work_dir} holds a run of another configuration: {saved}")
    env = _vec_env(config)
    try:
        if resuming:
            model = SylvanDQN.load(model_path, env=env, device="cpu")
            if replay_path.is_file():
                model.load_replay_buffer(replay_path)
            logger.info("resumed %s at %d steps", config.variant, model.num_timesteps)
        else:
            model = build_agent(config, env)
        config_path.write_text(config.model_dump_json(indent=1))

        started = time.perf_counter()
        before_s = float(getattr(model, "training_s", 0.0))  # the runs before a resume, to their last save

        def save() -> None:
            model.training_s = before_s + time.perf_counter() - started  # saved with the model
            model.save(model_path)
            model.save_replay_buffer(replay_path)

        remaining = max(0, config.steps - model.num_timesteps)
        callback = _Progress(config.steps, save, config.checkpoint_every, progress)
        model.learn(remaining, callback=callback, reset_num_timesteps=False)
        save()
        episodes = list(model.ep_info_buffer)
        summary = {
            "variant": config.variant,
            "steps": int(model.num_timesteps),
            "updates": int(model._n_updates),
            "train_s": model.training_s,  # wall seconds over every run of this work folder
            "last_episodes_return": (sum(e["r"] for e in episodes) / len(episodes)) if episodes else None,
            "contrastive_loss_first_last": (
                [model.contrastive_losses[0], model.contrastive_losses[-1]]
                if model.contrastive_losses
                else None
            ),
        }
        return model, summary
    finally:
        env.close()


OBSTACLE_TRAIN_SEEDS = (41000, 42000)  # the classifier's worlds: apart from the agent's (40000-40999)
OBSTACLE_VALIDATION_SEEDS = (42000, 43000)


def train_obstacle_classifier(
    env_fields: dict, samples: int, seed: int, *, epochs: int = 15, progress: bool = True
) -> tuple[object, dict]:
    """Collects balanced crash / no-crash samples on the classifier's own worlds (train and validation apart)
    and trains it -> (classifier, metrics with the per-class validation accuracy)."""
    from mission.simulated.rl.env import ForestSurveyEnv
    from mission.simulated.rl.obstacle import collect_samples, train_classifier

    data = {}
    for split, seeds, n, offset in (
        ("train", OBSTACLE_TRAIN_SEEDS, samples, 0),
        ("validation", OBSTACLE_VALIDATION_SEEDS, max(100, samples // 4), 1),
    ):
        env = ForestSurveyEnv(**{**env_fields, "world_seeds": seeds})
        try:
            data[split] = collect_samples(env, n, seed + offset, progress=progress)
        finally:
            env.close()
    from mission.onboard.learned.depth_dqn import ObstacleConfig
    from mission.simulated.rl.env_config import ForestSurveyConfig

    env = ForestSurveyConfig(**env_fields)
    shape = ObstacleConfig(depth_hw=env.depth_hw, max_range_m=env.max_range_m)
    net, metrics = train_classifier(
        data["train"], data["validation"], epochs=epochs, seed=seed, config=shape, progress=progress
    )
    metrics.update(train_samples=len(data["train"][1]), validation_samples=len(data["validation"][1]))
    return net, metrics


def train_shipped(
    out: Path,
    work_dir: Path,
    *,
    config: AgentTrainConfig | None = None,
    obstacle_samples: int = 2_000,
    resume: bool = False,
    progress: bool = True,
) -> dict:
    """``sylvan train policy dqn_contrastive``: the self-supervised DQN and the obstacle classifier, written
    to ``out`` as one :class:`~mission.onboard.learned.depth_dqn.DQNAgent` checkpoint -> a summary."""
    from mission.onboard.learned import checkpoints
    from mission.onboard.learned.depth_dqn import DQNAgent, DQNAgentConfig
    from mission.simulated.rl.agent import export_q_network
    from mission.simulated.rl.env_config import ForestSurveyConfig

    config = config or AgentTrainConfig()
    model, summary = train_agent(config, Path(work_dir) / config.variant, resume=resume, progress=progress)
    q_net = export_q_network(model)
    started = time.perf_counter()
    classifier, obstacle = train_obstacle_classifier(
        dict(config.env), obstacle_samples, config.seed, progress=progress
    )
    summary["obstacle_s"] = time.perf_counter() - started
    env = ForestSurveyConfig(**config.env)
    agent = DQNAgent(DQNAgentConfig(q=q_net.config, obstacle=classifier.config, step_s=env.step_s))
    agent.q.load_state_dict(q_net.state_dict())
    agent.obstacle.load_state_dict(classifier.state_dict())
    training = {
        "config": config.model_dump(mode="json"),
        "env": env.model_dump(mode="json"),
        "agent": summary,
        "obstacle": {k: v for k, v in obstacle.items() if k != "history"},
    }
    checkpoints.save_policy(out, "dqn_contrastive", agent.eval(), training=training)
    return {"checkpoint": str(out), "size_mb": Path(out).stat().st_size / 1e6, **training}
