"""What the local planners share: their config, their output and the helpers both use.

:class:`TangentBug` (:mod:`mission.onboard.tangent_bug`) and :class:`Bug2` (:mod:`mission.onboard.bug2`)
take the same :class:`TangentBugConfig` and a :class:`~mission.onboard.mapview.MapView` whose obstacles are
already inflated, and each planning cycle returns a :class:`PlanStep`: a unit direction in world ENU, a
speed limit (m/s), a :class:`PlanStatus` and the :class:`Mode` the planner is in. The helpers here are the
parts of that behaviour both planners use: :func:`speed_limit` (braking before obstacles and into the
goal; :func:`seen_speed_limit`, which the runner applies on the estimated map, brakes before space the map
has not resolved yet), :func:`escape` (out of an inflation that grew round the vehicle),
:func:`follow_heading` (boundary following on a ray scan) and :class:`BlockedGoal` (the "goal lies inside an
obstacle" decision). Positions and directions are world ENU metres, headings radians counter-clockwise from
east.
"""

from __future__ import annotations

import enum
import logging
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from mission.onboard.mapview import MapView

logger = logging.getLogger(__name__)


class TangentBugConfig(BaseModel):
    """Planner settings (metres, radians), shared by :class:`TangentBug` and :class:`Bug2`."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    sensing_range_m: float = Field(7.0, gt=0.5)
    rays: int = Field(90, ge=16, le=720)
    goal_tolerance_m: float = Field(0.6, gt=0.0)
    jump_m: float = Field(0.8, gt=0.0, description="range jump between rays that makes a discontinuity")
    heuristic_hysteresis_m: float = Field(0.3, ge=0.0)
    follow_distance_m: float = Field(0.4, gt=0.0, description="gap kept to the inflated boundary")
    loop_radius_m: float = Field(1.0, gt=0.0)
    blocked_goal_cycles: int = Field(20, ge=1)
    blocked_goal_edge_m: float = Field(
        1.5, ge=0.0, description="how far beyond the blocked goal's depth the vehicle may be when it gives up"
    )
    max_descent_m: float = Field(
        0.5, ge=0.0, description="how far below the flight height a goal blocked there is tried"
    )
    max_path_factor: float = Field(6.0, gt=1.0)
    max_path_slack_m: float = Field(60.0, ge=0.0)
    max_speed_mps: float = Field(2.0, gt=0.0)
    # ArduCopter's WPNAV_ACCEL default (2.5 m/s²), which the follower accelerates at too.
    brake_accel_mps2: float = Field(2.5, gt=0.0, description="deceleration the stopping distance assumes")
    reaction_s: float = Field(
        0.6,
        ge=0.0,
        description="flown at full speed before the braking starts: one 0.1 s planning cycle and the "
        "vehicle's 0.5 s velocity-loop lag (sim.controller)",
    )
    arrival_speed_mps: float = Field(
        0.5, gt=0.0, description="speed at the goal tolerance: the turn onto the next leg starts slow"
    )


class Mode(enum.Enum):
    MOTION_TO_GOAL = "motion_to_goal"
    BOUNDARY_FOLLOWING = "boundary_following"


class PlanStatus(enum.Enum):
    ACTIVE = "active"
    REACHED = "reached"
    UNREACHABLE = "unreachable"


@dataclass(slots=True)
class PlanStep:
    """One planner output.

    Attributes:
        direction_xy: unit vector (world ENU) to fly along; zeros when done.
        speed_mps: the most speed the way ahead allows.
        status: active, reached or unreachable.
        mode: the planner's mode.
        reason: why unreachable ("" otherwise).
    """

    direction_xy: np.ndarray
    speed_mps: float
    status: PlanStatus
    mode: Mode
    reason: str = ""


def unit_heading(angle_rad: float) -> np.ndarray:
    return np.array([np.cos(angle_rad), np.sin(angle_rad)])


def speed_limit(
    config: TangentBugConfig, free_m: float, d_goal_m: float, goal_in_view: bool = False
) -> float:
    """The most speed (m/s) that can still stop 0.3 m before the obstacle ``free_m`` ahead and slow down to
    ``arrival_speed_mps`` at the goal tolerance, braking at ``brake_accel_mps2``.

    Stopping takes ``v * reaction_s + v² / 2a``: the vehicle flies on at ``v`` for ``reaction_s`` (the
    planning cycle and its velocity loop's lag) before it decelerates. A ray free up to the sensing range
    bounds nothing.

    Braking into each waypoint keeps the corners of a survey tight: at full speed the vehicle would overshoot
    a 90-degree corner by about v^2 / 2a (1.3 m at 2 m/s) and fly the way back. With ``goal_in_view`` (the
    ray to the goal is free up to it) the vehicle may stop at the goal itself, however close the obstacle
    beyond it: a goal visited from the edge of an inflation lies right before one.
    """
    a = config.brake_accel_mps2
    stop_m = _stop_m(free_m, d_goal_m, goal_in_view)
    # A ray free to the sensing range meets nothing the map holds: what lies beyond is unseen space, which
    # seen_speed_limit bounds on the estimated map.
    open_ray = free_m >= config.sensing_range_m - 1e-6
    obstacle = np.inf if open_ray else stopping_speed(a, config.reaction_s, stop_m)
    goal = np.sqrt(config.arrival_speed_mps**2 + 2.0 * a * max(0.0, d_goal_m - config.goal_tolerance_m))
    return float(min(config.max_speed_mps, obstacle, goal))


STOP_SHORT_M = 0.3  # kept between a stopped vehicle (its inflated disc) and what it stops before


def _stop_m(free_m: float, d_goal_m: float, goal_in_view: bool) -> float:
    """Where the vehicle must stop: ``STOP_SHORT_M`` short of ``free_m``, or at a goal in view beyond that."""
    return max(free_m - STOP_SHORT_M, d_goal_m) if goal_in_view else free_m - STOP_SHORT_M


def stopping_speed(accel_mps2: float, reaction_s: float, distance_m: float) -> float:
    """The speed v (m/s) with ``v * reaction_s + v² / (2 accel) = distance_m`` (0 for no distance)."""
    at = accel_mps2 * reaction_s
    return float(np.sqrt(at * at + 2.0 * accel_mps2 * max(0.0, distance_m)) - at)


def stopping_distance_m(config: TangentBugConfig, speed_mps: float) -> float:
    """How far (m) the vehicle flies from ``speed_mps`` to a stop: ``v * reaction_s + v² / 2a`` plus
    ``STOP_SHORT_M``."""
    v = float(speed_mps)
    return v * config.reaction_s + v * v / (2.0 * config.brake_accel_mps2) + STOP_SHORT_M


def seen_speed_limit(
    config: TangentBugConfig, view, x: np.ndarray, direction_xy: np.ndarray, d_goal_m: float
) -> tuple[float, float]:
    """The most speed (m/s) with which the vehicle's disc stops 0.3 m short of space the map has not seen
    along ``direction_xy`` (world ENU) from ``x``, and the distance it may move before its disc reaches
    that space (m; :meth:`~mission.onboard.mapview.GridView.seen_range`): a trunk beyond the obstacle
    range, the ground past a crest, the inside of a thicket or a surface stereo finds no texture on is
    unseen, and the vehicle must be able to stop before it until the map says what it is. A goal before the
    unseen space may be flown to at the goal braking. A view without ``seen_range`` (a true map) has seen
    everything.
    """
    seen_range = getattr(view, "seen_range", None)
    norm = float(np.linalg.norm(direction_xy))
    if seen_range is None or not norm > 1e-9:
        return config.max_speed_mps, np.inf
    look_m = stopping_distance_m(config, config.max_speed_mps) + 0.5
    seen_m = seen_range(float(x[0]), float(x[1]), float(np.arctan2(direction_xy[1], direction_xy[0])), look_m)
    if seen_m >= look_m:
        return config.max_speed_mps, seen_m
    stop_m = _stop_m(seen_m, d_goal_m, d_goal_m <= seen_m)
    return min(
        config.max_speed_mps, stopping_speed(config.brake_accel_mps2, config.reaction_s, stop_m)
    ), seen_m


def escape(view: MapView, x: np.ndarray, headings: np.ndarray, range_m: float, mode: Mode) -> PlanStep:
    """The step out of an inflated obstacle that grew round the vehicle (every ray blocked from the start).

    The vehicle's own cell is then inflation, not obstacle (it would have collided otherwise): it leaves by
    the shortest way to free space (the steepest descent of the distance to it), slowly; with no free space
    within ``range_m`` it holds ("boxed in").
    """
    exits = view.exit_distances(x[0], x[1], headings, range_m)
    best = int(np.argmin(exits))
    if exits[best] >= range_m:
        return PlanStep(np.zeros(2), 0.0, PlanStatus.ACTIVE, mode, "boxed in")
    return PlanStep(unit_heading(headings[best]), 0.3, PlanStatus.ACTIVE, mode, "escaping the inflation")


class BlockedGoal:
    """The "goal lies inside an obstacle" decision, on persistent evidence from close by.

    A goal that the map shows blocked counts only while the vehicle stands at the edge of the blocking
    region next to it: no farther from the goal than the goal's depth inside that region (the distance from
    the goal to the nearest free point, scanned in ``rays`` directions) plus ``blocked_goal_edge_m``. Seen
    from afar, stereo maps canopies and far trunks loosely and free-space rays clear them again as the
    vehicle comes closer, so a goal blocked from afar only makes the planner go on towards it. A goal deeper
    than the sensing range counts from anywhere within that range (nothing could be closer). The decision
    is made after ``blocked_goal_cycles`` such scans in a row.

    On a view taken at the vehicle's height (one with a set ``flight_z_m``: the underside of a canopy is
    then farther from a lower vehicle), when the scans add up the goal is first tried ``max_descent_m``
    below the flight height (:attr:`descent_m`, which the caller's altitude loop follows): the vehicle holds
    where it is while it descends (:attr:`holding`, at most ``blocked_goal_cycles`` scans, while the goal is
    still blocked), then the count starts again, and the goal is given up only down there. A waypoint under
    the edge of a canopy hanging to just above the flight level, marginal at that height, is so visited
    from under it.
    """

    def __init__(self, view: MapView, config: TangentBugConfig) -> None:
        self.view = view
        self.config = config
        self._headings = np.arange(config.rays) * (2.0 * np.pi / config.rays)
        self.reset()

    def reset(self) -> None:
        """A new goal: no count, back at the flight height."""
        self.cycles = 0
        self.descent_m = 0.0
        self._hold = 0

    @property
    def holding(self) -> bool:
        """Whether the vehicle should hold its position (it descends under the blocked goal)."""
        return self._hold > 0

    def update(self, x: np.ndarray, goal: np.ndarray, d_goal: float) -> bool:
        """One scan from the vehicle at ``x`` (ENU m); True once the goal is confirmed inside an obstacle."""
        c = self.config
        if d_goal > c.sensing_range_m or not self.view.blocked(*goal):
            self.cycles = self._hold = 0
            return False
        depth = float(np.min(self.view.exit_distances(goal[0], goal[1], self._headings, c.sensing_range_m)))
        if depth < c.sensing_range_m and d_goal > depth + c.blocked_goal_edge_m:
            self.cycles = self._hold = 0
            return False
        if self._hold > 0:
            self._hold -= 1
            return False
        self.cycles += 1
        return self.cycles >= c.blocked_goal_cycles and not self.lower()

    def lower(self) -> bool:
        """Down to ``max_descent_m`` below the flight height (the count starts again after a hold), where
        the view is taken at the vehicle's height and the goal was not tried there yet: True; else False
        (the goal is given up)."""
        c = self.config
        if getattr(self.view, "flight_z_m", None) is None or self.descent_m >= c.max_descent_m - 1e-9:
            return False
        self.descent_m = c.max_descent_m
        self.cycles, self._hold = 0, c.blocked_goal_cycles
        logger.debug("blocked goal: trying %.2f m below the flight height", self.descent_m)
        return True


def follow_heading(
    headings: np.ndarray, ranges: np.ndarray, side: float, follow_distance_m: float, lookahead_m: float
) -> tuple[float, float] | None:
    """Heading (rad) that follows the nearest boundary, and the free distance along it; None when boxed in.

    The tangent to the boundary (obstacle on the right for ``side`` +1, rays counter-clockwise), turned
    towards the obstacle when farther than ``follow_distance_m`` and away when closer; when that ray has no
    ``lookahead_m`` of room, the first ray with room sweeping towards ``side``.
    """
    n = len(ranges)
    nearest = int(np.argmin(ranges))
    step_rad = 2.0 * np.pi / n
    gap_error = follow_distance_m - float(ranges[nearest])
    heading = headings[nearest] + side * (np.pi / 2 + np.clip(1.5 * gap_error, -0.6, 0.6))
    start_index = int(np.round((heading - headings[0]) / step_rad)) % n
    for k in range(n):
        index = (start_index + int(side) * k) % n
        if ranges[index] >= lookahead_m:
            return (float(heading) if index == start_index else float(headings[index])), float(ranges[index])
    return None
