"""The mission state machine: take-off -> transit -> survey lines -> return home -> land, with failsafes.

Phases (:class:`Phase`) and what the navigator is asked to do in each (:class:`Command`):

* ``TAKEOFF``: climb over home to the survey altitude;
* ``TRANSIT``: fly to the first survey waypoint; ``SURVEY``: the remaining waypoints in order; a waypoint the
  planner reports unreachable is recorded as skipped and the next one follows;
* ``RETURN``: fly home; ``LAND``: descend until the vehicle reports it is down; then ``DONE``.

Failsafes, checked every update while airborne: the time budget (``max_duration_s`` since take-off), the
battery budget (``battery_budget_s`` less the reserve), the estimator ``LOST`` for ``estimator_lost_s``, the
vehicle link silent for ``link_lost_s`` (the heartbeat failsafe), the camera out for ``estimator_lost_s``,
and, in transit or survey, terrain beyond the altitude limits (``MissionInputs.terrain_ok`` False: the
terrain follower cannot hold the flight height there; always a return over the way flown). Each makes the
vehicle ``HOVER`` for ``hover_s``, then ``RETURN`` or ``LAND`` as configured; with the estimator lost
(nothing to navigate on) or the whole battery spent it always lands, and a return is never begun while the
camera is out (it lands instead: the planner would fly blind). The first failsafe's reason
is kept in :attr:`MissionStateMachine.failsafe_reason`.

The camera out (``MissionInputs.camera_ok`` False: the estimator refuses the frames as blank or frozen, so
nothing new is mapped and the obstacles ahead are unseen) during ``TRANSIT``, ``SURVEY`` or ``RETURN``
makes the vehicle ``HOLD`` where it is at once; when the frames are usable again within
``estimator_lost_s`` the interrupted phase goes on, else the camera failsafe above is taken (during a
failsafe's return: land).
"""

from __future__ import annotations

import enum
import logging
from dataclasses import dataclass, field, replace

import numpy as np

from mapping.messages import NavStatus
from mission.onboard.mission_config import FailsafeConfig

logger = logging.getLogger(__name__)


class Phase(enum.Enum):
    IDLE = "idle"
    TAKEOFF = "takeoff"
    TRANSIT = "transit"
    SURVEY = "survey"
    HOVER = "hover"
    HOLD = "hold"  # the camera is out: stop and wait for it (see the module docstring)
    RETURN = "return"
    LAND = "land"
    DONE = "done"


class Action(enum.Enum):
    """What the navigator does this cycle."""

    IDLE = "idle"
    CLIMB = "climb"  # hold x, y; go to the altitude
    NAVIGATE = "navigate"  # tangent bug to goal_xy at the altitude
    HOVER = "hover"  # stop and hold
    LAND = "land"  # descend where it is


@dataclass(slots=True)
class Command:
    phase: Phase
    action: Action
    goal_xy: np.ndarray | None = None
    waypoint_index: int | None = None


@dataclass(slots=True)
class MissionInputs:
    """What the state machine sees each cycle (all estimated, never ground truth).

    Attributes:
        t_s: mission time, seconds.
        position_xy_m: estimated position, ENU.
        height_agl_m: estimated height above the ground.
        nav_status: the estimator's status.
        link_ok: the vehicle link is alive.
        goal_status: the planner's status for the current goal ("active", "reached", "unreachable").
        landed: the vehicle reports it is on the ground.
        camera_ok: the camera's frames are usable (False: refused as blank or frozen).
        terrain_ok: the ground ahead lies within the altitude limits (False: the terrain follower has read
            it beyond them; see :class:`mission.onboard.runner.RunnerConfig`).
    """

    t_s: float
    position_xy_m: np.ndarray
    height_agl_m: float
    nav_status: NavStatus
    link_ok: bool = True
    goal_status: str = "active"
    landed: bool = False
    camera_ok: bool = True
    terrain_ok: bool = True


@dataclass(slots=True)
class WaypointResult:
    index: int
    xy_m: tuple[float, float]
    status: str  # "pending", "reached", "unreachable"
    t_s: float | None = None


