"""The seed paper's DQN agents on Stable-Baselines3: DQN, double DQN, dueling DQN, and the self-supervised DQN
whose backbone a contrastive stage fine-tunes between the Bellman updates.

SB3's :class:`~stable_baselines3.DQN` does the replay buffer, the exploration schedule, the target network
and the environment loop; Sylvan gives it its networks (:mod:`mission.onboard.learned.depth_dqn`: the ResNet-8
encoder on the depth image and the goal, the plain or dueling Q head) through :class:`DepthQPolicy`, and
:class:`SylvanDQN` changes two things in its update (SB3 has neither):

* ``double``: the TD target's next action is the online network's argmax, valued by the target network (van
  Hasselt et al. 2016) instead of the target network's max.
* ``contrastive``: every ``every_updates`` Bellman updates, ``steps`` contrastive updates of the encoder's
  depth trunk and projection head (its own Adam) on a replay-buffer batch: the paper's triplets, each sample
  (the anchor), its augmentation (the positive: a random shift of up to ``shift_px``, Gaussian noise of
  ``noise`` and a random erased box) and the batch's other samples (the negatives), under the InfoNCE loss at
  temperature ``tau`` (the paper's 0.1).

:func:`export_q_network` copies the trained Q network into a
:class:`~mission.onboard.learned.depth_dqn.DepthQNet` (the navigator's, with no SB3 inside).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from pydantic import BaseModel, ConfigDict, Field
from stable_baselines3 import DQN
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.dqn.policies import MultiInputPolicy, QNetwork

from mission.onboard.learned.depth_dqn import DepthEncoder, DepthQConfig, DepthQNet, QHead


class ContrastiveConfig(BaseModel):
    """The self-supervised stage (see the module docstring)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    every_updates: int = Field(4, ge=1)
    steps: int = Field(1, ge=1)
    batch_size: int = Field(64, ge=2)
    tau: float = Field(0.1, gt=0.0)
    learning_rate: float = Field(3e-4, gt=0.0)
    shift_px: int = Field(4, ge=0)
    noise: float = Field(0.02, ge=0.0)


class DepthGoalExtractor(BaseFeaturesExtractor):
    """SB3's features extractor: the observation's ``depth`` and ``goal`` through :class:`DepthEncoder`."""

    def __init__(self, observation_space, q_config: dict | None = None) -> None:
        encoder = DepthEncoder(DepthQConfig.model_validate(q_config or {}))
        super().__init__(observation_space, encoder.features_dim)
        self.encoder = encoder

    def forward(self, observations: dict[str, torch.Tensor]) -> torch.Tensor:
        return self.encoder(observations["depth"], observations["goal"])


