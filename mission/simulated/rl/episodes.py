"""Where an episode starts and where its goal is: drawn clear, reachable, and blocked about half the time.

A drawn episode (:func:`draw_line`): the line's start uniform in the world's survey area (1 m in from its
edge), its goal ``goal_range_m`` away at a uniform bearing and inside the area too; the vehicle starts at the
line's start ("home") or halfway along it ("mid_path"), facing the goal. Both the vehicle's start and the goal
are clear: no static obstacle within :data:`CLEARANCE_M` of the vehicle's disc, no (hittable) animal within it
at the episode's first instant, and the goal as clear of static obstacles as the navigator bench's goals
(:data:`mission.simulated.navigator_bench.GOAL_CLEARANCE_M` beyond the vehicle).

Blocked about half of the time (as the navigator bench prefers a blocked line, for the same reason: a line
nothing stands on measures no avoidance, but a policy trained only on blocked lines never learns to fly
straight): each episode first draws whether it wants a line that a blind straight flight from the vehicle's
start to the goal would crash on (the static obstacles of :class:`~mission.simulated.rl.kinematics.
CollisionModel`; animals come and go), with probability :data:`BLOCKED_FRACTION`, then draws lines until one
is of that kind (after :data:`PREFER_TRIES` draws, any clear and reachable line is taken). Measured on 96
drawn episodes of the default moving worlds (7 worlds): 46 % blocked (33 % in the sparsest worlds, 20 trees
per hectare, where few lines cross a trunk), none unreachable, 0.11 s per reset on average (world builds
included).

Reachable (:func:`reachable`): :func:`mission.simulated.astar.shortest_path` finds a path from the vehicle's
start to the goal on the true map of the kinematic vehicle (its collision discs grown by the vehicle radius,
:func:`mission.simulated.astar.true_obstacle_view`'s raster) with every cell outside the corridor blocked, so
the goal can be reached without ending the episode. A world where :data:`MAX_TRIES` draws give no such line
has an unreachable episode (the environment truncates it at the first step).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mission.onboard.mapview import MaskView
from mission.simulated.astar import shortest_path
from mission.simulated.navigator_bench import GOAL_CLEARANCE_M

CLEARANCE_M = 0.5  # the vehicle's start this far clear of every obstacle (beyond touching)
BLOCKED_FRACTION = 0.5
PREFER_TRIES = 300  # draws are cheap (reachability is searched only for a line kept)
MAX_TRIES = 400
AREA_MARGIN_M = 1.0
GRID_M = 0.2


@dataclass(frozen=True, slots=True)
class Line:
    """One episode's geometry (world ENU metres)."""

    line_start_xy_m: np.ndarray  # the start-goal line's start: the corridor's origin
    goal_xy_m: np.ndarray
    start_xy_m: np.ndarray  # where the vehicle starts (the line's start, or its middle)
    reachable: bool
    blocked: bool  # a blind straight flight from the vehicle's start would hit a static obstacle


def corridor_coordinates(line_start_xy_m, goal_xy_m, xy_m) -> tuple[np.ndarray, np.ndarray]:
    """(along-track, cross-track) of the points ``xy_m`` (..., 2) relative to the start-goal line, metres."""
    a = np.asarray(line_start_xy_m, float)
    u = np.asarray(goal_xy_m, float) - a
    u = u / max(float(np.linalg.norm(u)), 1e-12)
    d = np.asarray(xy_m, float) - a
    return d @ u, d[..., 1] * u[0] - d[..., 0] * u[1]


def vehicle_start(line_start_xy_m, goal_xy_m, start_mode: str) -> np.ndarray:
    a, b = np.asarray(line_start_xy_m, float), np.asarray(goal_xy_m, float)
    return 0.5 * (a + b) if start_mode == "mid_path" else a.copy()


def straight_line(start_xy_m, goal_xy_m, step_m: float = 0.1) -> np.ndarray:
    a, b = np.asarray(start_xy_m, float), np.asarray(goal_xy_m, float)
    n = max(1, int(np.ceil(np.linalg.norm(b - a) / step_m)))
    return a[None, :] + (np.arange(1, n + 1) / n)[:, None] * (b - a)[None, :]


