"""The navigators the runner can fly, behind one protocol: the map planners, the straight line, and the
learned policies of the seed papers.

:class:`Navigator` is what :class:`mission.onboard.runner.MissionRunner` calls each cycle: ``set_goal`` when
the state machine gives a new goal, ``observe`` with each usable stereo frame and the body pose in the
odometry frame (before ``step``; the map planners ignore it), ``step`` for the :class:`PlanStep` (a unit
direction in the odometry frame, a speed limit, a status), ``descent_m`` (how far below the flight height to
fly) and ``uses_map`` (False: the navigator reads no obstacle map).

:data:`NAVIGATOR_NAMES` is the registry's order (stable: the navigator bench's output names them):
``tangent_bug`` and ``bug2`` (:mod:`mission.onboard.tangent_bug`, :mod:`mission.onboard.bug2`: on the
estimated map), ``straight`` (:class:`StraightNavigator`, blind, a baseline) and the learned ones,
:data:`LEARNED_NAVIGATORS` (:mod:`mission.onboard.learned`): the supervised papers' avoid-only policies,
:data:`AVOID_ONLY_NAVIGATORS` (``dtc_two_stream``, ``dronet``, ``lrf_cnn``, each flying its checkpoint through
:class:`~mission.onboard.learned.navigator.LearnedNavigator`; a new one is one line in
:data:`mission.onboard.learned.checkpoints.POLICY_NETWORKS` and one in
:data:`mission.onboard.learned.policies.FRAME_POLICIES`), and the reinforcement-learning seed's goal-directed
``dqn_contrastive`` (:class:`~mission.onboard.learned.dqn_navigator.DQNNavigator`: depth from the stereo pair,
so it needs the rig).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np
import torch

from mapping.calibration import StereoRig
from mapping.messages import StereoFrame
from mission.onboard.bug2 import Bug2
from mission.onboard.learned.checkpoints import load_policy
from mission.onboard.learned.dqn_navigator import DepthDQNPolicy, DQNNavigator
from mission.onboard.learned.navigator import LearnedNavigator
from mission.onboard.learned.policies import FRAME_POLICIES
from mission.onboard.learned.preprocess import FRAME_HW
from mission.onboard.mapview import MapView
from mission.onboard.planning import Mode, PlanStatus, PlanStep, TangentBugConfig
from mission.onboard.tangent_bug import TangentBug


@runtime_checkable
class Navigator(Protocol):
    """One goal at a time, in the odometry frame (x, y metres)."""

    uses_map: bool

    @property
    def descent_m(self) -> float:
        """How far below the flight height to fly for the current goal (m)."""
        ...

    def set_goal(self, goal_xy_m, xy_m=None) -> None:
        """A new goal (and the position it is set from, for the path budget)."""
        ...

    def observe(self, frame: StereoFrame, T_odom_body: np.ndarray) -> None:
        """One usable stereo frame with the body pose in the odometry frame (4x4) at its time."""
        ...

    def step(self, xy_m) -> PlanStep:
        """One planning cycle from the vehicle's position."""
        ...


class StraightNavigator:
    """The straight line to the goal at the mission speed, blind (no map, no camera): the baseline every
    avoiding navigator must beat. Brakes into the goal as the map planners do; REACHED within
    ``goal_tolerance_m``."""

    uses_map = False
    descent_m = 0.0

    def __init__(self, config: TangentBugConfig | None = None) -> None:
        self.config = config or TangentBugConfig()
        self.goal_xy: np.ndarray | None = None

    def set_goal(self, goal_xy_m, xy_m=None) -> None:
        self.goal_xy = np.asarray(goal_xy_m, dtype=float)[:2].copy()

    def observe(self, frame: StereoFrame, T_odom_body: np.ndarray) -> None:
        """Blind: frames are not used."""

    def step(self, xy_m) -> PlanStep:
        if self.goal_xy is None:
            raise RuntimeError("set_goal first")
        x = np.asarray(xy_m, dtype=float)[:2]
        if not np.all(np.isfinite(x)):
            return PlanStep(np.zeros(2), 0.0, PlanStatus.ACTIVE, Mode.MOTION_TO_GOAL, "no position")
        offset = self.goal_xy - x
        d = float(np.linalg.norm(offset))
        c = self.config
        if d <= c.goal_tolerance_m:
            return PlanStep(np.zeros(2), 0.0, PlanStatus.REACHED, Mode.MOTION_TO_GOAL)
        speed = min(
            c.max_speed_mps,
            np.sqrt(c.arrival_speed_mps**2 + 2 * c.brake_accel_mps2 * (d - c.goal_tolerance_m)),
        )
        return PlanStep(offset / d, float(speed), PlanStatus.ACTIVE, Mode.MOTION_TO_GOAL)


