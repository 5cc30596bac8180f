"""How far the EuRoC MH_01 clip's ground truth runs off its IMU's clock, from the IMU alone (no estimator).

The ground truth (``groundtruth_tum.txt``: OpenVINS' conversion of EuRoC's ``state_groundtruth_estimate0``)
takes its positions from a Leica laser tracker and its orientation from a fusion with the IMU, each on its
own clock. Two checks against the 200 Hz IMU, each over a ``--max-ms`` grid of shifts in 0.5 ms steps:

- orientation: the ground truth's body rates (finite differences of its quaternions) against the gyro;
- position: its acceleration (the second derivative of its positions, Savitzky-Golay, ``--window`` samples)
  against the accelerometer's specific force rotated into the world, less gravity, smoothed alike.

It prints, for each, the shift ``d`` with the least rms residual: the ground-truth sample stamped ``t + d``
matches the IMU at ``t`` (positive: the ground truth's stamps run late). ``bench/slam_peers.py`` reports
every system's ATE at the shift that fits it best as well as at none.

    .venv/bin/python bench/ground_truth_clock.py [--window 41] [--max-ms 20]
"""

from __future__ import annotations

import argparse

import numpy as np
from scipy.signal import savgol_filter
from scipy.spatial.transform import Rotation

from mapping.datasets import open_dataset
from mapping.imu_preintegration import GRAVITY_MPS2
from mapping.paths import shared_data_dir


def best_shift(t_s: np.ndarray, reference: np.ndarray, imu_t_s: np.ndarray, imu: np.ndarray, shifts_s):
    """(shift s, its rms, the rms at no shift) of the shift minimising the rms of ``reference`` (at
    ``t_s + shift``) against ``imu`` (at ``t_s``), both (N, 3); the residual's mean is taken out (a constant
    bias is not a clock error)."""
    at_imu = np.stack([np.interp(t_s, imu_t_s, imu[:, k]) for k in range(3)], axis=1)

    def rms(shift: float) -> float:
        shifted = np.stack([np.interp(t_s + shift, t_s, reference[:, k]) for k in range(3)], axis=1)
        residual = shifted - at_imu
        residual -= residual.mean(axis=0)
        return float(np.sqrt(np.mean(np.sum(residual**2, axis=1))))

    best = min(shifts_s, key=rms)
    return float(best), rms(best), rms(0.0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--window", type=int, default=41, help="Savitzky-Golay window, ground-truth samples")
    parser.add_argument("--max-ms", type=float, default=20.0)
    args = parser.parse_args()
    path = shared_data_dir() / "euroc-mh01-7s"
    dataset = open_dataset(path, ground_truth_tum=path / "groundtruth_tum.txt")
    truth = dataset.ground_truth()
    t_s = np.array([s.t_ns for s in truth]) * 1e-9
    R_world_body = Rotation.from_matrix(np.array([s.T_world_body[:3, :3] for s in truth]))
    imu_t_ns, gyro, accel = dataset.imu_arrays()
    imu_t_s = imu_t_ns * 1e-9
    shifts = np.round(np.arange(-args.max_ms, args.max_ms + 0.25, 0.5), 1) * 1e-3
    keep = slice(args.window, -args.window)  # the ends, where the filters and the shifts run short

    rates = (R_world_body[:-1].inv() * R_world_body[1:]).as_rotvec() / np.diff(t_s)[:, None]
    mid_s = 0.5 * (t_s[:-1] + t_s[1:])
    shift, rms, at_zero = best_shift(mid_s[keep], rates[keep], imu_t_s, gyro, shifts)
    print(f"orientation vs gyro: best shift {1e3 * shift:+.1f} ms, rms {rms:.4f} rad/s (0 ms: {at_zero:.4f})")

    dt_s = float(np.median(np.diff(t_s)))
    position = np.array([s.T_world_body[:3, 3] for s in truth])
    acceleration = savgol_filter(position, args.window, 3, deriv=2, delta=dt_s, axis=0)
    at_truth = np.stack([np.interp(t_s, imu_t_s, accel[:, k]) for k in range(3)], axis=1)
    imu_world = savgol_filter(R_world_body.apply(at_truth) - [0.0, 0.0, GRAVITY_MPS2], args.window, 3, axis=0)
    shift, rms, at_zero = best_shift(t_s[keep], acceleration[keep], t_s, imu_world, shifts)
    print(f"position vs accel: best shift {1e3 * shift:+.1f} ms, rms {rms:.4f} m/s^2 (0 ms: {at_zero:.4f})")


if __name__ == "__main__":
    main()
