"""Writes a simulated run in the EuRoC folder layout so it replays through the same readers as real data."""

from __future__ import annotations

from pathlib import Path

from mapping.datasets.euroc_writer import EurocWriter
from mapping.messages import GpsFix, ImuSample, Message, StereoFrame
from sim.simulator import Simulator


def imu_noise_figures(simulator: Simulator) -> dict[str, float]:
    """The IMU noise parameters in EuRoC ``imu0/sensor.yaml`` naming."""
    config = simulator.scenario.imu
    return {
        "rate_hz": config.rate_hz,
        "gyroscope_noise_density": config.gyroscope_noise_density,
        "gyroscope_random_walk": config.gyroscope_random_walk,
        "accelerometer_noise_density": config.accelerometer_noise_density,
        "accelerometer_random_walk": config.accelerometer_random_walk,
    }


class Recorder:
    """Records the sensor messages and 200 Hz ground truth of a simulator into a EuRoC-layout folder.

    Args:
        simulator: the running simulator (its camera's rig becomes the cam sensor.yaml files).
        root: output folder; ``mav0/`` is created inside it.
        ground_truth_images: also write per-frame ground-truth depth and segmentation (large).
    """

    def __init__(self, simulator: Simulator, root: str | Path, ground_truth_images: bool = False) -> None:
        self.simulator = simulator
        self.ground_truth_images = ground_truth_images
        rig = simulator.camera.rig if simulator.camera is not None else None
        self.writer = EurocWriter(Path(root), rig, imu_noise=imu_noise_figures(simulator), gps=True)
        self.counts = {"frames": 0, "imu": 0, "gps": 0}

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def write(self, messages: list[Message]) -> None:
        """Writes the messages of one simulator step, plus the ground truth at that step's start."""
        for message in messages:
            if isinstance(message, StereoFrame):
                if not self.ground_truth_images:
                    message = StereoFrame(message.t_ns, message.image_left, message.image_right)
                self.writer.write_frame(message)
                self.counts["frames"] += 1
            elif isinstance(message, ImuSample):
                self.writer.write_imu(message)
                self.counts["imu"] += 1
            elif isinstance(message, GpsFix):
                self.writer.write_gps(message)
                self.counts["gps"] += 1

    def write_ground_truth(self) -> None:
        self.writer.write_ground_truth(self.simulator.ground_truth())

    def close(self) -> None:
        self.writer.close()
