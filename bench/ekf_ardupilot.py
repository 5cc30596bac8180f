"""IMU+GPS EKF (mapping.imu_gps_fusion.ImuGpsEkf) on a real ArduCopter log, against ArduPilot EKF3 (XKF1).

Feeds the log's IMU (instance 0) and GPS through the EKF and reports the horizontal RMS distance to the
primary EKF3 core's XKF1 position over the flight (target <= 1.0 m), for two heading priors: none (yaw 0
with a 1.5 rad sigma: the EKF finds the heading from GPS) and the heading of the first XKF1 (as a compass
would give).
The raw GPS against XKF1 is printed as the floor of what GPS alone explains.

    .venv/bin/python bench/ekf_ardupilot.py [--log PATH]
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np

from mapping.autopilot_logs import FlightLog, read_dataflash
from mapping.frames import rpy_from_rotation
from mapping.imu_gps_fusion import ImuGpsEkf
from mapping.messages import ImuSample, merge_by_time
from mapping.paths import shared_data_dir

DEFAULT_LOG = "flight-logs/ardupilot-dataflash/uob_2023-07-06_10-12-18.bin"


def horizontal_errors(log: FlightLog, t_ns: np.ndarray, positions_enu: np.ndarray) -> np.ndarray:
    """Horizontal distance (m) of positions to XKF1 interpolated at their times (within XKF1's span)."""
    ref_t = np.array([s.t_ns for s in log.reference])
    ref_p = np.array([s.position_world_m for s in log.reference])
    inside = (t_ns >= ref_t[0]) & (t_ns <= ref_t[-1])
    ref = np.stack([np.interp(t_ns[inside], ref_t, ref_p[:, k]) for k in range(2)], axis=1)
    return np.linalg.norm(positions_enu[inside, :2] - ref, axis=1)


def run_ekf(log: FlightLog, yaw_rad: float, yaw_sigma_rad: float) -> tuple[np.ndarray, np.ndarray, ImuGpsEkf]:
    """Runs the EKF over the log; returns the (t_ns, ENU position) after every IMU sample, and the EKF."""
    ekf = ImuGpsEkf(home=log.tangent_plane, initial_yaw_enu_rad=yaw_rad, initial_yaw_sigma_rad=yaw_sigma_rad)
    times, positions = [], []
    for message in merge_by_time(log.imu, log.gps):
        ekf.process(message)
        if isinstance(message, ImuSample) and ekf.filter.initialised:
            times.append(message.t_ns)
            positions.append(ekf.filter.x[:3].copy())
    return np.array(times), np.array(positions), ekf


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--log", default=str(shared_data_dir() / DEFAULT_LOG))
    args = parser.parse_args()
    log = read_dataflash(args.log)
    print(f"machine: {platform.processor() or platform.machine()}, python {platform.python_version()}")
    duration_s = (log.imu[-1].t_ns - log.imu[0].t_ns) * 1e-9
    print(
        f"log {log.path.name}: {duration_s:.0f} s, {len(log.imu)} IMU samples, {len(log.gps)} GPS fixes, "
        f"XKF1 core {log.reference_core}"
    )
    gps_t = np.array([f.t_ns for f in log.gps])
    gps_p = np.array(
        [log.tangent_plane.to_enu(f.latitude_deg, f.longitude_deg, f.altitude_m) for f in log.gps]
    )
    gps_err = horizontal_errors(log, gps_t, gps_p)
    print(f"  raw GPS vs XKF1: horizontal RMS {np.sqrt(np.mean(gps_err**2)):.3f} m")
    yaw0 = rpy_from_rotation(log.reference[0].T_world_body[:3, :3])[2]
    for name, yaw, sigma in (("no heading prior", 0.0, 1.5), ("heading prior (compass)", yaw0, 0.1)):
        tic = time.perf_counter()
        t_ns, positions, ekf = run_ekf(log, yaw, sigma)
        wall_s = time.perf_counter() - tic
        err = horizontal_errors(log, t_ns, positions)
        print(
            f"  EKF, {name:24s}: horizontal RMS {np.sqrt(np.mean(err**2)):.3f} m, max {err.max():.3f} m, "
            f"GPS accepted {ekf.filter.counters.accepted} / gated {ekf.filter.counters.outliers}, "
            f"{1e6 * wall_s / len(log.imu):.0f} us per IMU sample"
        )


if __name__ == "__main__":
    main()
