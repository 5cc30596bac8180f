"""The seed paper's obstacle classifier (crash / no crash ahead), trained on the environment's own labels.

Samples are the depth observations of states visited by a random policy in the forest environment, each
labelled by ``info["forward_blocked"]`` (would flying straight on for one step collide: the simulator's swept
check, so no human labels). Crashes ahead are the rarer class: :func:`collect_samples` keeps at most
``max_fraction`` of either class, so the classifier is trained on a balanced set, and
:func:`per_class_accuracy` reports each class apart, as the paper does (80 % / 95 %).
"""

from __future__ import annotations

import logging

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from mapping.errors import ConfigError
from mission.onboard.learned.depth_dqn import CRASH, NO_CRASH, ObstacleClassifier, ObstacleConfig

logger = logging.getLogger(__name__)


def collect_samples(
    env,
    samples: int,
    seed: int,
    max_fraction: float = 0.5,
    max_steps: int | None = None,
    progress: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """``samples`` (depth (N, 1, H, W) float32, label (N,) int64: 1 crash ahead) from random-action episodes
    of ``env`` (a :class:`mission.simulated.rl.env.ForestSurveyEnv`), at most ``max_fraction`` of each class.

    Raises:
        ConfigError: the classes could not be filled within ``max_steps`` steps (default 50 x samples).
    """
    rng = np.random.default_rng(seed)
    per_class = int(np.ceil(samples * max_fraction))
    kept: dict[int, list[np.ndarray]] = {CRASH: [], NO_CRASH: []}
    max_steps = max_steps or 50 * samples
    env.action_space.seed(int(rng.integers(2**31)))
    observation, info = env.reset(seed=int(rng.integers(2**31)))
    bar = tqdm(total=samples, desc="obstacle samples", unit="sample", disable=not progress)
    steps = 0
    while sum(len(v) for v in kept.values()) < samples:
        if steps >= max_steps:
            raise ConfigError(
                f"obstacle samples: {len(kept[CRASH])} crash / {len(kept[NO_CRASH])} clear after "
                f"{steps} steps"
            )
        label = CRASH if info["forward_blocked"] else NO_CRASH
        if len(kept[label]) < per_class and info.get("reason") is None:
            kept[label].append(observation["depth"].copy())
            bar.update(1)
        observation, _reward, terminated, truncated, info = env.step(env.action_space.sample())
        steps += 1
        if terminated or truncated:  # unseeded: the env's own stream goes on, its world serves more episodes
            observation, info = env.reset()
    bar.close()
    depth = np.stack(kept[CRASH] + kept[NO_CRASH]).astype(np.float32)
    labels = np.array([CRASH] * len(kept[CRASH]) + [NO_CRASH] * len(kept[NO_CRASH]), dtype=np.int64)
    return depth, labels


def per_class_accuracy(net: ObstacleClassifier, depth: np.ndarray, labels: np.ndarray) -> dict[str, float]:
    """{"crash": accuracy on the crash samples, "no_crash": on the clear ones} at the config's threshold."""
    net.eval()
    with torch.inference_mode():
        p_crash = torch.softmax(net(torch.from_numpy(depth)), dim=1)[:, CRASH].numpy()
    predicted = np.where(p_crash > net.config.crash_threshold, CRASH, NO_CRASH)
    return {
        name: float(np.mean(predicted[labels == value] == value)) if np.any(labels == value) else float("nan")
        for name, value in (("crash", CRASH), ("no_crash", NO_CRASH))
    }


def train_classifier(
    train: tuple[np.ndarray, np.ndarray],
    validation: tuple[np.ndarray, np.ndarray],
    *,
    epochs: int = 15,
    seed: int = 0,
    batch_size: int = 64,
    learning_rate: float = 1e-3,
    config: ObstacleConfig | None = None,
    progress: bool = True,
) -> tuple[ObstacleClassifier, dict]:
    """Trains the classifier (cross-entropy, Adam, mirrored copies as augmentation: a crash ahead stays one)
    and keeps the epoch with the best mean per-class validation accuracy -> (net in eval mode, metrics)."""
    torch.manual_seed(seed)
    generator = torch.Generator().manual_seed(seed)
    net = ObstacleClassifier(config)
    optimiser = torch.optim.Adam(net.parameters(), lr=learning_rate)
    x = torch.from_numpy(train[0])
    y = torch.from_numpy(train[1])
    best, best_state, history = -1.0, None, []
    for epoch in tqdm(range(epochs), desc="obstacle epochs", disable=not progress):
        net.train()
        order = torch.randperm(len(x), generator=generator)
        losses = []
        for start in range(0, len(x), batch_size):
            batch = order[start : start + batch_size]
            xb = x[batch]
            flip = torch.rand(len(batch), generator=generator) < 0.5
            xb = torch.where(flip[:, None, None, None], xb.flip(-1), xb)
            loss = F.cross_entropy(net(xb), y[batch])
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            losses.append(float(loss))
        accuracy = per_class_accuracy(net, *validation)
        score = float(np.nanmean(list(accuracy.values())))
        history.append({"epoch": epoch, "train_loss": float(np.mean(losses)), **accuracy})
        if score > best:
            best, best_state = score, {k: v.clone() for k, v in net.state_dict().items()}
    net.load_state_dict(best_state)
    net.eval()
    return net, {"validation": per_class_accuracy(net, *validation), "history": history}
