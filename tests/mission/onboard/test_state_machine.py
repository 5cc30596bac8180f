"""Mission phases in order, skipped waypoints, and every failsafe: hover, then return or land."""

from __future__ import annotations

import numpy as np
import pytest

from mapping.messages import NavStatus
from mission.onboard.mission_config import FailsafeConfig
from mission.onboard.state_machine import Action, MissionInputs, MissionStateMachine, Phase

WAYPOINTS = np.array([[10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])


class FakeWorld:
    """Reaches a goal two cycles after it is set, unless the goal is listed as unreachable."""

    def __init__(self, unreachable=()):
        self.unreachable = {tuple(u) for u in unreachable}
        self.goal = None
        self.age = 0
        self.height = 0.0
        self.landed = True

    def inputs(self, t, status=NavStatus.OK, link_ok=True):
        goal_status = "active"
        if self.goal is not None and self.age >= 2:
            goal_status = "unreachable" if tuple(self.goal) in self.unreachable else "reached"
        return MissionInputs(t, np.zeros(2), self.height, status, link_ok, goal_status, self.landed)

    def apply(self, command):
        if command.action is Action.CLIMB:
            self.height += 1.0
            self.landed = False
        if command.action is Action.LAND:
            self.height = max(0.0, self.height - 1.0)
            self.landed = self.height == 0.0
        if command.action is Action.NAVIGATE:
            if self.goal is None or not np.allclose(self.goal, command.goal_xy):
                self.goal, self.age = command.goal_xy.copy(), 0
            self.age += 1


def _fly(machine, world, cycles=200, status_at=lambda t: NavStatus.OK, link_at=lambda t: True, dt=1.0):
    machine.start(0.0)
    phases = []
    for k in range(cycles):
        t = k * dt
        command = machine.update(world.inputs(t, status_at(t), link_at(t)))
        phases.append(command.phase)
        world.apply(command)
        if command.phase is Phase.DONE:
            break
    return phases


def _order(phases):
    out = []
    for p in phases:
        if not out or out[-1] is not p:
            out.append(p)
    return out


def test_nominal_mission_runs_every_phase_in_order():
    machine = MissionStateMachine(WAYPOINTS, np.zeros(2), 3.0)
    phases = _fly(machine, FakeWorld())
    assert _order(phases) == [
        Phase.TAKEOFF,
        Phase.TRANSIT,
        Phase.SURVEY,
        Phase.RETURN,
        Phase.LAND,
        Phase.DONE,
    ]
    assert machine.waypoints_reached == 3 and machine.failsafe_reason is None


def test_a_mission_that_ends_by_landing_lands_at_the_last_waypoint_without_flying_home():
    machine = MissionStateMachine(WAYPOINTS, np.zeros(2), 3.0, end="land")
    world = FakeWorld()
    phases = _fly(machine, world)
    assert _order(phases) == [Phase.TAKEOFF, Phase.TRANSIT, Phase.SURVEY, Phase.LAND, Phase.DONE]
    assert machine.waypoints_reached == 3 and np.allclose(world.goal, WAYPOINTS[-1])  # never sent home


def test_unreachable_waypoint_is_skipped_and_the_mission_continues():
    machine = MissionStateMachine(WAYPOINTS, np.zeros(2), 3.0)
    phases = _fly(machine, FakeWorld(unreachable=[(10.0, 10.0)]))
    assert phases[-1] is Phase.DONE
    assert [r.status for r in machine.results] == ["reached", "unreachable", "reached"]


@pytest.mark.parametrize(
    ("failsafe", "status_at", "link_at", "reason", "then"),
    [
        (FailsafeConfig(max_duration_s=5.0, hover_s=2.0), None, None, "time budget", Phase.RETURN),
        (
            FailsafeConfig(battery_budget_s=10.0, battery_reserve_fraction=0.5, hover_s=1.0),
            None,
            None,
            "battery",
            Phase.RETURN,
        ),
        (
            FailsafeConfig(estimator_lost_s=2.0, hover_s=1.0),
            lambda t: NavStatus.LOST if t > 4 else NavStatus.OK,
            None,
            "estimator lost",
            Phase.LAND,
        ),
        (
            FailsafeConfig(link_lost_s=2.0, hover_s=1.0, action="land"),
            None,
            lambda t: t < 4,
            "link lost",
            Phase.LAND,
        ),
        (
            FailsafeConfig(link_lost_s=2.0, hover_s=1.0, action="return"),
            None,
            lambda t: not 4 < t < 8,
            "link lost",
            Phase.RETURN,
        ),
    ],
)
def test_failsafes_hover_then_return_or_land(failsafe, status_at, link_at, reason, then):
    machine = MissionStateMachine(np.array([[50.0, 0.0]] * 30), np.zeros(2), 3.0, failsafe)
    world = FakeWorld()
    world.unreachable = set()
    phases = _fly(
        machine,
        world,
        cycles=300,
        status_at=status_at or (lambda t: NavStatus.OK),
        link_at=link_at or (lambda t: True),
    )
    assert reason in machine.failsafe_reason
    order = _order(phases)
    hover = order.index(Phase.HOVER)
    assert order[hover + 1] is then
    hover_cycles = sum(p is Phase.HOVER for p in phases)
    assert hover_cycles >= failsafe.hover_s
    assert machine.waypoints_reached < 30


def test_estimator_lost_briefly_is_tolerated():
    machine = MissionStateMachine(WAYPOINTS, np.zeros(2), 3.0, FailsafeConfig(estimator_lost_s=3.0))
    phases = _fly(machine, FakeWorld(), status_at=lambda t: NavStatus.LOST if 4 <= t < 6 else NavStatus.OK)
    assert Phase.HOVER not in phases and machine.waypoints_reached == 3


def test_terrain_beyond_the_altitude_limits_returns_even_when_the_failsafe_says_land():
    machine = MissionStateMachine(
        np.array([[50.0, 0.0]] * 30), np.zeros(2), 3.0, FailsafeConfig(action="land")
    )
    world = FakeWorld()
    machine.start(0.0)
    phases = []
    for t in range(300):
        inputs = world.inputs(float(t))
        inputs.terrain_ok = not 10 <= t < 60  # the follower read the ground beyond the band for a while
        command = machine.update(inputs)
        phases.append(command.phase)
        world.apply(command)
        if command.phase is Phase.DONE:
            break
    assert machine.failsafe_reason == "terrain beyond the altitude limits"
    order = _order(phases)
    assert order[order.index(Phase.HOVER) + 1] is Phase.RETURN  # over the way flown, not down on the slope
    assert order[-2:] == [Phase.LAND, Phase.DONE] and machine.waypoints_reached < 30
