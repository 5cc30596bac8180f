"""The navigator that flies a learned policy: one decision per stereo frame, a thin goal term, a failsafe.

:class:`LearnedNavigator` satisfies :class:`mission.onboard.navigators.Navigator`. It needs no map
(``uses_map`` is False). Each usable stereo frame goes to :meth:`LearnedNavigator.observe`: the left image,
in grey, through the policy (:mod:`mission.onboard.learned.policies`: network + control law) gives a
:class:`~mission.onboard.learned.command.PolicyCommand` (speed, heading change relative to the body heading
at that frame, and whether the way is clear); the CPU time of that decision is kept in ``decision_ms``.
:meth:`LearnedNavigator.step` returns the latest decision as a :class:`~mission.onboard.planning.PlanStep`:
the direction ``yaw + heading change`` (odometry frame: the yaw is the frame's ``T_odom_body`` heading) at
the decision's speed.

Goal term (``goal_term=True``; the papers' policies only avoid). When the policy says the way is clear, the
commanded heading change is blended with the bearing to the goal:
``change = (1 - w) * policy_change + w * clip(goal_bearing_change, -g, +g)`` with ``w`` = ``goal_weight``
and ``g`` = ``max_goal_turn_rad`` (the goal never pulls the view more than that away from where it looks in
one decision); when it is not clear, the policy's own command is flown unchanged. The speed brakes into the
goal as the map planners do (``sqrt(v_arrival^2 + 2 a (d - tolerance))``, :func:`planning.speed_limit`'s
goal part), the goal is REACHED within ``goal_tolerance_m``, and UNREACHABLE once the path flown exceeds the
map planners' budget (``max_path_factor`` x straight line + ``max_path_slack_m``) or the vehicle has not come
``progress_m`` closer for ``stall_cycles`` steps. With ``goal_term=False`` the policy flies exactly as
published: its heading change and speed, no waypoint bearing, never REACHED (the flight ends by the mission's
deadline or a collision: the papers' "distance flown before a collision").

Failsafe (brake and hover: a PlanStep of zero speed, the reason in ``reason``, logged rate-limited): a frame
that is not a grey/RGB uint8 image of the trained size, a policy output that is NaN or infinite, a pose that
is not finite, no decision yet, or none for ``stale_cycles`` steps. The next good decision ends it.
"""

from __future__ import annotations

import logging
import time

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from mapping.features import to_grey
from mapping.frames import wrap_angle
from mapping.messages import StereoFrame
from mission.onboard.learned.command import PolicyCommand
from mission.onboard.learned.policies import FramePolicy
from mission.onboard.planning import Mode, PlanStatus, PlanStep, TangentBugConfig, unit_heading

logger = logging.getLogger(__name__)

FAILSAFE_LOG_EVERY = 50  # failsafe decisions: the first and every 50th are logged


