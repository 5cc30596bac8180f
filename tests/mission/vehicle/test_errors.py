"""The vehicle errors: one root (mapping.errors.VehicleError), the built-in a caller expects, what failed."""

from __future__ import annotations

import pytest

from mapping.errors import SylvanError, VehicleError
from mission.vehicle.connection import (
    ArmingError,
    CommandRejectedError,
    VehicleLinkError,
    VehicleTimeoutError,
    command_name,
    result_name,
)
from mission.vehicle.mavlink_io import mavlink


@pytest.mark.parametrize("kind", [VehicleLinkError, VehicleTimeoutError, CommandRejectedError, ArmingError])
def test_every_vehicle_error_is_a_sylvan_vehicle_error(kind):
    assert issubclass(kind, VehicleError) and issubclass(kind, SylvanError) and issubclass(kind, RuntimeError)


def test_a_timeout_is_also_a_builtin_timeout():
    with pytest.raises(TimeoutError, match="no COMMAND_ACK"):
        raise VehicleTimeoutError("no COMMAND_ACK for MAV_CMD_NAV_TAKEOFF from system 1")


def test_a_refusal_carries_the_result_and_the_command_as_origin():
    command = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
    error = ArmingError(
        command_name(command),
        result_name(mavlink.MAV_RESULT_DENIED),
        ["PreArm: Compass not calibrated"],
        result_code=mavlink.MAV_RESULT_DENIED,
    )
    assert error.origin == "MAV_CMD_COMPONENT_ARM_DISARM"
    assert error.result == "MAV_RESULT_DENIED" and error.result_code == mavlink.MAV_RESULT_DENIED
    assert error.reasons == ["PreArm: Compass not calibrated"]
    assert str(error) == (
        "refused by the vehicle (MAV_RESULT_DENIED): PreArm: Compass not calibrated "
        "[MAV_CMD_COMPONENT_ARM_DISARM]"
    )
    assert isinstance(error, CommandRejectedError)


def test_unknown_commands_and_results_are_named_by_number():
    assert command_name(60_000) == "MAV_CMD 60000"
    assert result_name(250) == "MAV_RESULT 250"
