"""IMU preintegration on real EuRoC V1_02: position error of a 1 s prediction from ground-truth states.

With the ground-truth biases (target: median <= 4 cm) and with zero biases (~17 cm), plus the cost of one
preintegration step. Needs ../shared/data/euroc-v102-imu-gt.

    .venv/bin/python bench/imu_preintegration.py [--horizon-s 1.0]
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import numpy as np

from mapping.datasets.euroc import EurocDataset
from mapping.imu_preintegration import (
    EUROC_IMU_NOISE,
    make_bias,
    make_combined_params,
    nav_state_to_gtsam,
    preintegrate_arrays,
)
from mapping.paths import shared_data_dir


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--horizon-s", type=float, default=1.0)
    args = parser.parse_args()
    dataset = EurocDataset(shared_data_dir() / "euroc-v102-imu-gt")
    t_ns, gyro, accel = dataset.imu_arrays()
    states = dataset.ground_truth()
    gt_t = np.array([s.t_ns for s in states])
    params = make_combined_params(EUROC_IMU_NOISE)
    horizon_ns = round(args.horizon_s * 1e9)
    errors: dict[str, list[float]] = {"ground-truth biases": [], "zero biases": []}
    step_times = []
    for index in range(0, len(states), 5):
        start = states[index]
        if start.t_ns < t_ns[0]:
            continue
        end_index = int(np.searchsorted(gt_t, start.t_ns + horizon_ns))
        if end_index >= len(states) or gt_t[end_index] > t_ns[-1]:
            break
        end = states[end_index]
        for name, bias in (
            ("ground-truth biases", make_bias(start.gyro_bias_radps, start.accel_bias_mps2)),
            ("zero biases", make_bias()),
        ):
            tic = time.perf_counter()
            integrator = preintegrate_arrays(params, t_ns, gyro, accel, start.t_ns, end.t_ns, bias)
            step_times.append((time.perf_counter() - tic) / max(integrator.counters.accepted, 1))
            predicted = integrator.predict(nav_state_to_gtsam(start.T_world_body, start.velocity_world_mps))
            errors[name].append(float(np.linalg.norm(predicted.position() - end.position_world_m)))
    print(f"machine: {platform.processor() or platform.machine()}, python {platform.python_version()}")
    print(f"EuRoC V1_02, {len(errors['zero biases'])} windows of {args.horizon_s:.1f} s")
    for name, values in errors.items():
        print(
            f"  {name:20s}: position error median {100 * statistics.median(values):.1f} cm, "
            f"p90 {100 * float(np.percentile(values, 90)):.1f} cm"
        )
    print(f"  cost per IMU sample (wrapper + gtsam): {1e6 * statistics.median(step_times):.1f} us (median)")


if __name__ == "__main__":
    main()
