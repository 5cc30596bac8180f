"""The reinforcement-learning seed's navigator (``dqn_contrastive``): the depth image from the stereo pair and
the goal through the DQN, each action held for the environment's step, the obstacle classifier's override.

:class:`DepthDQNPolicy` turns one stereo frame, the body pose (odometry frame) and the goal into a
:class:`~mission.onboard.learned.command.PolicyCommand`:

* every ``step_s`` (:class:`~mission.onboard.learned.depth_dqn.DQNAgentConfig`) it decides: depth from the
pair (:func:`mapping.stereo_depth.depth_from_stereo`, SGBM, as the drone measures it) and the goal
(:func:`~mission.onboard.learned.depth_dqn.goal_observation`) through the Q-network; the greedy action's turn
(:data:`~mission.onboard.learned.depth_dqn.ACTION_TURNS_RAD`) fixes a target heading in the odometry frame for
the next ``step_s``. When the obstacle classifier's P(crash) exceeds its threshold, the target is instead
``override_turn_rad`` toward the side of the image that is farther on average (the paper's 90 degree turn);

* every frame it flies toward that target heading, at the mission speed scaled by ``cos`` of what is left to
  turn (none while more than 90 degrees are left), as the environment's vehicle turns before it moves on.

:class:`DQNNavigator` is :class:`~mission.onboard.learned.navigator.LearnedNavigator` with this policy: its
goal bookkeeping (REACHED, UNREACHABLE, braking into the goal) and failsafe (a bad frame or pose, a non-finite
output: brake and hover), without the thin goal term: the goal is the DQN's own input.
"""

from __future__ import annotations

import numpy as np
import torch

from mapping.calibration import StereoRig
from mapping.disparity import DisparityConfig, StereoMatcher
from mapping.frames import wrap_angle
from mapping.messages import StereoFrame
from mapping.obstacle_map import FAST_DISPARITY
from mapping.stereo_depth import depth_from_stereo
from mission.onboard.learned.command import PolicyCommand
from mission.onboard.learned.depth_dqn import (
    ACTION_TURNS_RAD,
    CRASH,
    DQNAgent,
    depth_observation,
    farther_side_turn,
    goal_observation,
)
from mission.onboard.learned.navigator import LearnedNavigator
from mission.onboard.learned.policies import PolicyOutputError
from mission.onboard.learned.preprocess import FrameShapeError


class DepthDQNPolicy:
    """See the module docstring. ``disparity``: the matcher's settings (None: the obstacle mapper's)."""

    name = "dqn_contrastive"

    def __init__(
        self,
        network: DQNAgent,
        rig: StereoRig,
        max_speed_mps: float,
        disparity: DisparityConfig | None = None,
    ) -> None:
        self.network = network.eval()
        self.rig = rig
        self.max_speed_mps = float(max_speed_mps)
        self.matcher = StereoMatcher(disparity or FAST_DISPARITY)
        self.overrides = 0
        self.reset()

    def reset(self) -> None:
        self._target_yaw: float | None = None
        self._decide_at_ns: int | None = None
        self.decided = False

    def _depth_m(self, frame: StereoFrame) -> np.ndarray:
        left, right = np.asarray(frame.image_left), np.asarray(frame.image_right)
        want = tuple(self.network.config.frame_hw)
        if left.dtype != np.uint8 or left.shape[:2] != want:
            raise FrameShapeError(
                f"stereo frame {left.shape} {left.dtype}: the checkpoint wants uint8 {want}"
            )
        return depth_from_stereo(self.matcher, self.rig, left, right)

    def choose_turn(self, depth: np.ndarray, goal: np.ndarray) -> float:
        """The heading change (rad, left +) for one observation: depth (1, H, W) and goal (3,) as
        :func:`depth_observation` and :func:`goal_observation` give them.

        Raises:
            PolicyOutputError: a network output that is not finite.
        """
        with torch.inference_mode():
            q, crash = self.network(torch.from_numpy(depth)[None], torch.from_numpy(goal)[None])
        outputs = [q] if crash is None else [q, crash]
        if not all(torch.isfinite(o).all() for o in outputs):
            raise PolicyOutputError(f"DQN output not finite: {[o.tolist() for o in outputs]}")
        turn = ACTION_TURNS_RAD[int(torch.argmax(q[0]))]
        if (
            crash is not None
            and float(torch.softmax(crash[0], dim=0)[CRASH]) > self.network.config.obstacle.crash_threshold
        ):
            turn = farther_side_turn(depth, self.network.config.override_turn_rad)
            self.overrides += 1
        return turn

    def decide(self, frame: StereoFrame, T_odom_body: np.ndarray, goal_xy_m: np.ndarray) -> PolicyCommand:
        """One usable stereo frame, the body pose then (odometry frame, 4x4) and the goal (odometry x, y).
        ``decided`` says whether this frame went through the networks (once per ``step_s``)."""
        T = np.asarray(T_odom_body, dtype=float)
        yaw = float(np.arctan2(T[1, 0], T[0, 0]))
        config = self.network.config
        self.decided = self._decide_at_ns is None or frame.t_ns >= self._decide_at_ns
        if self.decided:
            q = config.q
            depth = depth_observation(self._depth_m(frame), q.depth_hw, q.max_range_m)
            goal = goal_observation(np.asarray(goal_xy_m, dtype=float)[:2] - T[:2, 3], yaw, q.goal_range_m)
            self._target_yaw = yaw + self.choose_turn(depth, goal)
            self._decide_at_ns = int(frame.t_ns) + round(config.step_s * 1e9)
        change = wrap_angle(self._target_yaw - yaw)
        speed = self.max_speed_mps * max(0.0, float(np.cos(change)))
        return PolicyCommand(speed, float(change), clear=False)


class DQNNavigator(LearnedNavigator):
    """:class:`LearnedNavigator` flying :class:`DepthDQNPolicy` (no thin goal term: the goal is the DQN's
    input; the goal bookkeeping stays)."""

    policy_name = DepthDQNPolicy.name

    @property
    def decided(self) -> bool:
        """Whether the last observed frame went through the networks (the others only steer)."""
        return self.policy.decided

    def observe(self, frame: StereoFrame, T_odom_body: np.ndarray) -> None:
        """As :meth:`LearnedNavigator.observe`; frames before the first goal (the take-off) are not used."""
        if self.goal_xy is None:
            self.policy.decided = False
            return
        super().observe(frame, T_odom_body)

    def _decide(self, frame: StereoFrame, T_odom_body: np.ndarray) -> PolicyCommand:
        return self.policy.decide(frame, T_odom_body, self.goal_xy)
