"""Synthetic obstacle rasters and a point-mass flight loop for the planner tests."""

from __future__ import annotations

import numpy as np

from mission.onboard.mapview import MaskView

RES = 0.1


def empty(bounds=(-20.0, 20.0, -20.0, 20.0)) -> MaskView:
    xmin, xmax, ymin, ymax = bounds
    shape = (int(round((ymax - ymin) / RES)), int(round((xmax - xmin) / RES)))
    return MaskView(np.zeros(shape, bool), (xmin, ymin), RES)


def add_box(view: MaskView, xmin, xmax, ymin, ymax) -> MaskView:
    c = view.corner_xy_m
    i0, i1 = int((xmin - c[0]) / RES), int(np.ceil((xmax - c[0]) / RES))
    j0, j1 = int((ymin - c[1]) / RES), int(np.ceil((ymax - c[1]) / RES))
    view.mask[j0:j1, i0:i1] = True
    return view


def u_trap() -> MaskView:
    """A U open towards the start (-x): the goal lies behind its bottom."""
    view = empty()
    add_box(view, 4.0, 4.6, -4.0, 4.0)  # bottom of the U, across the straight line
    add_box(view, -1.0, 4.6, 3.4, 4.0)  # arms towards the start
    add_box(view, -1.0, 4.6, -4.0, -3.4)
    return view


def enclosed_goal() -> MaskView:
    """A closed square ring around the goal at (8, 0)."""
    view = empty()
    add_box(view, 5.0, 11.0, -3.0, -2.4)
    add_box(view, 5.0, 11.0, 2.4, 3.0)
    add_box(view, 5.0, 5.6, -3.0, 3.0)
    add_box(view, 10.4, 11.0, -3.0, 3.0)
    return view


def fly(planner, start, goal, dt=0.1, max_steps=4000, observe=None, min_speed_mps=0.05):
    """Moves a point along the planner's direction at its speed; returns (final PlanStep, path (N, 2)).

    ``observe(x)``, when given, runs before every planner step (the map being updated from ``x``). The
    point moves at least ``min_speed_mps`` (0: exactly the planner's speed, which may stall it).
    """
    x = np.asarray(start, dtype=float)
    planner.set_goal(goal, x)
    path = [x.copy()]
    for _ in range(max_steps):
        if observe is not None:
            observe(x)
        step = planner.step(x)
        if step.status.value != "active":
            return step, np.array(path)
        x = x + step.direction_xy * max(step.speed_mps, min_speed_mps) * dt
        path.append(x.copy())
    return step, np.array(path)


def path_length(path) -> float:
    return float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1)))


def min_clearance_blocked(view: MaskView, path) -> bool:
    return any(view.blocked(px, py) for px, py in path)
