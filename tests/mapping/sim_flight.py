"""A short simulated flight (IMU, GPS and ground truth at 10 Hz frame times) for the VIO and estimator tests.

No images are rendered: VO comes from :class:`tests.mapping.vo_synthetic.SyntheticVo` on the ground truth.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from mapping.messages import GpsFix, ImuSample, NavState, VelocitySetpoint
from sim.camera import rig_from_config
from sim.scenario import load_scenario
from sim.simulator import Simulator

FRAME_PERIOD_NS = 100_000_000


@dataclass
class Flight:
    rig: object
    imu: list[ImuSample] = field(default_factory=list)
    gps: list[GpsFix] = field(default_factory=list)
    truth: dict[int, NavState] = field(default_factory=dict)  # at frame times
    frame_times_ns: list[int] = field(default_factory=list)
    home: object = None
    imu_config: object = None

    def pose(self, t_ns: int) -> np.ndarray:
        return self.truth[t_ns].T_world_body


@lru_cache(maxsize=4)
def fly(seconds_forward: float = 12.0, seed: int = 3, turn_radps: float = 0.15) -> Flight:
    """1 s on the ground, climb 3 s at 2 m/s, then 5 m/s forward (turning after half of it)."""
    scenario = load_scenario(seed=seed)
    flight = Flight(rig=rig_from_config(scenario.camera), imu_config=scenario.imu)
    with Simulator(scenario, render_stereo=False) as sim:
        flight.home = sim.tangent_plane
        plan = [(1.0, None), (3.0, np.array([0.0, 0.0, 2.0]))]
        plan += [(seconds_forward / 2, np.array([5.0, 0.0, 0.0]))]
        plan += [(seconds_forward / 2, "turn")]
        for duration_s, command in plan:
            for _ in range(round(duration_s / sim.dt_s)):
                if isinstance(command, str):
                    heading = turn_radps * (sim.t_ns * 1e-9 - (4.0 + seconds_forward / 2))
                    sim.set_setpoint(
                        VelocitySetpoint(5.0 * np.array([np.cos(heading), np.sin(heading), 0.0]))
                    )
                elif command is not None:
                    sim.set_setpoint(VelocitySetpoint(command))
                if sim.t_ns % FRAME_PERIOD_NS == 0:
                    flight.truth[sim.t_ns] = sim.ground_truth()
                    flight.frame_times_ns.append(sim.t_ns)
                for message in sim.step():
                    if isinstance(message, ImuSample):
                        flight.imu.append(message)
                    elif isinstance(message, GpsFix):
                        flight.gps.append(message)
    return flight


@dataclass
class FrameTick:
    """Stands in for a StereoFrame where only the time matters (synthetic VO)."""

    t_ns: int
