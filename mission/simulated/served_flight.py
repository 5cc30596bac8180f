"""A simulated vehicle served by another process (``sylvan sim serve --camera``), seen by the companion.

:func:`open_simulation` gives ``sylvan fly`` either the in-process :class:`sim.simulator.Simulator` or a
:class:`ServedFlight`, which has the attributes the flight and its report read from a simulator: the
vehicle link (:class:`mission.vehicle.vehicle_link.MavlinkVehicleLink`), the rig (``camera.rig``, from the
camera stream's calibration), the home tangent plane, and for the pre-flight check and the report only a
local copy of the served world (``world``), the ground truth (``ground_truth()``), ``collisions``,
``crashed`` and ``t_s``, which come from the truth the simulated camera stream attaches to each frame.

With ``pipeline_folder`` :func:`open_simulation` starts the served vehicle itself, in a child process
(:class:`mission.simulated.sim_process.SimProcess`, one frame of lockstep latency), and the
:class:`ServedFlight` stops it when closed.

The served scenario (sent in the camera stream's HELLO) must be the one the flight was planned on, camera
aside (its size is the server's): a different world or seed is an error before take-off.
"""

from __future__ import annotations

from pathlib import Path

from mapping.frames import LocalTangentPlane
from mapping.messages import Collision, NavState
from mission.simulated.sim_process import SimProcess
from mission.vehicle.vehicle_link import MavlinkVehicleLink
from sim.scenario import Scenario
from sim.simulator import Simulator
from sim.world import World


class ServedFlight:
    """The served vehicle's link plus what the report needs (see the module docstring); ``with`` closes it.

    Args:
        scenario: the scenario the flight was planned on (checked against the served one).
        link: the connected vehicle link.

    Raises:
        ValueError: the server sent no scenario, or a different world, vehicle or seed.
    """

    def __init__(self, scenario: Scenario, link: MavlinkVehicleLink) -> None:
        served = link.camera.scenario
        if served is None:
            raise ValueError(f"the camera stream {link.camera.url} sent no scenario: not a simulated vehicle")
        served = Scenario.model_validate(served)
        mine, theirs = scenario.model_dump(mode="json"), served.model_dump(mode="json")
        different = sorted(k for k in mine if k != "camera" and mine[k] != theirs[k])
        if different:
            raise ValueError(
                f"the served vehicle's scenario differs in {', '.join(different)} (served seed "
                f"{served.seed}, planned seed {scenario.seed}): fly with the --world and --seed given to "
                "`sylvan sim serve`"
            )
        self.scenario = served
        self.link = link
        self.camera = link.camera
        home = served.world.home
        self.tangent_plane = LocalTangentPlane(home.lat_deg, home.lon_deg, home.alt_m)
        self.world = World.build(served.world, served.seed)
        self.process: SimProcess | None = None  # the child serving the vehicle, when this flight started it
        self.served_summary: dict = {}  # that child's exit summary, once closed

    @classmethod
    def connect(
        cls, scenario: Scenario, vehicle_url: str, camera_url: str, timeout_s: float = 10.0
    ) -> ServedFlight:
        """Connects to the served vehicle and its camera.

        Raises:
            ValueError: a URL missing, or a different served scenario.
            VehicleError, CameraStreamError: the vehicle or the camera did not answer.
        """
        if not vehicle_url or not camera_url:
            raise ValueError("flying through MAVLink needs both the vehicle URL and the camera URL")
        link = MavlinkVehicleLink.connect(vehicle_url, camera_url, timeout_s)
        try:
            return cls(scenario, link)
        except BaseException:
            link.close()
            raise

    def close(self) -> None:
        self.link.close()
        self.world.close()
        if self.process is not None:
            self.served_summary = self.process.stop()
            self.process = None

    def __enter__(self) -> ServedFlight:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ----------------------------------------------------------------------------- report only
    def ground_truth(self) -> NavState | None:
        return self.link.truth_state()

    @property
    def collisions(self) -> list[Collision]:
        return self.link.collisions

    @property
    def crashed(self) -> bool:
        return self.link.crashed_truth

    @property
    def t_s(self) -> float:
        return self.link.t_s


def open_simulation(
    scenario: Scenario,
    vehicle_url: str | None = None,
    camera_url: str | None = None,
    pipeline_folder: str | Path | None = None,
) -> Simulator | ServedFlight:
    """The in-process simulator, the vehicle served at ``vehicle_url`` / ``camera_url`` when given, or with
    ``pipeline_folder`` one served by a child process started now (its log and summary in that folder).

    Raises:
        ValueError: ``pipeline_folder`` together with URLs, or see :meth:`ServedFlight.connect`.
        SimProcessError: the child did not start.
    """
    if pipeline_folder is not None:
        if vehicle_url is not None or camera_url is not None:
            raise ValueError("a pipelined flight serves its own vehicle: not with a vehicle or camera URL")
        process = SimProcess(scenario, pipeline_folder)
        try:
            flight = ServedFlight.connect(scenario, *process.urls)
        except BaseException:
            process.stop()
            raise
        flight.process = process
        return flight
    if vehicle_url is None and camera_url is None:
        return Simulator(scenario)
    return ServedFlight.connect(scenario, vehicle_url, camera_url)
