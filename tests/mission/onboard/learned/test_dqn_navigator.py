"""The reinforcement-learning seed's networks and navigator: the depth and goal inputs, the dueling head, the
action held for one environment step, the obstacle classifier's 90 degree override, and the failsafe.

The networks are real (seeded, randomly initialised); where a test needs a given action, the last layer's
weights are set by hand, which a trained network can also hold.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mapping.messages import StereoFrame
from mapping.occupancy import OccupancyConfig, OccupancyGrid
from mission.onboard.learned.depth_dqn import (
    TURN_RAD,
    DepthQConfig,
    DepthQNet,
    DQNAgent,
    DQNAgentConfig,
    depth_observation,
    goal_observation,
)
from mission.onboard.learned.dqn_navigator import DepthDQNPolicy, DQNNavigator
from mission.onboard.mapview import GridView
from mission.onboard.navigators import make_navigator
from mission.onboard.planning import TangentBugConfig
from sim.camera import rig_from_config
from tests.sim.autopilot.testing import light_scenario

CONFIG = TangentBugConfig(max_speed_mps=2.0)
RIG = rig_from_config(light_scenario().camera)


def _agent(action: int | None = None, crash: bool | None = None) -> DQNAgent:
    """A seeded agent; ``action``: its Q head always prefers it; ``crash``: its classifier always says so."""
    torch.manual_seed(0)
    agent = DQNAgent(DQNAgentConfig())
    with torch.no_grad():
        if action is not None:
            agent.q.head.advantage.weight.zero_()
            agent.q.head.advantage.bias.copy_(
                torch.tensor([0.0, 0.0, 0.0]).index_fill_(0, torch.tensor(action), 5.0)
            )
        if crash is not None:
            last = agent.obstacle.net[-1]
            last.weight.zero_()
            last.bias.copy_(torch.tensor([-5.0, 5.0] if crash else [5.0, -5.0]))
    return agent


def _frame(t_ns: int, shape=(240, 320)) -> StereoFrame:
    image = np.random.default_rng(t_ns % 97).integers(0, 256, shape, dtype=np.uint8)
    return StereoFrame(t_ns, image, image.copy())


def _pose(xy, yaw: float) -> np.ndarray:
    T = np.eye(4)
    T[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    T[:2, 3] = xy
    return T


def test_the_depth_input_keeps_the_nearest_return_of_each_block_and_reads_unknown_as_far():
    depth = np.full((120, 160), np.inf, np.float32)
    depth[40:80, 101] = 2.5  # a trunk one pixel wide, 2.5 m away
    depth[0, :] = np.nan  # unknown
    depth[100:, :] = 30.0  # beyond range
    observation = depth_observation(depth, (60, 80), 10.0)
    assert observation.shape == (1, 60, 80) and observation.dtype == np.float32
    assert observation[0, 20:40, 50].tolist() == [0.25] * 20  # the thin trunk is still there, as near
    assert observation[0, 0].tolist() == [1.0] * 80 and observation[0, 55].tolist() == [1.0] * 80
    same = np.full((60, 80), 4.0, np.float32)
    assert np.allclose(depth_observation(same, (60, 80), 10.0), 0.4)


def test_the_goal_input_is_the_distance_and_the_bearing_from_the_heading():
    ahead = goal_observation((10.0, 0.0), 0.0, 25.0)
    assert np.allclose(ahead, [0.4, 1.0, 0.0])
    left = goal_observation((0.0, 50.0), 0.0, 25.0)  # far (clipped to 1), 90 degrees left
    assert np.allclose(left, [1.0, 0.0, 1.0], atol=1e-6)
    assert np.allclose(goal_observation((0.0, 50.0), np.pi / 2, 25.0), [1.0, 1.0, 0.0], atol=1e-6)


def test_the_dueling_head_averages_its_advantages_out_of_the_value():
    torch.manual_seed(0)
    net = DepthQNet(DepthQConfig(dueling=True)).eval()
    depth, goal = torch.rand(4, 1, 60, 80), torch.rand(4, 3)
    with torch.inference_mode():
        q = net(depth, goal)
        value = net.head.value(net.head.hidden(net.encoder(depth, goal)))
    assert q.shape == (4, 3)
    torch.testing.assert_close(q.mean(dim=1, keepdim=True), value)


def test_an_action_is_held_for_one_environment_step_then_decided_again():
    policy = DepthDQNPolicy(_agent(action=1, crash=False), RIG, 2.0)  # always "turn 45 degrees left"
    goal = np.array([20.0, 0.0])
    first = policy.decide(_frame(0), _pose((0, 0), 0.0), goal)
    assert first.yaw_change_rad == pytest.approx(TURN_RAD) and not first.clear and policy.decided
    # 0.5 s later, turned 30 degrees: the same target heading, 15 degrees left to turn, and faster.
    held = policy.decide(_frame(500_000_000), _pose((0.5, 0), np.radians(30.0)), goal)
    assert not policy.decided
    assert held.yaw_change_rad == pytest.approx(np.radians(15.0))
    assert (
        held.speed_mps == pytest.approx(2.0 * np.cos(np.radians(15.0))) and held.speed_mps > first.speed_mps
    )
    # One step (1 s) after the first decision: a new one, 45 degrees from the heading then.
    again = policy.decide(_frame(1_000_000_000), _pose((1, 0), np.radians(40.0)), goal)
    assert again.yaw_change_rad == pytest.approx(TURN_RAD) and policy.decided


def test_the_obstacle_classifier_turns_90_degrees_toward_the_farther_side():
    policy = DepthDQNPolicy(_agent(action=0, crash=True), RIG, 2.0)  # the DQN says "straight on"
    goal = goal_observation((20.0, 0.0), 0.0, 25.0)
    near_right = np.ones((1, 60, 80), np.float32)
    near_right[..., 40:] = 0.1
    assert policy.choose_turn(near_right, goal) == pytest.approx(np.pi / 2)  # left is farther: left
    assert policy.choose_turn(near_right[..., ::-1].copy(), goal) == pytest.approx(-np.pi / 2)
    assert policy.overrides == 2
    calm = DepthDQNPolicy(_agent(action=0, crash=False), RIG, 2.0)
    assert calm.choose_turn(near_right, goal) == 0.0 and calm.overrides == 0


def _navigator(agent: DQNAgent) -> DQNNavigator:
    return DQNNavigator(DepthDQNPolicy(agent, RIG, 2.0), CONFIG)


def test_frames_before_the_first_goal_are_not_used():
    navigator = _navigator(_agent(action=0, crash=False))
    navigator.observe(_frame(0), _pose((0, 0), 0.0))  # the take-off: no goal yet
    assert navigator.failsafes == 0 and not navigator.decided and not navigator.reason
    navigator.set_goal((20.0, 0.0), (0.0, 0.0))
    navigator.observe(_frame(100_000_000), _pose((0, 0), 0.0))
    assert navigator.decided and navigator.step((0.0, 0.0)).speed_mps > 0.0


def test_a_nan_output_or_a_frame_of_the_wrong_size_brakes_and_hovers():
    broken = _agent()
    with torch.no_grad():
        broken.q.head.advantage.bias.fill_(float("nan"))
    navigator = _navigator(broken)
    navigator.set_goal((20.0, 0.0), (0.0, 0.0))
    navigator.observe(_frame(0), _pose((0, 0), 0.0))
    step = navigator.step((0.0, 0.0))
    assert step.speed_mps == 0.0 and "not finite" in navigator.reason
    navigator = _navigator(_agent(action=0, crash=False))
    navigator.set_goal((20.0, 0.0), (0.0, 0.0))
    navigator.observe(_frame(0, shape=(120, 160)), _pose((0, 0), 0.0))
    assert navigator.step((0.0, 0.0)).speed_mps == 0.0 and "wants uint8 (240, 320)" in navigator.reason
    navigator.observe(_frame(100_000_000), _pose((0, 0), 0.0))  # the next good frame flies on
    step = navigator.step((0.0, 0.0))
    assert step.speed_mps > 0.0 and np.allclose(step.direction_xy, [1.0, 0.0])


def test_the_factory_needs_the_rig_for_the_depth_navigator(tmp_path):
    from mission.onboard.learned.checkpoints import save_policy

    weights = save_policy(tmp_path / "dqn.pt", "dqn_contrastive", _agent())
    view = GridView(OccupancyGrid(OccupancyConfig(resolution_m=0.25, vehicle_radius_m=0.6)))
    with pytest.raises(ValueError, match="needs the stereo rig"):
        make_navigator("dqn_contrastive", view, CONFIG, weights=weights)
    navigator = make_navigator("dqn_contrastive", view, CONFIG, weights=weights, rig=RIG)
    assert isinstance(navigator, DQNNavigator) and navigator.uses_map is False
