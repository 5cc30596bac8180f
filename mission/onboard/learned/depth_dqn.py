"""The reinforcement-learning seed's networks (Samma & El-Ferik 2024, "Autonomous UAV Visual Navigation Using
an Improved Deep Reinforcement Learning"): a Q-network on the depth image and the goal, its backbone's
contrastive projection, and the crash / no-crash obstacle classifier.

Inputs (the environment's observation, :mod:`mission.simulated.rl`, and the navigator's, built the same way
by :func:`depth_observation` and :func:`goal_observation`):

* ``depth``: (N, 1, H, W) float in [0, 1]: the depth along the optical axis, ``min(z, max_range_m) /
  max_range_m`` (sky, beyond range and unknown pixels 1.0), H x W = ``config.depth_hw``.
* ``goal``: (N, 3) float: (distance to the goal / ``goal_range_m`` clipped to 1, cos and sin of the goal's
  bearing relative to the vehicle's heading).

Actions (the paper's, :data:`ACTION_TURNS_RAD`): 0 straight on, 1 turn 45 degrees left (counter-clockwise)
then on, 2 turn 45 degrees right then on.

Network (:class:`DepthQNet`): the paper's backbone is a ResNet-50 on the depth image; on the CPU budget here
it is a ResNet-8 (:class:`DepthEncoder`: DroNet's trunk, :func:`mission.onboard.learned.dronet.resnet8_trunk`,
then a global average pool), with the goal through a small dense layer beside it; the Q head is two dense
layers, or with ``dueling`` the dueling head (Wang et al. 2016: ``Q = V + A - mean(A)``).
:class:`ObstacleClassifier` is the paper's separate obstacle detection model: a second, smaller trunk on the
depth image alone, two logits (0 no crash, 1 crash ahead). :class:`DQNAgent` holds both, as the navigator
flies them (one checkpoint): when the classifier's P(crash) exceeds its ``crash_threshold``, its 90 degree
turn replaces the Q-network's action."""

from __future__ import annotations

import cv2
import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, model_validator
from torch import nn

from mission.onboard.learned.dronet import resnet8_trunk
from mission.onboard.learned.preprocess import FRAME_HW

DEPTH_HW = (60, 80)
MAX_RANGE_M = 10.0
TURN_RAD = float(np.radians(45.0))
ACTION_TURNS_RAD = (0.0, TURN_RAD, -TURN_RAD)  # heading change of each discrete action, counter-clockwise +
CRASH, NO_CRASH = 1, 0


def depth_observation(depth_m: np.ndarray, depth_hw=DEPTH_HW, max_range_m: float = MAX_RANGE_M) -> np.ndarray:
    """A depth image (metres along the optical axis; inf or NaN where unknown) -> (1, H, W) float32 in [0, 1]
    at ``depth_hw``: ``min(z, max_range_m) / max_range_m``, 1.0 where nothing was seen within range.

    An image larger than ``depth_hw`` (a stereo depth map at the matched size) is brought down block by block
    to each block's NEAREST valid depth (its rows and columns cropped to whole blocks): a thin trunk stays as
    near as it is, and a block is unknown only when none of its pixels is known; a smaller one is enlarged
    (nearest pixel). Unknown reads as far (1.0): the matcher's holes are mostly sky and far, texture-poor
    ground, and 0 would read as touching.

    Raises:
        ValueError: not a 2-D array, or a non-positive range.
    """
    depth = np.asarray(depth_m, dtype=np.float32)
    if depth.ndim != 2 or max_range_m <= 0.0:
        raise ValueError(f"depth must be 2-D metres and max_range_m > 0 (got {depth.shape}, {max_range_m})")
    rows, cols = (int(v) for v in depth_hw)
    depth = np.where(np.isfinite(depth) & (depth > 0.0), depth, np.inf)
    by, bx = depth.shape[0] // rows, depth.shape[1] // cols
    if by >= 1 and bx >= 1:
        depth = depth[: by * rows, : bx * cols].reshape(rows, by, cols, bx).min(axis=(1, 3))
    else:
        depth = cv2.resize(depth, (cols, rows), interpolation=cv2.INTER_NEAREST)
    return (np.minimum(depth, max_range_m) / max_range_m).astype(np.float32)[None]


def goal_observation(offset_xy_m, yaw_rad: float, goal_range_m: float) -> np.ndarray:
    """The goal as the networks see it: (3,) float32 = (distance / ``goal_range_m`` clipped to 1, cos and sin
    of the bearing relative to the heading ``yaw_rad``); ``offset_xy_m`` is goal minus vehicle, in the same
    (world or odometry) frame as the yaw."""
    offset = np.asarray(offset_xy_m, dtype=float)[:2]
    bearing = float(np.arctan2(offset[1], offset[0])) - float(yaw_rad)
    distance = min(float(np.linalg.norm(offset)) / float(goal_range_m), 1.0)
    return np.array([distance, np.cos(bearing), np.sin(bearing)], dtype=np.float32)


