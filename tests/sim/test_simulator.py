"""The simulation loop: reproducibility, sensor rates, contacts, scenario errors, recording."""

from __future__ import annotations

import numpy as np
import pytest

from mapping.datasets.layout import open_dataset
from mapping.messages import GpsFix, ImuSample, StereoFrame, VelocitySetpoint
from sim.controller import PositionSetpoint
from sim.recorder import Recorder
from sim.scenario import ScenarioError, load_scenario, scenario_from_dict
from sim.simulator import Simulator

pytestmark = pytest.mark.sim


def small_scenario(seed: int = 3, **camera):
    """The default world with small images so tests stay fast."""
    scenario = load_scenario(seed=seed)
    camera = {"width_px": 160, "height_px": 120, **camera}
    return scenario.model_copy(update={"camera": scenario.camera.model_copy(update=camera)})


def fly_climb(simulator: Simulator, seconds: float) -> list:
    simulator.set_setpoint(VelocitySetpoint(np.array([1.0, 0.5, 1.5])))
    return simulator.run(seconds)


def test_same_seed_same_streams_and_rates():
    runs = []
    for _ in range(2):
        with Simulator(small_scenario()) as simulator:
            runs.append(fly_climb(simulator, 2.0))
    first, second = runs
    assert len(first) == len(second)
    for a, b in zip(first, second, strict=True):
        assert type(a) is type(b) and a.t_ns == b.t_ns
        if isinstance(a, ImuSample):
            np.testing.assert_array_equal(a.specific_force_body_mps2, b.specific_force_body_mps2)
            np.testing.assert_array_equal(a.angular_velocity_body_radps, b.angular_velocity_body_radps)
        elif isinstance(a, GpsFix):
            assert (a.latitude_deg, a.longitude_deg, a.altitude_m) == (
                b.latitude_deg,
                b.longitude_deg,
                b.altitude_m,
            )
        else:
            np.testing.assert_array_equal(a.image_left, b.image_left)
            np.testing.assert_array_equal(a.image_right, b.image_right)
    imu = [m for m in first if isinstance(m, ImuSample)]
    gps = [m for m in first if isinstance(m, GpsFix)]
    frames = [m for m in first if isinstance(m, StereoFrame)]
    scenario = small_scenario()
    assert len(imu) == round(2.0 * scenario.imu.rate_hz)
    assert len(gps) == round(2.0 * scenario.gps.rate_hz)
    assert len(frames) == round(2.0 * scenario.camera.rate_hz)
    assert np.all(np.diff([m.t_ns for m in imu]) == round(1e9 / scenario.imu.rate_hz))
    assert frames[0].image_left.shape[:2] == (120, 160)


def test_different_seed_changes_noise():
    with (
        Simulator(small_scenario(seed=3), render_stereo=False) as a,
        Simulator(small_scenario(seed=4), render_stereo=False) as b,
    ):
        imu_a = [m for m in fly_climb(a, 0.5) if isinstance(m, ImuSample)]
        imu_b = [m for m in fly_climb(b, 0.5) if isinstance(m, ImuSample)]
    assert not np.array_equal(imu_a[-1].specific_force_body_mps2, imu_b[-1].specific_force_body_mps2)


def test_takeoff_hover_and_gentle_landing_are_not_collisions():
    with Simulator(small_scenario(), render_stereo=False) as simulator:
        start = simulator.state.position_world_m.copy()
        assert simulator.landed
        simulator.set_setpoint(PositionSetpoint(start + [0.0, 0.0, 3.0], 0.0))
        simulator.run(8.0)
        assert not simulator.landed
        assert simulator.height_above_ground_m() == pytest.approx(3.0 + 0.12, abs=0.1)
        simulator.set_setpoint(VelocitySetpoint(np.array([0.0, 0.0, -0.5])))
        simulator.run(10.0)
        assert simulator.landed
        assert simulator.collisions == []
        np.testing.assert_allclose(simulator.state.velocity_world_mps, 0.0, atol=1e-9)


