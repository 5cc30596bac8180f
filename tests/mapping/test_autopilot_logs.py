"""ArduPilot DataFlash reader (frames, units, streams) and the IMU+GPS EKF against ArduPilot's EKF3."""

from __future__ import annotations

import numpy as np
import pytest

from mapping.autopilot_logs import AutopilotLogError, read_dataflash
from mapping.frames import R_FRD_FLU, rotation_from_rpy
from mapping.imu_gps_fusion import ImuGpsEkf
from mapping.messages import ImuSample, merge_by_time

LOG = "flight-logs/ardupilot-dataflash/uob_2023-07-06_10-12-18.bin"


@pytest.fixture(scope="module")
def flight_log(shared_data):
    return read_dataflash(shared_data / LOG)


def _interp(t_ns, ref_t, values):
    return np.stack([np.interp(t_ns, ref_t, values[:, k]) for k in range(values.shape[1])], axis=1)


@pytest.mark.data
def test_streams_are_read_in_time_order(flight_log):
    assert len(flight_log.imu) > 2000 and len(flight_log.gps) > 400 and len(flight_log.reference) > 900
    for stream in (flight_log.imu, flight_log.gps, flight_log.reference):
        t = np.array([m.t_ns for m in stream])
        assert np.all(np.diff(t) > 0)
    assert flight_log.origin_wgs84[0] == pytest.approx(52.807, abs=0.01)
    assert flight_log.origin_wgs84[1] == pytest.approx(-4.122, abs=0.01)
    assert "EK3_PRIMARY" in flight_log.parameters


@pytest.mark.data
def test_imu_is_flu_and_consistent_with_reference_attitude(flight_log):
    # At rest before take-off the specific force points up in FLU (+z) and equals R^T [0, 0, g].
    first = flight_log.imu[:20]
    f = np.mean([s.specific_force_body_mps2 for s in first], axis=0)
    assert f[2] == pytest.approx(9.8, abs=0.3)
    # EKF3's attitude is of the trimmed vehicle frame: the board sits at AHRS_TRIM_X/Y (FRD roll, pitch).
    trim_frd = rotation_from_rpy(
        flight_log.parameters["AHRS_TRIM_X"], flight_log.parameters["AHRS_TRIM_Y"], 0.0
    )
    R_world_board = flight_log.reference[0].T_world_body[:3, :3] @ (R_FRD_FLU @ trim_frd @ R_FRD_FLU)
    np.testing.assert_allclose(R_world_board.T @ [0.0, 0.0, np.linalg.norm(f)], f, atol=0.2)
    # The gyro's yaw rate (FLU z) agrees with the reference's ENU heading change over the flight.
    t_imu = np.array([s.t_ns for s in flight_log.imu])
    yaw_rate = np.array([s.angular_velocity_body_radps[2] for s in flight_log.imu])
    ref_t = np.array([s.t_ns for s in flight_log.reference])
    ref_yaw = np.unwrap(
        [np.arctan2(s.T_world_body[1, 0], s.T_world_body[0, 0]) for s in flight_log.reference]
    )
    inside = (t_imu > ref_t[0]) & (t_imu < ref_t[-1])
    ref_rate = np.gradient(ref_yaw, ref_t * 1e-9)
    corr = np.corrcoef(yaw_rate[inside], np.interp(t_imu[inside], ref_t, ref_rate))[0, 1]
    assert corr > 0.8


@pytest.mark.data
def test_gps_agrees_with_reference_position_and_velocity(flight_log):
    plane = flight_log.tangent_plane
    t = np.array([f.t_ns for f in flight_log.gps])
    p = np.array([plane.to_enu(f.latitude_deg, f.longitude_deg, f.altitude_m) for f in flight_log.gps])
    v = np.array([f.velocity_enu_mps for f in flight_log.gps])
    ref_t = np.array([s.t_ns for s in flight_log.reference])
    inside = (t > ref_t[0]) & (t < ref_t[-1])
    ref_p = _interp(t[inside], ref_t, np.array([s.position_world_m for s in flight_log.reference]))
    ref_v = _interp(t[inside], ref_t, np.array([s.velocity_world_mps for s in flight_log.reference]))
    assert np.sqrt(np.mean(np.sum((p[inside] - ref_p) ** 2, axis=1))) < 1.0  # ellipsoid heights consistent
    assert np.sqrt(np.mean(np.sum((v[inside] - ref_v) ** 2, axis=1))) < 0.5
    assert np.max(np.linalg.norm(ref_v, axis=1)) > 3.0  # the vehicle really flew


@pytest.mark.data
def test_imu_gps_ekf_within_one_metre_rms_of_ekf3(flight_log):
    # No heading prior: yaw 0 with 1.5 rad sigma; the EKF finds the heading from GPS.
    ekf = ImuGpsEkf(home=flight_log.tangent_plane, initial_yaw_enu_rad=0.0, initial_yaw_sigma_rad=1.5)
    times, positions = [], []
    for message in merge_by_time(flight_log.imu, flight_log.gps):
        ekf.process(message)
        if isinstance(message, ImuSample) and ekf.filter.initialised:
            times.append(message.t_ns)
            positions.append(ekf.filter.x[:2].copy())
    times, positions = np.array(times), np.array(positions)
    ref_t = np.array([s.t_ns for s in flight_log.reference])
    inside = (times >= ref_t[0]) & (times <= ref_t[-1])
    ref = _interp(times[inside], ref_t, np.array([s.position_world_m[:2] for s in flight_log.reference]))
    rms = np.sqrt(np.mean(np.sum((positions[inside] - ref) ** 2, axis=1)))
    assert rms <= 1.0
    assert ekf.filter.counters.accepted > 0.95 * len(flight_log.gps)


def test_missing_or_bad_log_raises_clear_error(tmp_path):
    with pytest.raises(AutopilotLogError, match="no such log"):
        read_dataflash(tmp_path / "absent.bin")
    junk = tmp_path / "junk.bin"
    junk.write_bytes(b"\x00" * 64)
    log = read_dataflash(junk)  # pymavlink reads no records: an empty log, not a crash
    assert log.imu == [] and log.gps == [] and log.reference == []