class DepthQConfig(BaseModel):
    """The Q-network's shape."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    depth_hw: tuple[int, int] = DEPTH_HW
    max_range_m: float = Field(MAX_RANGE_M, gt=0.0)
    goal_range_m: float = Field(25.0, gt=0.0)
    channels: tuple[int, int, int] = (16, 32, 64)
    goal_features: int = Field(32, ge=1)
    hidden: int = Field(128, ge=1)
    projection: int = Field(64, ge=1)
    dueling: bool = False
    actions: int = Field(len(ACTION_TURNS_RAD), ge=2)


class DepthEncoder(nn.Module):
    """ResNet-8 trunk on the depth image + a dense layer on the goal -> the features the Q head reads;
    :meth:`project` is the contrastive stage's L2-normalised projection of the depth features."""

    def __init__(self, config: DepthQConfig) -> None:
        super().__init__()
        c3 = config.channels[-1]
        self.trunk = nn.Sequential(
            resnet8_trunk(1, config.channels), nn.ReLU(), nn.AdaptiveAvgPool2d(1), nn.Flatten()
        )
        self.goal = nn.Sequential(nn.Linear(3, config.goal_features), nn.ReLU())
        self.projection_head = nn.Sequential(nn.Linear(c3, c3), nn.ReLU(), nn.Linear(c3, config.projection))
        self.features_dim = c3 + config.goal_features

    def forward(self, depth: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.trunk(depth), self.goal(goal)], dim=1)

    def project(self, depth: torch.Tensor) -> torch.Tensor:
        """(N, 1, H, W) -> (N, projection) unit vectors."""
        return nn.functional.normalize(self.projection_head(self.trunk(depth)), dim=1)


class QHead(nn.Module):
    """Features -> Q-values: two dense layers, or the dueling head (value + advantage - mean advantage)."""

    def __init__(self, features_dim: int, config: DepthQConfig) -> None:
        super().__init__()
        self.dueling = config.dueling
        self.hidden = nn.Sequential(nn.Linear(features_dim, config.hidden), nn.ReLU())
        self.advantage = nn.Linear(config.hidden, config.actions)
        self.value = nn.Linear(config.hidden, 1) if config.dueling else None

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        h = self.hidden(features)
        a = self.advantage(h)
        if self.value is None:
            return a
        return self.value(h) + a - a.mean(dim=1, keepdim=True)


class DepthQNet(nn.Module):
    """(depth, goal) -> Q-values (N, actions). ``config`` is kept for the checkpoint."""

    def __init__(self, config: DepthQConfig | None = None) -> None:
        super().__init__()
        self.config = config or DepthQConfig()
        self.encoder = DepthEncoder(self.config)
        self.head = QHead(self.encoder.features_dim, self.config)

    def forward(self, depth: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        return self.head(self.encoder(depth, goal))


class ObstacleConfig(BaseModel):
    """The obstacle classifier's shape and its decision threshold on P(crash)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    depth_hw: tuple[int, int] = DEPTH_HW
    max_range_m: float = Field(MAX_RANGE_M, gt=0.0)
    channels: tuple[int, int, int] = (8, 16, 32)
    crash_threshold: float = Field(0.5, gt=0.0, lt=1.0)


class ObstacleClassifier(nn.Module):
    """Depth (N, 1, H, W) -> logits (N, 2): [no crash, crash] flying straight on for one step."""

    def __init__(self, config: ObstacleConfig | None = None) -> None:
        super().__init__()
        self.config = config or ObstacleConfig()
        self.net = nn.Sequential(
            resnet8_trunk(1, self.config.channels),
            nn.ReLU(),
            nn.AdaptiveAvgPool2d(1),
            nn.Flatten(),
            nn.Linear(self.config.channels[-1], 2),
        )

    def forward(self, depth: torch.Tensor) -> torch.Tensor:
        return self.net(depth)

    def crash_probability(self, depth: np.ndarray) -> float:
        """P(crash ahead) for one depth observation (1, H, W) (no gradients; the net's current mode)."""
        with torch.inference_mode():
            return float(torch.softmax(self(torch.from_numpy(depth)[None])[0], dim=0)[CRASH])


def farther_side_turn(depth: np.ndarray, turn_rad: float) -> float:
    """The obstacle classifier's override: ``turn_rad`` toward the half of the depth observation (1, H, W)
    that is farther on average (left, counter-clockwise +, on a tie)."""
    half = depth.shape[-1] // 2
    return (
        float(turn_rad)
        if float(depth[..., :half].mean()) >= float(depth[..., half:].mean())
        else -float(turn_rad)
    )


class DQNAgentConfig(BaseModel):
    """The navigator's networks and decision period. ``frame_hw``: the camera frame (rows, columns) the
    checkpoint was made for (its depth is resized to the networks' ``depth_hw``; the field of view must be the
    camera's); ``step_s``: how long one action is held (the environment's step); ``override_turn_rad``: the
    obstacle classifier's turn."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    frame_hw: tuple[int, int] = FRAME_HW
    q: DepthQConfig = DepthQConfig()
    obstacle: ObstacleConfig | None = ObstacleConfig()
    step_s: float = Field(1.0, gt=0.0)
    override_turn_rad: float = Field(float(np.radians(90.0)), gt=0.0, le=np.pi)

    @model_validator(mode="after")
    def _one_input(self):
        o = self.obstacle
        if o is not None and (tuple(o.depth_hw), o.max_range_m) != (
            tuple(self.q.depth_hw),
            self.q.max_range_m,
        ):
            raise ValueError(
                f"the obstacle classifier reads {o.depth_hw} depth to {o.max_range_m} m, the Q network "
                f"{self.q.depth_hw} to {self.q.max_range_m} m: they must read the same observation"
            )
        return self


class DQNAgent(nn.Module):
    """The Q-network and (unless ``config.obstacle`` is None) the obstacle classifier, one checkpoint."""

    def __init__(self, config: DQNAgentConfig | None = None) -> None:
        super().__init__()
        self.config = config or DQNAgentConfig()
        self.q = DepthQNet(self.config.q)
        self.obstacle = ObstacleClassifier(self.config.obstacle) if self.config.obstacle is not None else None

    def forward(self, depth: torch.Tensor, goal: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """-> (Q-values (N, actions), obstacle logits (N, 2) or None)."""
        return self.q(depth, goal), (self.obstacle(depth) if self.obstacle is not None else None)