class DepthQNetwork(QNetwork):
    """SB3's Q network with Sylvan's head (:class:`QHead`, plain or dueling) in place of its MLP."""

    def __init__(self, *args, q_config: dict | None = None, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.q_config = dict(q_config or {})
        self.q_net = QHead(self.features_dim, DepthQConfig.model_validate(self.q_config))

    def _get_constructor_parameters(self) -> dict[str, Any]:
        return {**super()._get_constructor_parameters(), "q_config": self.q_config}


class DepthQPolicy(MultiInputPolicy):
    """SB3's multi-input DQN policy on Sylvan's encoder and head (``q_config``: a :class:`DepthQConfig`
    dict)."""

    def __init__(self, *args, q_config: dict | None = None, **kwargs) -> None:
        self.q_config = dict(q_config or {})
        kwargs.update(
            features_extractor_class=DepthGoalExtractor,
            features_extractor_kwargs={"q_config": self.q_config},
            normalize_images=False,  # the depth is already in [0, 1]
        )
        super().__init__(*args, **kwargs)

    def make_q_net(self) -> DepthQNetwork:
        net_args = self._update_features_extractor(self.net_args, features_extractor=None)
        return DepthQNetwork(**net_args, q_config=self.q_config).to(self.device)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        return {**super()._get_constructor_parameters(), "q_config": self.q_config}


def augment(depth: torch.Tensor, config: ContrastiveConfig, generator: torch.Generator) -> torch.Tensor:
    """The positive view of each depth image (N, 1, H, W): shifted (edge-replicated), noised, a box erased."""
    n, _, h, w = depth.shape
    s = config.shift_px
    padded = F.pad(depth, (s, s, s, s), mode="replicate")
    dy = torch.randint(0, 2 * s + 1, (n,), generator=generator)
    dx = torch.randint(0, 2 * s + 1, (n,), generator=generator)
    out = torch.stack([padded[k, :, dy[k] : dy[k] + h, dx[k] : dx[k] + w] for k in range(n)])
    out = out + config.noise * torch.randn(out.shape, generator=generator)
    bh, bw = max(1, h // 5), max(1, w // 5)
    y0 = torch.randint(0, h - bh + 1, (n,), generator=generator)
    x0 = torch.randint(0, w - bw + 1, (n,), generator=generator)
    for k in range(n):
        out[k, :, y0[k] : y0[k] + bh, x0[k] : x0[k] + bw] = 1.0  # erased reads as "nothing seen"
    return out.clamp(0.0, 1.0)


def info_nce(anchor: torch.Tensor, positive: torch.Tensor, tau: float) -> torch.Tensor:
    """InfoNCE over a batch of unit vectors (N, D): each anchor's positive against the other samples'."""
    logits = anchor @ positive.T / tau
    return F.cross_entropy(logits, torch.arange(len(anchor)))


class SylvanDQN(DQN):
    """SB3's DQN with the ``double`` target and the ``contrastive`` stage (module docstring)."""

    def __init__(self, *args, double: bool = False, contrastive: dict | None = None, **kwargs) -> None:
        self.double = bool(double)
        self.contrastive = ContrastiveConfig.model_validate(contrastive) if contrastive is not None else None
        self.contrastive_losses: list[float] = []
        self.td_losses: list[float] = []  # the mean TD (Huber) loss of each train() call
        super().__init__(*args, **kwargs)

    def _setup_model(self) -> None:
        super()._setup_model()
        self._augment_rng = torch.Generator().manual_seed(int(self.seed or 0))
        self.contrastive_optimizer = None
        if self.contrastive is not None:
            self.contrastive_optimizer = torch.optim.Adam(
                self._encoder().parameters(), lr=self.contrastive.learning_rate
            )

    def _encoder(self) -> DepthEncoder:
        return self.q_net.features_extractor.encoder

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "contrastive_optimizer", "_augment_rng"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, tensors = super()._get_torch_save_params()
        if self.contrastive is not None:
            state_dicts = [*state_dicts, "contrastive_optimizer"]
        return state_dicts, tensors

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        losses = []
        for _ in range(gradient_steps):
            data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)
            discounts = data.discounts if data.discounts is not None else self.gamma
            with torch.no_grad():
                next_q = self.q_net_target(data.next_observations)
                if self.double:
                    best = self.q_net(data.next_observations).argmax(dim=1, keepdim=True)
                    next_q = torch.gather(next_q, 1, best)
                else:
                    next_q = next_q.max(dim=1, keepdim=True).values
                target = data.rewards + (1 - data.dones) * discounts * next_q
            current = torch.gather(self.q_net(data.observations), 1, data.actions.long())
            loss = F.smooth_l1_loss(current, target)
            losses.append(loss.item())
            self.policy.optimizer.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(self.policy.parameters(), self.max_grad_norm)
            self.policy.optimizer.step()
            self._n_updates += 1
            if self.contrastive is not None and self._n_updates % self.contrastive.every_updates == 0:
                for _ in range(self.contrastive.steps):
                    self._contrastive_step()
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        if losses:
            self.td_losses.append(float(np.mean(losses)))
            self.logger.record("train/loss", self.td_losses[-1])
        if self.contrastive_losses:
            self.logger.record("train/contrastive_loss", self.contrastive_losses[-1])

    def _contrastive_step(self) -> None:
        c = self.contrastive
        depth = self.replay_buffer.sample(c.batch_size, env=self._vec_normalize_env).observations["depth"]
        encoder = self._encoder()
        anchor = encoder.project(depth)
        positive = encoder.project(augment(depth, c, self._augment_rng))
        loss = info_nce(anchor, positive, c.tau)
        self.contrastive_optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(encoder.parameters(), self.max_grad_norm)
        self.contrastive_optimizer.step()
        self.contrastive_losses.append(float(loss.item()))


def export_q_network(model: SylvanDQN) -> DepthQNet:
    """The trained online Q network as the navigator's :class:`DepthQNet` (same weights, no SB3), in eval
    mode."""
    q_config = DepthQConfig.model_validate(model.policy.q_config)
    net = DepthQNet(q_config)
    net.encoder.load_state_dict(model.q_net.features_extractor.encoder.state_dict())
    net.head.load_state_dict(model.q_net.q_net.state_dict())
    return net.eval()