def test_hard_ground_strike_is_a_collision():
    with Simulator(small_scenario(), render_stereo=False) as simulator:
        start = simulator.state.position_world_m.copy()
        simulator.set_setpoint(PositionSetpoint(start + [0.0, 0.0, 6.0], 0.0))
        simulator.run(8.0)
        simulator.quadrotor.state.velocity_world_mps[:] = [0.0, 0.0, -6.0]
        simulator.set_setpoint(VelocitySetpoint(np.array([0.0, 0.0, -6.0])))
        simulator.run(4.0)
        assert [c.kind for c in simulator.collisions] == ["terrain"]
        assert simulator.crashed


def test_flying_into_a_tree_is_a_collision():
    with Simulator(small_scenario(), render_stereo=False) as simulator:
        trees = [obj for obj in simulator.world.objects if obj.kind == "tree"]
        assert trees, "the default world must have trees"
        tree = min(trees, key=lambda obj: np.hypot(*obj.position_world_m[:2]))
        trunk_xy = tree.position_world_m[:2]
        # Start 6 m west of the trunk at 1.5 m above its base, then fly east into it.
        ground_z = simulator.world.terrain_height_m(*trunk_xy)
        simulator.reset_on_ground(trunk_xy[0] - 6.0, trunk_xy[1], 0.0)
        simulator.set_setpoint(
            PositionSetpoint(np.array([trunk_xy[0] - 6.0, trunk_xy[1], ground_z + 1.5]), 0.0)
        )
        simulator.run(6.0)
        assert simulator.collisions == []
        simulator.set_setpoint(VelocitySetpoint(np.array([2.0, 0.0, 0.0])))
        simulator.run(8.0)
        assert len(simulator.collisions) == 1
        collision = simulator.collisions[0]
        assert collision.kind == "tree" and collision.object_id == tree.object_id
        # Contact happens where the sphere meets the trunk: about a body radius plus a trunk radius away.
        gap = np.hypot(*(np.array(collision.position_world_m[:2]) - trunk_xy))
        assert gap <= tree.radius_m + simulator.scenario.vehicle.radius_m + 0.05
        position = simulator.state.position_world_m.copy()
        simulator.run(1.0)
        np.testing.assert_array_equal(simulator.state.position_world_m, position)  # crashed: stays put


def test_malformed_scenarios_name_the_field(tmp_path):
    with pytest.raises(ScenarioError, match=r"field world\.trees"):
        scenario_from_dict({"world": {"trees": {"density_per_ha": -5}}})
    with pytest.raises(ScenarioError, match=r"field camera\.widht_px"):
        scenario_from_dict({"camera": {"widht_px": 320}})
    with pytest.raises(ScenarioError, match=r"field imu\.rate_hz"):
        scenario_from_dict({"imu": {"rate_hz": "fast"}})
    with pytest.raises(ScenarioError, match="does not exist"):
        load_scenario(tmp_path / "missing.yaml")
    bad_yaml = tmp_path / "bad.yaml"
    bad_yaml.write_text("world: [unclosed\n")
    with pytest.raises(ScenarioError, match=r"bad\.yaml:2: not valid YAML"):
        load_scenario(bad_yaml)


def test_recording_replays_through_the_euroc_reader(tmp_path):
    with Simulator(small_scenario()) as simulator, Recorder(simulator, tmp_path / "run") as recorder:
        simulator.set_setpoint(VelocitySetpoint(np.array([0.5, 0.0, 1.0])))
        sent = []
        for _ in range(200):
            recorder.write_ground_truth()
            messages = simulator.step()
            recorder.write(messages)
            sent.extend(messages)
        rig = simulator.camera.rig
    dataset = open_dataset(tmp_path / "run")
    frames = list(dataset.stereo_frames())
    sent_frames = [m for m in sent if isinstance(m, StereoFrame)]
    assert [f.t_ns for f in frames] == [f.t_ns for f in sent_frames]
    np.testing.assert_array_equal(frames[-1].image_left, sent_frames[-1].image_left)
    imu = list(dataset.imu_samples())
    assert len(imu) == 200
    np.testing.assert_array_equal(
        imu[57].specific_force_body_mps2,
        [m for m in sent if isinstance(m, ImuSample)][57].specific_force_body_mps2,
    )
    assert len(list(dataset.gps_fixes())) == sum(isinstance(m, GpsFix) for m in sent)
    assert len(dataset.ground_truth()) == 200
    assert dataset.rig.baseline_m == pytest.approx(rig.baseline_m)
    np.testing.assert_allclose(dataset.rig.cam0.K, rig.cam0.K)