def _learned(name: str) -> Callable[..., Navigator]:
    def build(
        view, planner_config, *, weights=None, goal_term=True, frame_hw=FRAME_HW, torch_threads=1, rig=None
    ):
        network, _data = load_policy(name, weights, frame_hw)
        if torch_threads is not None:
            torch.set_num_threads(torch_threads)
        if name == DQNNavigator.policy_name:
            if rig is None:
                raise ValueError(f"the {name} navigator needs the stereo rig (its depth comes from the pair)")
            policy = DepthDQNPolicy(network, rig, planner_config.max_speed_mps)
            return DQNNavigator(policy, planner_config, goal_term=goal_term)
        policy = FRAME_POLICIES[name](network, planner_config.max_speed_mps)
        return LearnedNavigator(policy, planner_config, goal_term=goal_term)

    return build


AVOID_ONLY_NAVIGATORS: tuple[str, ...] = tuple(FRAME_POLICIES)  # the supervised papers' policies only avoid
LEARNED_NAVIGATORS: tuple[str, ...] = (*AVOID_ONLY_NAVIGATORS, DQNNavigator.policy_name)

_BUILDERS: dict[str, Callable[..., Navigator]] = {
    "tangent_bug": lambda view, planner_config, **_: TangentBug(view, planner_config),
    "bug2": lambda view, planner_config, **_: Bug2(view, planner_config),
    "straight": lambda view, planner_config, **_: StraightNavigator(planner_config),
    **{name: _learned(name) for name in LEARNED_NAVIGATORS},
}

NAVIGATOR_NAMES: tuple[str, ...] = tuple(_BUILDERS)


def make_navigator(
    kind: str,
    view: MapView,
    planner_config: TangentBugConfig,
    *,
    weights: str | Path | None = None,
    goal_term: bool = True,
    frame_hw: Sequence[int] = FRAME_HW,
    torch_threads: int | None = 1,
    rig: StereoRig | None = None,
) -> Navigator:
    """The navigator ``kind`` (one of :data:`NAVIGATOR_NAMES`).

    Args:
        view: the map view the map planners scan (the learned and straight navigators ignore it).
        planner_config: speeds, tolerance and path budget (``max_speed_mps``: the mission speed).
        weights: a learned navigator's checkpoint; None: the shipped ``mission/onboard/weights/NAME.pt``.
        goal_term: a learned navigator's goal term (False: the policy as published, avoid only).
        frame_hw: the camera frame (rows, columns) a learned policy will see; its checkpoint must match.
        torch_threads: for a learned navigator, torch's (process-wide) intra-op thread count; None leaves it.
            One thread, as the sightings pipeline does: in the flying process a second torch thread competes
            with the renderer and the estimator, and on the loaded 2-core machine a decision took 20-30 times
            longer with two threads (DroNet: ~270 ms instead of ~10 ms).
        rig: the stereo rig's calibration, for the navigator that reads depth from the pair (the DQN).

    Raises:
        ValueError: an unknown kind (the message names the known ones), or no ``rig`` for a depth navigator.
        PolicyCheckpointError: a learned navigator's checkpoint is missing, another policy's or for another
            frame size (before take-off; the message says the training command).
    """
    if kind not in _BUILDERS:
        raise ValueError(f"planner_kind must be one of {', '.join(NAVIGATOR_NAMES)}; got {kind!r}")
    return _BUILDERS[kind](
        view,
        planner_config,
        weights=weights,
        goal_term=goal_term,
        frame_hw=frame_hw,
        torch_threads=torch_threads,
        rig=rig,
    )
