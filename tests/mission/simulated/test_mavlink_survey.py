"""A survey flown by the mission runner through MAVLink and the camera stream, the simulated vehicle served by
`sylvan sim serve --camera` in another process (issue 7's last figure); and the companion link's sensors
against the simulator's own."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from mapping.messages import GpsFix, ImuSample, StereoFrame
from mission.onboard.mission_config import MissionConfig
from mission.simulated.fly import run
from mission.simulated.sim_process import SimProcess
from mission.vehicle.connection import VehicleTimeoutError
from mission.vehicle.vehicle_link import MavlinkVehicleLink
from sim.autopilot.config import AutopilotConfig
from sim.autopilot.server import SimAutopilot
from sim.camera_server import CameraStreamConfig
from sim.simulator import Simulator
from tests.mission.onboard.test_runner import small_forest
from tests.sim.autopilot.testing import free_port, light_scenario

pytestmark = pytest.mark.sim


def test_survey_flown_through_mavlink_with_the_vehicle_in_another_process(tmp_path):
    scenario = small_forest(seed=11, density_per_ha=40.0)
    mission = MissionConfig(
        area={"vertices": [(-8, -1), (-3, -1), (-3, 1), (-8, 1)]}, line_spacing_m=4.0, inset_m=0.5
    )
    server = SimProcess(scenario, tmp_path, frames_ahead=0)
    try:
        summary = run(
            tmp_path / "report",
            scenario,
            mission=mission,
            progress=False,
            station=False,  # the detector and station have their own tests: this one is the vehicle link
            vehicle_url=server.vehicle_url,
            camera_url=server.camera_url,
        )
    finally:
        served = server.stop()
    assert summary.waypoints_total == 2 and summary.waypoints_reached == 2 and summary.completed
    assert summary.collisions == 0 and served["collisions"] == 0 and not summary.crashed
    # Landed and disarmed by the autopilot itself (LAND mode), near home.
    assert served["landed"] and not served["armed"] and served["mode"] == "LAND"
    assert np.hypot(*served["position_world_m"][:2]) < 1.5
    assert 0.0 < summary.ate_rmse_m < 1.5
    # Really through MAVLink and the stream: every cycle's velocity target, every frame acknowledged in time.
    frames = served["camera_frames_sent"]  # the last may be in flight when the client closes
    assert served["position_targets"] > 0.6 * frames > 100
    assert served["camera_acks"] >= frames - 1 and served.get("camera_ack_timeouts", 0) == 0
    assert served.get("camera_client_errors", 0) == 0 and served["camera_clients_closed"] == 1
    assert 0.9 * summary.astar_length_m < summary.path_length_m < 1.6 * summary.astar_length_m


def test_link_delivers_every_imu_sample_and_fix_as_the_simulator_makes_them():
    """Companion-side sensors equal an in-process simulator's of the same scenario (ground truth)."""
    scenario = light_scenario(camera_px=(64, 48))
    camera_config = CameraStreamConfig(listen=f"tcp:127.0.0.1:{free_port()}")
    listen = f"tcp:127.0.0.1:{free_port()}"
    config = AutopilotConfig(sensor_streams=True)
    with SimAutopilot(scenario, listen, config, math.inf, camera=camera_config) as autopilot:
        autopilot.start()
        with MavlinkVehicleLink.connect(listen, camera_config.listen) as link:
            batches = [link.poll() for _ in range(12)]
            gap_ns = link.max_imu_gap_ns
    messages = [m for batch in batches[1:] for m in batch]  # the first batch starts at the subscription
    with Simulator(scenario, render_stereo=False) as sim:
        reference = {}
        while sim.t_ns <= messages[-1].t_ns:
            for m in sim.step():
                reference[(type(m), m.t_ns)] = m
    dt_ns = round(1e9 / scenario.imu.rate_hz)
    assert gap_ns == dt_ns
    for batch in batches:  # in the simulator's order: at the frame's time frame, fix, IMU sample
        (frame,) = [m for m in batch if isinstance(m, StereoFrame)]
        assert batch[-1].t_ns == frame.t_ns and isinstance(batch[-1], ImuSample)  # one clock, caught up
        assert [m.t_ns for m in batch] == sorted(m.t_ns for m in batch)
        at_frame = [type(m) for m in batch if m.t_ns == frame.t_ns]
        assert at_frame in ([StereoFrame, ImuSample], [StereoFrame, GpsFix, ImuSample])
    imu = [m for m in messages if isinstance(m, ImuSample)]
    assert np.all(np.diff([m.t_ns for m in imu]) == dt_ns)
    fixes = [m for m in messages if isinstance(m, GpsFix)]
    assert np.all(np.diff([m.t_ns for m in fixes]) == round(1e9 / scenario.gps.rate_hz))
    for sample in imu:  # HIGHRES_IMU is float32 in body FRD; back in FLU it must match the simulator
        truth = reference[(ImuSample, sample.t_ns)]
        np.testing.assert_allclose(sample.specific_force_body_mps2, truth.specific_force_body_mps2, atol=1e-5)
        np.testing.assert_allclose(
            sample.angular_velocity_body_radps, truth.angular_velocity_body_radps, atol=1e-6
        )
    for fix in fixes:
        truth = reference[(GpsFix, fix.t_ns)]
        assert fix.latitude_deg == pytest.approx(truth.latitude_deg, abs=1e-7)
        assert fix.longitude_deg == pytest.approx(truth.longitude_deg, abs=1e-7)
        assert fix.altitude_m == pytest.approx(truth.altitude_m, abs=1e-3)
        assert fix.horizontal_accuracy_m == pytest.approx(truth.horizontal_accuracy_m, abs=1e-3)
        assert fix.vertical_accuracy_m == pytest.approx(truth.vertical_accuracy_m, abs=1e-3)


def test_poll_deadline_when_the_imu_never_reaches_the_frame():
    scenario = light_scenario(camera_px=(64, 48))
    camera_config = CameraStreamConfig(listen=f"tcp:127.0.0.1:{free_port()}")
    listen = f"tcp:127.0.0.1:{free_port()}"
    rates = {**AutopilotConfig().telemetry_rates_hz, "imu": 0.0}  # no HIGHRES_IMU at all
    config = AutopilotConfig(telemetry_rates_hz=rates)
    with SimAutopilot(scenario, listen, config, math.inf, camera=camera_config) as autopilot:
        autopilot.start()
        with MavlinkVehicleLink.connect(listen, camera_config.listen, imu_timeout_s=0.5) as link:
            start = time.monotonic()
            with pytest.raises(VehicleTimeoutError, match="HIGHRES_IMU did not reach the frame"):
                link.poll()
            assert time.monotonic() - start < 3.0
