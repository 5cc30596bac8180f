"""The ForestSurvey Gymnasium environment: Gymnasium's checker, seeding, and its episodes against the world's
ground truth (a trunk flown into, a free goal flown to, the corridor left, the depth of a known trunk)."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import gymnasium
import numpy as np
import pydantic
import pytest
from gymnasium.error import InvalidAction, ResetNeeded
from gymnasium.utils.env_checker import check_env

from mission.simulated.learning.dataset import FLIGHT_ALTITUDE_AGL_M
from mission.simulated.learning.expert import level_pose
from mission.simulated.rl import ENV_ID
from mission.simulated.rl.env import ForestSurveyEnv
from mission.simulated.rl.env_config import ForestSurveyConfig
from mission.simulated.suite_world import suite_world
from sim.camera import rig_from_config

REPO = Path(__file__).resolve().parents[4]
STATIC_SEED = 40000
INFO_KEYS = {
    "world_seed",
    "world_type",
    "start_xy_m",
    "goal_xy_m",
    "position_xy_m",
    "yaw_rad",
    "distance_to_goal_m",
    "t_s",
    "reason",
    "collision_kind",
    "forward_blocked",
}


@pytest.fixture(scope="module")
def static_env():
    env = ForestSurveyEnv(world_type="static", world_seeds=(STATIC_SEED, STATIC_SEED + 1))
    yield env
    env.close()


def _episode(env, actions, seed=None, options=None):
    """Flies the actions (the last repeated) until the episode ends: (infos from reset on, rewards)."""
    _, info = env.reset(seed=seed, options=options)
    infos, rewards = [info], []
    k = 0
    while True:
        _, reward, terminated, truncated, info = env.step(actions[min(k, len(actions) - 1)])
        infos.append(info)
        rewards.append(reward)
        k += 1
        if terminated or truncated:
            return infos, rewards


def _free_lines(env, count):
    """Seeds of drawn episodes whose straight line is free of static obstacles (static world)."""
    seeds = []
    for seed in range(200):
        _, info = env.reset(seed=seed)
        if info["reason"] is None and not info["blocked_line"]:
            seeds.append(seed)
            if len(seeds) == count:
                return seeds
    raise AssertionError("no free line in 200 episodes")


@pytest.mark.parametrize("actions", ["discrete", "continuous"])
def test_gymnasium_checker_passes(actions):
    env = ForestSurveyEnv(
        actions=actions,
        world_seeds=(40000, 40002),
        observations=("depth", "grey", "pose"),
        render_mode="rgb_array",
    )
    try:
        check_env(env.unwrapped)
        obs, info = env.reset(seed=3)
        assert INFO_KEYS <= set(info) and info["seed"] == info["world_seed"]
        assert env.observation_space.contains(obs)
        assert env.render().shape == (60, 80, 3)
        assert obs["pose"][0] == pytest.approx(info["position_xy_m"][0])
    finally:
        env.close()


def test_same_seed_same_episode():
    actions = [0, 1, 0, 2, 2, 0, 1, 0, 0, 0, 2, 0]
    runs = []
    for _ in range(2):
        env = ForestSurveyEnv(world_type="moving", world_seeds=(40000, 40003))
        try:
            _, info = env.reset(seed=11)
            observations, rewards = [env._observe()["depth"]], []  # noqa: SLF001 (the reset's own)
            for action in actions:
                obs, reward, terminated, truncated, info = env.step(action)
                observations.append(obs["depth"])
                rewards.append(reward)
                if terminated or truncated:
                    break
            runs.append((observations, rewards, info))
        finally:
            env.close()
    (obs_a, rew_a, info_a), (obs_b, rew_b, info_b) = runs
    assert rew_a == rew_b and info_a == info_b
    assert all(np.array_equal(a, b) for a, b in zip(obs_a, obs_b, strict=True))
    assert info_a["world_type"] == "moving" and info_a["t0_s"] > 0.0


def _trunk_line(env, vehicle_radius_m):
    """A pinned line whose straight flight meets one known trunk first, 6 m ahead of the start."""
    env.reset(options={"world_seed": STATIC_SEED, "world_type": "static"})
    obstacles = env.world.obstacles()
    lowest_m = FLIGHT_ALTITUDE_AGL_M - vehicle_radius_m
    solid = [o for o in obstacles if o.kind == "tree" or o.height_m >= lowest_m]
    for tree in (o for o in obstacles if o.kind == "tree"):
        centre = np.asarray(tree.position_world_m[:2])
        for bearing in np.radians(np.arange(0, 360, 30)):
            u = np.array([np.cos(bearing), np.sin(bearing)])
            start, goal = centre - 6.0 * u, centre + 19.0 * u
            if np.any(np.abs(np.concatenate([start, goal])) > 24.0):
                continue
            path = start[None, :] + np.linspace(0.0, 6.0, 121)[:, None] * u[None, :]
            others = [o for o in solid if o is not tree]
            clear = all(
                np.min(np.linalg.norm(path - np.asarray(o.position_world_m[:2]), axis=1))
                > (o.ground_radius_m or o.radius_m) + vehicle_radius_m + 0.1
                for o in others
            )
            if clear:
                _, info = env.reset(options={"start_xy_m": tuple(start), "goal_xy_m": tuple(goal)})
                if info["reason"] is None:
                    return tree, start, goal, u
    raise AssertionError("no tree with a clear 6 m approach")


def test_flying_into_a_trunk_ends_in_a_tree_collision_flagged_a_step_before(static_env):
    vehicle_radius_m = suite_world(STATIC_SEED).vehicle.radius_m
    tree, start, goal, _ = _trunk_line(static_env, vehicle_radius_m)
    infos, rewards = _episode(static_env, [0], options={"start_xy_m": tuple(start), "goal_xy_m": tuple(goal)})
    final = infos[-1]
    assert final["reason"] == "collision" and final["collision_kind"] == "tree"
    assert infos[0]["forward_blocked"] is False and infos[-2]["forward_blocked"] is True
    reach = tree.ground_radius_m + vehicle_radius_m
    gap = np.linalg.norm(np.asarray(final["position_xy_m"]) - tree.position_world_m[:2])
    assert reach - 0.1 - 1e-9 <= gap < reach  # stopped at the first sub-step (<= 0.1 m) that touches
    progress_m = infos[0]["distance_to_goal_m"] - final["distance_to_goal_m"]
    assert sum(rewards) == pytest.approx(progress_m - 0.1 * len(rewards) - 10.0, abs=1e-9)


def test_depth_is_the_distance_to_a_known_trunk_ahead(static_env):
    scenario = suite_world(STATIC_SEED, 80, 60)
    tree, start, goal, u = _trunk_line(static_env, scenario.vehicle.radius_m)
    obs, _ = static_env.reset(options={"start_xy_m": tuple(start), "goal_xy_m": tuple(goal)})
    rig = rig_from_config(scenario.camera)
    cam = rig.cam0
    yaw = math.atan2(u[1], u[0])
    T_world_body = level_pose(*start, static_env.world.terrain_height_m(*start) + FLIGHT_ALTITUDE_AGL_M, yaw)
    T_world_cam = T_world_body @ cam.T_body_cam
    column = int(round(cam.cx_px))
    row = int(round(cam.cy_px - cam.fy_px * math.tan(math.radians(scenario.camera.pitch_down_deg))))
    ray_cam = np.array([(column - cam.cx_px) / cam.fx_px, (row - cam.cy_px) / cam.fy_px, 1.0])
    ray = T_world_cam[:3, :3] @ ray_cam  # z along the optical axis grows 1 per unit of this ray
    # The ray against the trunk's cylinder in the horizontal plane: smallest t with |p + t d - c| = r.
    p = T_world_cam[:2, 3] - tree.position_world_m[:2]
    d = ray[:2]
    a, b, c = d @ d, 2.0 * p @ d, p @ p - tree.ground_radius_m**2
    z_true_m = (-b - math.sqrt(b * b - 4.0 * a * c)) / (2.0 * a)
    z_obs_m = float(obs["depth"][0, row, column]) * static_env.config.max_range_m
    assert 4.0 < z_true_m < 6.0
    assert z_obs_m == pytest.approx(z_true_m, rel=0.03)
    # The same view through the stereo matcher, as the drone measures it.
    stereo = ForestSurveyEnv(
        world_type="static", world_seeds=(STATIC_SEED, STATIC_SEED + 1), depth_source="stereo"
    )
    try:
        obs, _ = stereo.reset(options={"start_xy_m": tuple(start), "goal_xy_m": tuple(goal)})
    finally:
        stereo.close()
    z_stereo_m = float(obs["depth"][0, row, column]) * stereo.config.max_range_m
    # Matched at 160 x 120 (f = 80 px, B = 0.12 m): the trunk is ~1.8 px of disparity away; within 0.25 px.
    focal_baseline = 2.0 * rig.cam0.fx_px * rig.baseline_m  # rendered 4x the 80 px rig, matched at half
    assert focal_baseline / z_stereo_m == pytest.approx(focal_baseline / z_true_m, abs=0.25)


def test_a_free_line_flown_straight_reaches_the_goal_with_its_distance_as_progress(static_env):
    (seed,) = _free_lines(static_env, 1)
    infos, rewards = _episode(static_env, [0], seed=seed)
    assert infos[-1]["reason"] == "goal" and infos[-1]["collision_kind"] is None
    progress_m = sum(rewards) + 0.1 * len(rewards) - 10.0
    assert 25.0 - 3.0 - 1e-9 <= progress_m <= 25.0 - 3.0 + 0.1 + 1e-9  # stopped within one 0.1 m sub-step
    assert infos[-1]["distance_to_goal_m"] <= 3.0


def test_turning_away_leaves_the_corridor(static_env):
    ends = []
    for seed in _free_lines(static_env, 4):
        infos, rewards = _episode(static_env, [1, 1, 0], seed=seed)  # 90 degrees left, then straight on
        final = infos[-1]
        ends.append(final["reason"])
        if final["reason"] != "corridor":
            assert final["reason"] == "collision"
            continue
        start, goal = np.asarray(final["start_xy_m"]), np.asarray(final["goal_xy_m"])
        w = (goal - start) / np.linalg.norm(goal - start)
        offset = np.asarray(final["position_xy_m"]) - start
        cross = abs(offset[1] * w[0] - offset[0] * w[1])
        assert 8.0 < cross <= 8.1 + 1e-9
        assert rewards[-1] < -9.0 and len(rewards) == 5
    assert "corridor" in ends


def test_the_reward_sums_its_weighted_terms():
    weights = dict(
        progress_per_m=2.0, step_penalty=0.3, collision_penalty=7.0, corridor_penalty=5.0, goal_bonus=11.0
    )
    terminal = {"collision": -7.0, "corridor": -5.0, "goal": 11.0, "max steps": 0.0}
    env = ForestSurveyEnv(world_type="moving", world_seeds=(40001, 40002), max_steps=12, **weights)
    try:
        rng = np.random.default_rng(0)
        reasons = set()
        for seed in range(6):
            infos, rewards = _episode(env, list(rng.integers(0, 3, size=12)), seed=seed)
            final = infos[-1]
            reasons.add(final["reason"])
            progress_m = infos[0]["distance_to_goal_m"] - final["distance_to_goal_m"]
            expected = 2.0 * progress_m - 0.3 * len(rewards) + terminal[final["reason"]]
            assert sum(rewards) == pytest.approx(expected, abs=1e-9)
            assert final["t_s"] <= len(rewards) * 1.0 + 1e-9
        assert len(reasons) >= 2
    finally:
        env.close()


def test_bad_input_is_refused(static_env):
    with pytest.raises(ResetNeeded):
        ForestSurveyEnv(world_type="static").step(0)  # nothing built before the first reset
    static_env.reset(seed=0)
    for action in (3, -1, 1.5, "0", True, np.array([0, 1])):
        with pytest.raises(InvalidAction):
            static_env.step(action)
    continuous = ForestSurveyEnv(
        world_type="static", world_seeds=(STATIC_SEED, STATIC_SEED + 1), actions="continuous"
    )
    try:
        continuous.reset(seed=0)
        for action in ([2.0, 0.0], [float("nan"), 0.0], [0.0, 0.0, 0.0], 0.5):
            with pytest.raises(InvalidAction):
                continuous.step(action)
        continuous.step(np.array([1.0, -1.0], dtype=np.float64))  # in range in any float dtype
    finally:
        continuous.close()
    for fields in (
        {"observations": ("grey",)},
        {"observations": ("depth", "colour")},
        {"world_seeds": (5, 5)},
        {"actions": "joystick"},
        {"depth_hw": (8, 8)},
        {"speed": 3.0},
        {"goal_radius_m": 13.0, "start_mode": "mid_path"},
    ):
        with pytest.raises(pydantic.ValidationError):
            ForestSurveyEnv(**fields)
    with pytest.raises(ValueError, match="together"):
        static_env.reset(options={"goal_xy_m": (1.0, 2.0)})
    with pytest.raises(ValueError, match="unknown"):
        static_env.reset(options={"world": 3})


def test_an_unreachable_goal_truncates_at_the_first_step(static_env):
    static_env.reset(options={"world_seed": STATIC_SEED, "world_type": "static"})
    tree = next(o for o in static_env.world.obstacles() if o.kind == "tree")
    centre = tuple(float(v) for v in tree.position_world_m[:2])
    _, info = static_env.reset(options={"start_xy_m": (centre[0] - 10.0, centre[1]), "goal_xy_m": centre})
    assert info["reason"] == "goal unreachable"
    _, reward, terminated, truncated, info = static_env.step(0)
    assert (terminated, truncated, reward, info["reason"]) == (False, True, 0.0, "goal unreachable")
    with pytest.raises(ResetNeeded):
        static_env.step(0)


def test_mid_path_starts_halfway(static_env):
    env = ForestSurveyEnv(
        world_type="static", world_seeds=(STATIC_SEED, STATIC_SEED + 1), start_mode="mid_path"
    )
    try:
        obs, info = env.reset(seed=2)
        start, goal = np.asarray(info["start_xy_m"]), np.asarray(info["goal_xy_m"])
        assert np.allclose(info["position_xy_m"], 0.5 * (start + goal))
        assert info["distance_to_goal_m"] == pytest.approx(12.5)
        assert obs["goal"] == pytest.approx([0.5, 1.0, 0.0], abs=1e-6)
    finally:
        env.close()


def test_the_module_form_id_makes_the_env():
    env = gymnasium.make(f"mission.simulated.rl:{ENV_ID}", world_type="static", world_seeds=(40000, 40001))
    try:
        assert env.spec.id == ENV_ID and isinstance(env.unwrapped, ForestSurveyEnv)
        assert env.unwrapped.config.world_type == "static"
    finally:
        env.close()


@pytest.mark.slow  # a fresh interpreter imports the whole simulated stack (torch, open3d): ~20 s here
def test_the_id_works_in_a_fresh_process_with_only_gymnasium_imported():
    code = (
        "import gymnasium\n"
        "env = gymnasium.make('mission.simulated.rl:Sylvan/ForestSurvey-v0', world_type='static',"
        " world_seeds=(40000, 40001))\n"
        "obs, info = env.reset(seed=0)\n"
        "print(env.spec.id, obs['depth'].shape, info['world_seed'])\n"
        "env.close()\n"
    )
    environment = {**os.environ, "PYTHONPATH": str(REPO)}
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=environment, cwd=REPO
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.split()[:1] == [ENV_ID] and "(1, 60, 80) 40000" in done.stdout


def test_async_vector_envs_in_two_processes_fly_the_same_episode():
    kwargs = dict(world_type="moving", world_seeds=(40002, 40003))
    envs = gymnasium.make_vec(ENV_ID, num_envs=2, vectorization_mode="async", **kwargs)
    local = gymnasium.make(ENV_ID, **kwargs)
    try:
        envs.reset_async(seed=[5, 5])
        obs, infos = envs.reset_wait(timeout=60)
        expected, _ = local.reset(seed=5)
        assert np.array_equal(obs["depth"][0], obs["depth"][1])
        assert np.array_equal(obs["depth"][0], expected["depth"])
        for action in (0, 1, 0):
            envs.step_async(np.array([action, action]))
            obs, rewards, terminated, truncated, infos = envs.step_wait(timeout=60)
            expected, reward, *_ = local.step(action)
            assert np.array_equal(obs["depth"][0], obs["depth"][1])
            assert np.array_equal(obs["goal"][1], expected["goal"])
            assert rewards[0] == rewards[1] == pytest.approx(reward, abs=0.0)
            if terminated[0] or truncated[0]:
                break
    finally:
        envs.close(terminate=True)
        local.close()


def test_config_defaults_are_the_contract():
    c = ForestSurveyConfig()
    assert (c.world_type, c.world_seeds, c.step_s, c.speed_mps, c.actions) == (
        "moving",
        (40000, 41000),
        1.0,
        2.0,
        "discrete",
    )
    assert (c.observations, c.depth_hw, c.max_range_m, c.depth_source) == (
        ("depth",),
        (60, 80),
        10.0,
        "render",
    )
    assert (c.goal_range_m, c.goal_radius_m, c.corridor_half_m, c.max_steps, c.start_mode) == (
        25.0,
        3.0,
        8.0,
        60,
        "home",
    )
    assert (c.progress_per_m, c.step_penalty, c.collision_penalty, c.corridor_penalty, c.goal_bonus) == (
        1.0,
        0.1,
        10.0,
        10.0,
        10.0,
    )


def test_a_drawn_world_serves_episodes_per_world_episodes():
    env = ForestSurveyEnv(world_type="static", episodes_per_world=2, worlds_cached=1)
    try:
        infos = [env.reset(seed=4)[1]] + [env.reset()[1] for _ in range(3)]
        seeds = [info["world_seed"] for info in infos]
        assert seeds[0] == seeds[1] and seeds[2] == seeds[3] and seeds[1] != seeds[2]
        assert infos[0]["goal_xy_m"] != infos[1]["goal_xy_m"]  # a new episode on the same world
        assert env.reset(seed=4)[1] == infos[0]  # a seed always draws: the episode replays
        assert all(40000 <= s < 41000 for s in seeds)
    finally:
        env.close()


def test_every_collision_touches_what_it_names_where_the_world_has_it_then():
    env = ForestSurveyEnv(world_type="moving", world_seeds=(40005, 40006), step_s=3.0)
    vehicle_radius_m = suite_world(40005).vehicle.radius_m
    rng = np.random.default_rng(1)
    kinds = []
    try:
        for seed in range(40):
            infos, _ = _episode(env, list(rng.integers(0, 3, size=60)), seed=seed)
            final = infos[-1]
            if final["reason"] != "collision":
                continue
            kinds.append(final["collision_kind"])
            xy = np.asarray(final["position_xy_m"])
            world = env.world
            if final["collision_kind"] == "animal":
                t_ns = round((final["t0_s"] + final["t_s"]) * 1e9)
                points, _ = world.animal_poses(t_ns)
                reach = [a.shape.footprint_radius_m + vehicle_radius_m for a in world.animals]
                tall = [a.shape.height_m >= FLIGHT_ALTITUDE_AGL_M - vehicle_radius_m for a in world.animals]
                gaps = np.linalg.norm(points[:, :2] - xy, axis=1) - np.array(reach)
                assert np.min(gaps[np.array(tall)]) < 1e-6
            else:
                trunks = [o for o in world.obstacles() if o.kind == final["collision_kind"]]
                gaps = [
                    np.linalg.norm(o.position_world_m[:2] - xy)
                    - (o.ground_radius_m or o.radius_m)
                    - vehicle_radius_m
                    for o in trunks
                ]
                assert min(gaps) < 0.0
            if len(set(kinds)) == 2:
                break
    finally:
        env.close()
    assert {"tree", "animal"} <= set(kinds)
