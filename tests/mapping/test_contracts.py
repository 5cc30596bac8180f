"""check_vehicle_link accepts a link that keeps every clause of VehicleLink and names the clause a broken one
breaks."""

from __future__ import annotations

import re

import numpy as np
import pytest

from mapping.contracts import LINK_METHODS, VehicleLink, VehicleLinkContractError, check_vehicle_link
from mapping.errors import VehicleError
from mapping.messages import GpsFix, ImuSample, StereoFrame, VelocitySetpoint

DT_NS = 5_000_000


def _imu(t_ns: int) -> ImuSample:
    return ImuSample(t_ns, np.zeros(3), np.array([0.0, 0.0, 9.81]))


class GoodLink:
    """Twenty IMU samples, a GPS fix and a stereo frame per poll, the clock at the last of them."""

    def __init__(self) -> None:
        self.t_ns = 0
        self.sent: list[VelocitySetpoint] = []

    def poll(self):
        batch = []
        for _ in range(20):
            self.t_ns += DT_NS
            batch.append(_imu(self.t_ns))
        image = np.zeros((4, 6), np.uint8)
        batch.insert(-1, StereoFrame(self.t_ns, image, image))
        batch.insert(-1, GpsFix(self.t_ns, 47.0, 8.0, 500.0))
        return batch

    def send(self, setpoint: VelocitySetpoint) -> None:
        if not isinstance(setpoint, VelocitySetpoint):
            raise TypeError("not a VelocitySetpoint")
        self.sent.append(setpoint)

    def time_ns(self) -> int:
        return self.t_ns

    def link_ok(self) -> bool:
        return True

    def landed(self) -> bool:
        return True

    def crashed(self) -> bool:
        return False

    def begin_takeoff(self, altitude_m: float) -> None:
        raise AssertionError("the check must not take off")

    def begin_landing(self) -> None:
        raise AssertionError("the check must not land")

    def end_flight(self) -> None:
        raise AssertionError("the check must not end the flight")


def test_a_link_that_keeps_every_clause_passes_and_gets_hover_setpoints():
    link = GoodLink()
    check_vehicle_link(link, polls=4)
    assert len(link.sent) == 4 and all(np.all(s.velocity_world_mps == 0.0) for s in link.sent)
    assert link.t_ns == 4 * 20 * DT_NS


def test_the_check_knows_every_method_of_the_protocol():
    assert set(LINK_METHODS) == {name for name in vars(VehicleLink) if not name.startswith("_")}


class NoCrashed(GoodLink):
    crashed = None  # an optional method left out: every method is required


class TakeoffWithoutAltitude(GoodLink):
    def begin_takeoff(self) -> None:
        pass


class FlagNotBool(GoodLink):
    def link_ok(self):
        return "yes"


class TimeInSeconds(GoodLink):
    def time_ns(self):
        return self.t_ns * 1e-9


class ClockBackwards(GoodLink):
    def time_ns(self):
        return 10**12 - self.t_ns


class PollsATuple(GoodLink):
    def poll(self):
        return tuple(super().poll())


class PollsNonMessages(GoodLink):
    def poll(self):
        return [*super().poll(), {"t_ns": self.t_ns}]


class OutOfOrderWithinAPoll(GoodLink):
    def poll(self):
        return list(reversed(super().poll()))


class OutOfOrderAcrossPolls(GoodLink):
    def poll(self):
        batch = super().poll()
        if self.t_ns > 20 * DT_NS:
            batch.insert(0, _imu(DT_NS))  # a sample from the first poll's time, again
        return batch


class MessagesFromTheFuture(GoodLink):
    def poll(self):
        return [*super().poll(), _imu(self.t_ns + DT_NS)]


class Silent(GoodLink):
    def poll(self):
        return []


class SendRejectsSetpoints(GoodLink):
    def send(self, setpoint):
        raise ValueError("expected a numpy array")


@pytest.mark.parametrize(
    ("link_type", "clause", "words"),
    [
        (NoCrashed, "methods", "no callable crashed()"),
        (TakeoffWithoutAltitude, "methods", "begin_takeoff() does not take 1 argument"),
        (FlagNotBool, "flags are bool", "link_ok() returned 'yes'"),
        (TimeInSeconds, "time_ns is int", "time_ns() returned 0.0"),
        (ClockBackwards, "time_ns monotonic", "went back"),
        (PollsATuple, "poll returns a list", "returned a tuple"),
        (PollsNonMessages, "poll returns messages", "returned a dict"),
        (OutOfOrderWithinAPoll, "messages in time order", "poll() #1"),
        (OutOfOrderAcrossPolls, "messages in time order", "poll() #2: ImuSample at t_ns=5000000"),
        (MessagesFromTheFuture, "messages not ahead of time_ns", "t_ns=105000000, time_ns() is 100000000"),
        (Silent, "poll advances", "3 polls returned no message"),
        (SendRejectsSetpoints, "send accepts a VelocitySetpoint", "expected a numpy array"),
    ],
)
def test_a_broken_link_is_rejected_naming_the_clause(link_type, clause, words):
    with pytest.raises(VehicleLinkContractError, match=re.escape(words)) as caught:
        check_vehicle_link(link_type())
    assert caught.value.clause == clause
    assert f"{link_type.__name__} breaks {clause!r}" in str(caught.value)
    assert isinstance(caught.value, VehicleError)  # one area: a vehicle that does not do what was asked


def test_without_send_a_link_that_rejects_setpoints_is_not_sent_any():
    check_vehicle_link(SendRejectsSetpoints(), send=False)