class LearnedNavigatorConfig(BaseModel):
    """The goal term and failsafe settings (see the module docstring)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    goal_weight: float = Field(0.5, ge=0.0, le=1.0)
    max_goal_turn_rad: float = Field(np.radians(45.0), gt=0.0, le=np.pi)
    stale_cycles: int = Field(5, ge=1)
    stall_cycles: int = Field(600, ge=1)
    progress_m: float = Field(1.0, gt=0.0)


class LearnedNavigator:
    """Flies a :class:`FramePolicy` toward one goal at a time (:meth:`set_goal`, then per cycle
    :meth:`observe` for each usable frame and :meth:`step`). Positions are odometry-frame x, y (m)."""

    uses_map = False
    descent_m = 0.0  # no map: no goal is known to be blocked at the flight height

    def __init__(
        self,
        policy: FramePolicy,
        planner_config: TangentBugConfig | None = None,
        *,
        goal_term: bool = True,
        config: LearnedNavigatorConfig | None = None,
    ) -> None:
        self.policy = policy
        self.planner_config = planner_config or TangentBugConfig()
        self.goal_term = goal_term
        self.config = config or LearnedNavigatorConfig()
        self.name = policy.name
        self.goal_xy: np.ndarray | None = None
        self.decision_ms: list[float] = []
        self.failsafes = 0
        self.reason = ""
        self._decision: PolicyCommand | None = None
        self._decision_yaw = 0.0
        self._age = 0
        self._reset_goal_state()

    def _reset_goal_state(self) -> None:
        self.status = PlanStatus.ACTIVE
        self._path_m = 0.0
        self._last_xy: np.ndarray | None = None
        self._budget_m = np.inf
        self._best_m = np.inf
        self._since_best = 0

    def set_goal(self, goal_xy_m, xy_m=None) -> None:
        """A new goal (odometry x, y, m). The policy's state (previous frame, filters) carries on."""
        self.goal_xy = np.asarray(goal_xy_m, dtype=float)[:2].copy()
        self._reset_goal_state()
        if xy_m is not None:
            straight = float(np.linalg.norm(self.goal_xy - np.asarray(xy_m, dtype=float)[:2]))
            c = self.planner_config
            self._budget_m = c.max_path_factor * straight + c.max_path_slack_m

    # ------------------------------------------------------------------------------------ decisions
    def observe(self, frame: StereoFrame, T_odom_body: np.ndarray) -> None:
        """One usable stereo frame and the body pose in the odometry frame at its time -> a new decision."""
        start = time.perf_counter()
        T = np.asarray(T_odom_body, dtype=float)
        try:
            if T.shape != (4, 4) or not np.all(np.isfinite(T)):
                raise ValueError(f"pose not a finite 4x4 transform (shape {T.shape})")
            command = self._decide(frame, T)
        except ValueError as error:  # FrameShapeError, PolicyOutputError, to_grey's dtype check
            self._failsafe(f"failsafe: {error}")
        else:
            self._decision = command
            self._decision_yaw = float(np.arctan2(T[1, 0], T[0, 0]))
            self.reason = ""
        self._age = 0
        self.decision_ms.append(1000.0 * (time.perf_counter() - start))

    def _decide(self, frame: StereoFrame, T_odom_body: np.ndarray) -> PolicyCommand:
        """The policy's command for one frame: its left image, in grey."""
        return self.policy.decide(to_grey(np.asarray(frame.image_left)), frame.t_ns)

    def _failsafe(self, reason: str) -> None:
        self._decision = None
        self.reason = reason
        self.failsafes += 1
        if self.failsafes == 1 or self.failsafes % FAILSAFE_LOG_EVERY == 0:
            logger.warning("%s navigator: brake and hover (%d so far): %s", self.name, self.failsafes, reason)

    def _hover(self, reason: str) -> PlanStep:
        return PlanStep(np.zeros(2), 0.0, self.status, Mode.MOTION_TO_GOAL, reason)

    # ----------------------------------------------------------------------------------------- step
    def step(self, xy_m) -> PlanStep:
        """The latest decision as a plan step (direction in the odometry frame, speed m/s, status)."""
        if self.goal_xy is None:
            raise RuntimeError("set_goal first")
        x = np.asarray(xy_m, dtype=float)[:2]
        if self.status is not PlanStatus.ACTIVE:
            return PlanStep(np.zeros(2), 0.0, self.status, Mode.MOTION_TO_GOAL, self.reason)
        if not np.all(np.isfinite(x)):
            return self._hover("no position")
        self._age += 1
        d_goal = float(np.linalg.norm(self.goal_xy - x))
        if self.goal_term:
            done = self._goal_progress(x, d_goal)
            if done is not None:
                return done
        if self.reason:
            return self._hover(self.reason)
        if self._decision is None:
            return self._hover("waiting for the first policy decision")
        if self._age > self.config.stale_cycles:
            return self._hover(f"no policy decision for {self._age} cycles")
        decision = self._decision
        change = decision.yaw_change_rad
        c = self.planner_config
        speed = min(decision.speed_mps, c.max_speed_mps)
        if self.goal_term:
            if decision.clear:
                offset = self.goal_xy - x
                to_goal = wrap_angle(float(np.arctan2(offset[1], offset[0])) - self._decision_yaw)
                pull = float(np.clip(to_goal, -self.config.max_goal_turn_rad, self.config.max_goal_turn_rad))
                w = self.config.goal_weight
                change = (1.0 - w) * change + w * pull
            brake = np.sqrt(
                c.arrival_speed_mps**2 + 2.0 * c.brake_accel_mps2 * max(0.0, d_goal - c.goal_tolerance_m)
            )
            speed = min(speed, float(brake))
        return PlanStep(
            unit_heading(self._decision_yaw + change), max(0.0, speed), self.status, Mode.MOTION_TO_GOAL
        )

    def _goal_progress(self, x: np.ndarray, d_goal: float) -> PlanStep | None:
        """REACHED / UNREACHABLE bookkeeping of the goal term; None while the goal is still active."""
        c = self.planner_config
        if self._last_xy is not None:
            self._path_m += float(np.linalg.norm(x - self._last_xy))
        self._last_xy = x.copy()
        if np.isinf(self._budget_m):
            self._budget_m = c.max_path_factor * d_goal + c.max_path_slack_m
        if d_goal <= c.goal_tolerance_m:
            self.status, self.reason = PlanStatus.REACHED, ""
            return PlanStep(np.zeros(2), 0.0, self.status, Mode.MOTION_TO_GOAL)
        if d_goal < self._best_m - self.config.progress_m or np.isinf(self._best_m):
            self._best_m, self._since_best = d_goal, 0
        else:
            self._since_best += 1
        if self._path_m > self._budget_m:
            return self._give_up(f"path budget spent ({self._path_m:.0f} m)")
        if self._since_best > self.config.stall_cycles:
            return self._give_up(f"no progress toward the goal for {self._since_best} cycles")
        return None

    def _give_up(self, reason: str) -> PlanStep:
        self.status, self.reason = PlanStatus.UNREACHABLE, reason
        logger.info("%s navigator: goal unreachable: %s", self.name, reason)
        return PlanStep(np.zeros(2), 0.0, self.status, Mode.MOTION_TO_GOAL, reason)