@dataclass
class MissionStateMachine:
    """Args: waypoints (N, 2) ENU; home_xy_m; altitude_agl_m; failsafe limits; ``takeoff_tolerance_m``;
    ``end``: after the last waypoint, "return" (home, then land) or "land" (where it is)."""

    waypoints_xy_m: np.ndarray
    home_xy_m: np.ndarray
    altitude_agl_m: float
    failsafe: FailsafeConfig = field(default_factory=FailsafeConfig)
    takeoff_tolerance_m: float = 0.3
    end: str = "return"

    def __post_init__(self) -> None:
        self.waypoints_xy_m = np.asarray(self.waypoints_xy_m, dtype=float).reshape(-1, 2)
        self.home_xy_m = np.asarray(self.home_xy_m, dtype=float)[:2]
        self.phase = Phase.IDLE
        self.index = 0
        self.results = [
            WaypointResult(k, (float(x), float(y)), "pending") for k, (x, y) in enumerate(self.waypoints_xy_m)
        ]
        self.failsafe_reason: str | None = None
        self.transitions: list[tuple[float, Phase, str]] = []
        self._takeoff_t: float | None = None
        self._lost_since: float | None = None
        self._link_lost_since: float | None = None
        self._hover_until: float | None = None
        self._after_hover: Phase = Phase.RETURN
        self._returning_for_failsafe = False
        self._camera_out_since: float | None = None
        self._held_phase: Phase | None = None

    # --------------------------------------------------------------------------------------- helpers
    def _go(self, phase: Phase, t_s: float, why: str = "") -> None:
        if phase is not self.phase:
            logger.info("mission %s -> %s at %.1f s %s", self.phase.value, phase.value, t_s, why)
            self.transitions.append((t_s, phase, why))
        self.phase = phase

    @property
    def waypoints_reached(self) -> int:
        return sum(r.status == "reached" for r in self.results)

    @property
    def waypoints_unreachable(self) -> int:
        return sum(r.status == "unreachable" for r in self.results)

    def start(self, t_s: float) -> None:
        """Arms the mission: take-off begins."""
        self._takeoff_t = t_s
        self._go(Phase.TAKEOFF, t_s)

    # -------------------------------------------------------------------------------------- failsafes
    def _check_failsafes(self, s: MissionInputs) -> None:
        c = self.failsafe
        airborne = self.phase in (Phase.TAKEOFF, Phase.TRANSIT, Phase.SURVEY, Phase.RETURN, Phase.HOLD)
        if not airborne or self._takeoff_t is None:
            return
        elapsed = s.t_s - self._takeoff_t
        self._lost_since = (
            (self._lost_since if self._lost_since is not None else s.t_s)
            if (s.nav_status is NavStatus.LOST)
            else None
        )
        self._link_lost_since = (
            (self._link_lost_since if self._link_lost_since is not None else s.t_s) if not s.link_ok else None
        )
        reason, action = None, None
        if elapsed > c.battery_budget_s:
            reason, action = "battery spent", Phase.LAND
        elif self._lost_since is not None and s.t_s - self._lost_since >= c.estimator_lost_s:
            reason, action = "estimator lost", Phase.LAND
        elif self._link_lost_since is not None and s.t_s - self._link_lost_since >= c.link_lost_s:
            reason = "vehicle link lost"
        elif not self._returning_for_failsafe and elapsed > c.battery_budget_s * (
            1 - c.battery_reserve_fraction
        ):
            reason = "battery reserve reached"
        elif not self._returning_for_failsafe and elapsed > c.max_duration_s:
            reason = "time budget exceeded"
        elif not s.terrain_ok and self.phase in (Phase.TRANSIT, Phase.SURVEY):
            reason, action = "terrain beyond the altitude limits", Phase.RETURN
        if reason is None:
            return
        # A return goes on through a soft failsafe; the link lost during a survey-complete return is one
        # (hover, then return or land), not again during a failsafe's own return.
        if (
            self.phase is Phase.RETURN
            and action is None
            and (reason != "vehicle link lost" or self._returning_for_failsafe)
        ):
            return
        self._failsafe(s.t_s, reason, action)

    def _failsafe(self, t_s: float, reason: str, action: Phase | None) -> None:
        """Hover for ``hover_s``, then ``action`` (None: the mission's return or land)."""
        c = self.failsafe
        self.failsafe_reason = self.failsafe_reason or reason
        self._after_hover = action or (Phase.RETURN if c.action == "return" else Phase.LAND)
        self._hover_until = t_s + c.hover_s
        self._held_phase = None
        self._go(Phase.HOVER, t_s, f"failsafe: {reason}")

    def _check_camera(self, s: MissionInputs) -> None:
        """Hold while the camera is out; resume when it is back; the camera failsafe after
        ``estimator_lost_s`` (see the module docstring)."""
        if self.phase in (Phase.TRANSIT, Phase.SURVEY, Phase.RETURN) and not s.camera_ok:
            self._held_phase = self.phase
            self._camera_out_since = s.t_s
            self._go(Phase.HOLD, s.t_s, "camera out: hold")
            return
        if self.phase is not Phase.HOLD:
            return
        if s.camera_ok:
            self._go(self._held_phase or Phase.RETURN, s.t_s, "camera back")
            self._held_phase = None
        elif s.t_s - (self._camera_out_since or s.t_s) >= self.failsafe.estimator_lost_s:
            during_return = self._held_phase is Phase.RETURN and self._returning_for_failsafe
            self._failsafe(s.t_s, "camera lost", Phase.LAND if during_return else None)

    # ------------------------------------------------------------------------------------------ step
    def update(self, s: MissionInputs) -> Command:
        """One cycle: returns what the navigator must do now."""
        self._check_failsafes(s)
        self._check_camera(s)
        if self.phase is Phase.IDLE:
            return Command(self.phase, Action.IDLE)
        if self.phase is Phase.HOLD:
            return Command(self.phase, Action.HOVER)
        if self.phase is Phase.HOVER:
            if s.t_s >= (self._hover_until or 0.0):
                if self._after_hover is Phase.RETURN and not s.camera_ok:
                    self._after_hover = Phase.LAND  # never a return flown blind
                self._returning_for_failsafe = self._after_hover is Phase.RETURN
                self._go(self._after_hover, s.t_s, "after failsafe hover")
                # The planner's status belongs to the goal before the hover.
                s = replace(s, goal_status="active")
            else:
                return Command(self.phase, Action.HOVER)
        if self.phase is Phase.TAKEOFF:
            if s.height_agl_m >= self.altitude_agl_m - self.takeoff_tolerance_m:
                self._go(Phase.TRANSIT if len(self.waypoints_xy_m) else Phase.RETURN, s.t_s)
                s = MissionInputs(s.t_s, s.position_xy_m, s.height_agl_m, s.nav_status, s.link_ok, "active")
            else:
                return Command(self.phase, Action.CLIMB)
        if self.phase in (Phase.TRANSIT, Phase.SURVEY):
            if s.goal_status in ("reached", "unreachable"):
                result = self.results[self.index]
                result.status, result.t_s = s.goal_status, s.t_s
                self.index += 1
                if self.index >= len(self.results) and self.end == "land":
                    self._go(Phase.LAND, s.t_s, "survey complete")
                    return Command(self.phase, Action.LAND)
                if self.index >= len(self.results):
                    self._go(Phase.RETURN, s.t_s, "survey complete")
                    return Command(self.phase, Action.NAVIGATE, self.home_xy_m.copy())
                self._go(Phase.SURVEY, s.t_s)
                s = MissionInputs(s.t_s, s.position_xy_m, s.height_agl_m, s.nav_status, s.link_ok, "active")
            return Command(self.phase, Action.NAVIGATE, self.waypoints_xy_m[self.index].copy(), self.index)
        if self.phase is Phase.RETURN:
            if s.goal_status in ("reached", "unreachable"):
                self._go(Phase.LAND, s.t_s, f"home {s.goal_status}")
            else:
                return Command(self.phase, Action.NAVIGATE, self.home_xy_m.copy())
        if self.phase is Phase.LAND:
            if s.landed:
                self._go(Phase.DONE, s.t_s)
            else:
                return Command(self.phase, Action.LAND)
        return Command(self.phase, Action.IDLE)