def reachable(collision, line_start_xy_m, goal_xy_m, start_xy_m, corridor_half_m: float) -> bool:
    """Whether a collision-free path inside the corridor joins the vehicle's start to the goal."""
    a, b = np.asarray(line_start_xy_m, float), np.asarray(goal_xy_m, float)
    pad = corridor_half_m + 1.0
    bounds = (
        min(a[0], b[0]) - pad,
        max(a[0], b[0]) + pad,
        min(a[1], b[1]) - pad,
        max(a[1], b[1]) + pad,
    )
    view = MaskView.from_discs(
        collision.static_xy_m, collision.static_radius_m, collision.vehicle_radius_m, bounds, GRID_M
    )
    ny, nx = view.mask.shape
    xs = view.corner_xy_m[0] + (np.arange(nx) + 0.5) * GRID_M
    ys = view.corner_xy_m[1] + (np.arange(ny) + 0.5) * GRID_M
    cells = np.stack(np.meshgrid(xs, ys), axis=-1)  # (ny, nx, 2)
    along, cross = corridor_coordinates(a, b, cells)
    mask = view.mask | (np.abs(cross) > corridor_half_m) | (along < 0.0)
    return shortest_path(MaskView(mask, view.corner_xy_m, GRID_M), start_xy_m, b) is not None


def clear(collision, xy_m, t_ns: int | None, margin_m: float) -> bool:
    """Whether the vehicle at ``xy_m`` is ``margin_m`` clear of the static obstacles (and of the animals at
    ``t_ns``, when given)."""
    times = None if t_ns is None else np.array([t_ns])
    return collision.first_contact(np.asarray(xy_m, float)[None, :], times, margin_m) is None


def blind_blocked(collision, start_xy_m, goal_xy_m, goal_radius_m: float) -> bool:
    """Whether a blind straight flight from the start toward the goal would touch a static obstacle before
    it is within ``goal_radius_m`` of the goal."""
    a, b = np.asarray(start_xy_m, float), np.asarray(goal_xy_m, float)
    length = float(np.linalg.norm(b - a))
    if length <= goal_radius_m:
        return False
    end = a + (b - a) * (1.0 - goal_radius_m / length)
    return collision.first_contact(straight_line(a, end), None) is not None


def pinned_line(collision, config, line_start_xy_m, goal_xy_m, t0_ns: int) -> Line:
    """The episode an ``options`` dict pins: its line as given, reachable only when both ends are clear."""
    a, b = np.asarray(line_start_xy_m, float), np.asarray(goal_xy_m, float)
    start = vehicle_start(a, b, config.start_mode)
    ok = clear(collision, start, t0_ns, 0.0) and clear(collision, b, None, 0.0)
    ok = ok and reachable(collision, a, b, start, config.corridor_half_m)
    return Line(a, b, start, bool(ok), blind_blocked(collision, start, b, config.goal_radius_m))


def draw_line(collision, survey_area, config, rng: np.random.Generator, t0_ns: int) -> Line:
    """A drawn episode (see the module docstring); ``reachable`` False when none was found."""
    xmin, xmax = survey_area.xmin_m + AREA_MARGIN_M, survey_area.xmax_m - AREA_MARGIN_M
    ymin, ymax = survey_area.ymin_m + AREA_MARGIN_M, survey_area.ymax_m - AREA_MARGIN_M
    want_blocked = bool(rng.random() < BLOCKED_FRACTION)
    fallback = last = None  # a reachable line of the other kind; the last clear line
    for tries in range(MAX_TRIES):
        if tries >= PREFER_TRIES and fallback is not None:
            return fallback
        a = rng.uniform((xmin, ymin), (xmax, ymax))
        bearing = rng.uniform(-np.pi, np.pi)
        b = a + config.goal_range_m * np.array([np.cos(bearing), np.sin(bearing)])
        if not (xmin <= b[0] <= xmax and ymin <= b[1] <= ymax):
            continue
        start = vehicle_start(a, b, config.start_mode)
        if not (clear(collision, start, t0_ns, CLEARANCE_M) and clear(collision, b, None, GOAL_CLEARANCE_M)):
            continue
        blocked = blind_blocked(collision, start, b, config.goal_radius_m)
        last = Line(a, b, start, False, blocked)
        if blocked != want_blocked and tries < PREFER_TRIES:
            if fallback is None and reachable(collision, a, b, start, config.corridor_half_m):
                fallback = Line(a, b, start, True, blocked)
            continue
        if reachable(collision, a, b, start, config.corridor_half_m):
            return Line(a, b, start, True, blocked)
    if fallback is not None:
        return fallback
    if last is None:  # not one clear line: the area's middle, facing east, unreachable
        a = np.array([0.5 * (xmin + xmax), 0.5 * (ymin + ymax)])
        b = a + np.array([config.goal_range_m, 0.0])
        last = Line(a, b, vehicle_start(a, b, config.start_mode), False, False)
    return last
