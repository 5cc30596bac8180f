"""DataFlash log replay on the real ArduCopter log in ../shared/data/flight-logs."""

from __future__ import annotations

import numpy as np
import pytest

from mapping.frames import so3_log
from mapping.messages import GpsFix, ImuSample
from mission.vehicle.log_replay import LogReplay, LogReplayError, read_telemetry

LOG = "flight-logs/ardupilot-dataflash/uob_2023-07-06_10-12-18.bin"


@pytest.fixture(scope="module")
def replay(shared_data):
    return LogReplay(shared_data / LOG)


@pytest.mark.data
def test_telemetry_of_the_real_copter_flight(replay):
    t = replay.telemetry
    assert t.firmware.startswith("ArduCopter V4.3")
    assert 80.0 < t.duration_s < 130.0
    assert [name for _, name, _ in t.modes] == ["LOITER", "RTL"]
    assert t.arming and t.arming[-1][1] is False  # ends disarmed
    heights = [p.relative_altitude_m for p in t.position]
    assert 14.0 < max(heights) < 20.0 and abs(heights[0]) < 0.5
    assert all(
        abs(p.latitude_deg - 52.807) < 0.01 and abs(p.longitude_deg + 4.122) < 0.01 for p in t.position
    )
    assert len(t.mission) == 20 and t.mission[1].command == 22 and t.mission[1].altitude_m == 10.0
    for record in t.attitude[::50]:
        R = record.R_world_body
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-9) and np.linalg.det(R) == pytest.approx(1.0)
    assert replay.mode_at(t.modes[1][0] + 1) == "RTL" and replay.mode_at(0) is None


@pytest.mark.data
def test_attitude_agrees_with_the_ekf_reference(replay):
    """ATT (converted here) and XKF1 (converted by mapping.autopilot_logs) describe the same rotation."""
    reference = replay.flight_log.reference
    assert reference
    errors = []
    for state in reference[:: max(1, len(reference) // 200)]:
        att = replay.attitude_at(state.t_ns)
        if abs(att.t_ns - state.t_ns) > 50_000_000:
            continue
        errors.append(np.degrees(np.linalg.norm(so3_log(att.R_world_body.T @ state.T_world_body[:3, :3]))))
    assert len(errors) > 50 and np.median(errors) < 1.0 and max(errors) < 5.0


@pytest.mark.data
def test_sensor_stream_is_time_ordered_imu_and_gps(replay):
    messages = list(replay.sensor_messages())
    times = [m.t_ns for m in messages]
    assert times == sorted(times)
    imu = [m for m in messages if isinstance(m, ImuSample)]
    gps = [m for m in messages if isinstance(m, GpsFix)]
    assert len(imu) > 1000 and len(gps) > 100
    at_rest = np.median([m.specific_force_body_mps2[2] for m in imu[:50]])
    assert at_rest == pytest.approx(9.81, abs=0.5)  # FLU: +g on z on the ground


def test_bad_files_are_clear_errors(tmp_path):
    with pytest.raises(LogReplayError, match="no such log file"):
        read_telemetry(tmp_path / "missing.bin")
    junk = tmp_path / "junk.bin"
    junk.write_bytes(np.random.default_rng(0).integers(0, 256, 5000, dtype=np.uint8).tobytes())
    with pytest.raises(LogReplayError, match="junk.bin"):
        read_telemetry(junk)
