"""Every VehicleLink the runner flies keeps the contract (mapping.contracts.check_vehicle_link): the
in-process simulator, the MAVLink link to a vehicle served in another process, and the runner tests' fakes;
and every estimator it flies on has what StateEstimator names."""

from __future__ import annotations

import contextlib

import pytest

from mapping.contracts import StateEstimator, check_vehicle_link
from mapping.estimator import Estimator
from mapping.messages import NavState
from mission.simulated.sim_process import SimProcess
from mission.simulated.sim_vehicle import SimVehicle
from mission.vehicle.vehicle_link import MavlinkVehicleLink
from sim.simulator import Simulator
from tests.mission.onboard.test_runner import ProtocolOnly
from tests.mission.onboard.test_runner_logic import EstimateOf, KinematicVehicle, OdometryAndFused
from tests.sim.autopilot.testing import light_scenario


@contextlib.contextmanager
def _sim_vehicle(tmp_path):
    with Simulator(light_scenario(camera_px=(64, 48))) as sim:
        yield SimVehicle(sim)


@contextlib.contextmanager
def _protocol_only(tmp_path):
    with _sim_vehicle(tmp_path) as vehicle:
        yield ProtocolOnly(vehicle)


@contextlib.contextmanager
def _kinematic(tmp_path):
    yield KinematicVehicle()


@contextlib.contextmanager
def _mavlink_served(tmp_path):
    with SimProcess(light_scenario(camera_px=(64, 48)), tmp_path, frames_ahead=0) as server:
        with MavlinkVehicleLink.connect(server.vehicle_url, server.camera_url, timeout_s=30.0) as link:
            yield link


@pytest.mark.parametrize(
    "make_link",
    [
        pytest.param(_sim_vehicle, id="SimVehicle", marks=pytest.mark.sim),
        pytest.param(_mavlink_served, id="MavlinkVehicleLink-served", marks=pytest.mark.sim),
        pytest.param(_protocol_only, id="ProtocolOnly-fake", marks=pytest.mark.sim),
        pytest.param(_kinematic, id="KinematicVehicle-fake"),
    ],
)
def test_every_vehicle_link_keeps_the_contract(make_link, tmp_path):
    with make_link(tmp_path) as link:
        check_vehicle_link(link, polls=4)
        batch = link.poll()  # still a working link afterwards, on one clock, not crashed
        assert batch and max(m.t_ns for m in batch) <= link.time_ns()
        assert not link.crashed()


def test_every_estimator_the_runner_flies_on_has_the_state_estimator_members():
    members = {name for name in vars(StateEstimator) if not name.startswith("_")}
    assert members == {"process", "odometry_state"}
    assert isinstance(Estimator.odometry_state, property) and callable(Estimator.process)
    for fake in (EstimateOf(KinematicVehicle()), OdometryAndFused(KinematicVehicle())):
        assert callable(fake.process) and fake.odometry_state is None  # none before the first estimate
        # What the runner relies on: every message in gives the fused state at its time, and an estimator
        # with a separate odometry frame has that frame's state at the same time.
        messages = fake.vehicle.poll()
        assert messages
        for message in messages:
            state = fake.process(message)
            assert isinstance(state, NavState) and state.t_ns == message.t_ns
            assert (fake.odometry_state is None) == isinstance(fake, EstimateOf)
            if fake.odometry_state is not None:
                assert fake.odometry_state.t_ns == message.t_ns
