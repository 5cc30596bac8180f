"""The protocols the onboard loop speaks, and a runnable check of the vehicle one.

* :class:`VehicleLink`: what the mission runner needs of a vehicle (the in-process simulator, a MAVLink
  autopilot with its camera stream, a test fake): sensor messages and time in, velocity setpoints out, the
  link and landed flags, and the flight's phase changes. Every method is required; a link that has nothing
  to do at a phase change says so with a method that does nothing, as documented on each.
* :class:`StateEstimator`: what the runner needs of :class:`mapping.estimator.Estimator`.
* :func:`check_vehicle_link`: runs a link through the clauses of :class:`VehicleLink` (in the manner of
  Gymnasium's ``check_env``) and raises :class:`VehicleLinkContractError` naming the first clause broken.
"""

from __future__ import annotations

import inspect
from typing import Protocol, get_args

import numpy as np

from mapping.errors import VehicleError
from mapping.messages import Message, NavState, VelocitySetpoint

MESSAGE_TYPES = get_args(Message)  # the members of the mapping.messages.Message union


class VehicleLink(Protocol):
    """What the mission runner needs from a vehicle (simulated in-process, or MAVLink).

    Sensing and commanding (every control cycle): :meth:`poll`, :meth:`send`, :meth:`time_ns`,
    :meth:`link_ok`, :meth:`landed`, :meth:`crashed`. Phase changes (once each, from the runner):
    :meth:`begin_takeoff`, :meth:`begin_landing`, :meth:`end_flight`.
    """

    def poll(self) -> list[Message]:
        """Sensor messages since the last call, in time order (``t_ns`` never decreasing, across calls
        too), none later than :meth:`time_ns` afterwards; blocks for at most one control period."""
        ...

    def send(self, setpoint: VelocitySetpoint) -> None:
        """Commands the vehicle (world ENU velocity + yaw); a vehicle that is not flying under setpoints
        (on the ground before :meth:`begin_takeoff`, after :meth:`begin_landing`) ignores it."""
        ...

    def time_ns(self) -> int:
        """The vehicle's clock now, ns, on the clock of the messages; never decreasing."""
        ...

    def link_ok(self) -> bool:
        """Whether the vehicle hears the commands now (False during a link outage)."""
        ...

    def landed(self) -> bool:
        """Whether the vehicle is on the ground (before take-off, after landing, or after a crash)."""
        ...

    def crashed(self) -> bool:
        """Whether the vehicle has crashed (the runner then ends the mission); False when it cannot tell."""
        ...

    def begin_takeoff(self, altitude_m: float) -> None:
        """The take-off phase begins, to ``altitude_m`` above home (a MAVLink vehicle: GUIDED, arm,
        NAV_TAKEOFF). A vehicle flown by its setpoints alone does nothing: the runner's climb setpoints
        take it up."""
        ...

    def begin_landing(self) -> None:
        """The landing phase begins (a MAVLink vehicle: LAND mode, after which it lands and disarms by
        itself). A vehicle flown by its setpoints alone does nothing: the runner's descent setpoints land
        it."""
        ...

    def end_flight(self) -> None:
        """The mission is done: release what the flight held (a MAVLink vehicle: its camera stream).
        :meth:`poll` is not called afterwards. A vehicle that holds nothing does nothing."""
        ...


class StateEstimator(Protocol):
    """What the mission runner needs from the estimator (:class:`mapping.estimator.Estimator`).

    Attributes:
        odometry_state: the latest estimate in the odometry frame (no GPS in it, never jumping; the
            runner's map and planner work in it), or None when the estimator keeps no separate odometry
            frame or has no estimate yet: the runner then uses :meth:`process`'s output for both.
    """

    @property
    def odometry_state(self) -> NavState | None: ...

    def process(self, message: Message) -> NavState | None:
        """Consumes one message (in time order); returns the estimate (body FLU in world ENU) at this
        message's time, or None when the message gives none (e.g. an IMU sample)."""
        ...


LINK_METHODS = {
    "poll": 0,
    "send": 1,
    "time_ns": 0,
    "link_ok": 0,
    "landed": 0,
    "crashed": 0,
    "begin_takeoff": 1,
    "begin_landing": 0,
    "end_flight": 0,
}  # every VehicleLink method and the number of arguments it takes


class VehicleLinkContractError(VehicleError):
    """A vehicle link breaks a clause of :class:`VehicleLink`.

    Attributes:
        clause: the clause broken (``"methods"``, ``"flags are bool"``, ``"time_ns is int"``,
            ``"time_ns monotonic"``, ``"poll returns a list"``, ``"poll returns messages"``,
            ``"messages in time order"``, ``"messages not ahead of time_ns"``, ``"poll advances"``,
            ``"send accepts a VelocitySetpoint"``).
    """

    def __init__(self, link: object, clause: str, detail: str) -> None:
        super().__init__(f"{type(link).__name__} breaks {clause!r}: {detail}", origin="check_vehicle_link()")
        self.clause = clause


def _check_methods(link: object) -> None:
    for name, arity in LINK_METHODS.items():
        method = getattr(link, name, None)
        if not callable(method):
            detail = f"no callable {name}() (every method is required)"
            raise VehicleLinkContractError(link, "methods", detail)
        try:
            inspect.signature(method).bind(*([0.0] * arity))
        except TypeError:
            raise VehicleLinkContractError(
                link, "methods", f"{name}() does not take {arity} argument(s)"
            ) from None
        except ValueError:
            continue  # a builtin without a signature: nothing to check


def _time_ns(link: object, previous_ns: int | None) -> int:
    t_ns = link.time_ns()
    if isinstance(t_ns, bool) or not isinstance(t_ns, int | np.integer):
        raise VehicleLinkContractError(link, "time_ns is int", f"time_ns() returned {t_ns!r}")
    if previous_ns is not None and t_ns < previous_ns:
        raise VehicleLinkContractError(
            link, "time_ns monotonic", f"time_ns() went back from {previous_ns} to {int(t_ns)}"
        )
    return int(t_ns)


def _check_flags(link: object) -> None:
    for name in ("link_ok", "landed", "crashed"):
        value = getattr(link, name)()
        if not isinstance(value, bool | np.bool_):
            raise VehicleLinkContractError(link, "flags are bool", f"{name}() returned {value!r}")


def _check_batch(link: object, batch: object, index: int, last_ns: int | None) -> int | None:
    """Checks one poll's messages; returns the newest ``t_ns`` seen so far."""
    if not isinstance(batch, list):
        raise VehicleLinkContractError(
            link, "poll returns a list", f"poll() #{index} returned a {type(batch).__name__}"
        )
    for message in batch:
        if not isinstance(message, MESSAGE_TYPES):
            raise VehicleLinkContractError(
                link,
                "poll returns messages",
                f"poll() #{index} returned a {type(message).__name__}, not one of "
                + ", ".join(t.__name__ for t in MESSAGE_TYPES),
            )
        if last_ns is not None and message.t_ns < last_ns:
            raise VehicleLinkContractError(
                link,
                "messages in time order",
                f"poll() #{index}: {type(message).__name__} at t_ns={message.t_ns} after t_ns={last_ns}",
            )
        last_ns = message.t_ns
    return last_ns


def check_vehicle_link(link: VehicleLink, polls: int = 3, send: bool = True) -> None:
    """Runs ``link`` through the clauses of :class:`VehicleLink`; returns None when it keeps them all.

    It checks that every method exists and takes its arguments; that the flags are bools; that
    ``time_ns()`` is an int and never decreases; that each of ``polls`` polls returns a list of messages
    (:data:`MESSAGE_TYPES`), in time order within and across polls, none later than ``time_ns()`` after
    it; that the polls together advance the clock or return messages; and, with ``send``, that a hover
    setpoint (zero velocity, then zero velocity with a yaw target) is accepted between polls. It never
    calls the phase methods (``begin_takeoff`` arms and takes off a MAVLink vehicle; ``end_flight`` ends
    its stream), so it is safe on a vehicle on the ground.

    Args:
        link: the vehicle link, ready to poll.
        polls: how many control cycles to run (each blocks up to one control period).
        send: whether to send the hover setpoints.

    Raises:
        VehicleLinkContractError: the first clause broken, named in ``clause`` and in the message.
    """
    _check_methods(link)
    _check_flags(link)
    start_ns = now_ns = _time_ns(link, None)
    last_ns: int | None = None
    received = 0
    hover = (VelocitySetpoint(np.zeros(3)), VelocitySetpoint(np.zeros(3), yaw_rad=0.0))
    for index in range(1, polls + 1):
        batch = link.poll()
        last_ns = _check_batch(link, batch, index, last_ns)
        received += len(batch)
        now_ns = _time_ns(link, now_ns)
        if last_ns is not None and last_ns > now_ns:
            raise VehicleLinkContractError(
                link,
                "messages not ahead of time_ns",
                f"poll() #{index} returned a message at t_ns={last_ns}, time_ns() is {now_ns}",
            )
        _check_flags(link)
        if send:
            setpoint = hover[index % 2]
            try:
                link.send(setpoint)
            except Exception as error:  # any exception breaks the clause; report it, not a traceback
                raise VehicleLinkContractError(
                    link, "send accepts a VelocitySetpoint", f"send({setpoint!r}) raised {error!r}"
                ) from error
    if polls > 0 and received == 0 and now_ns == start_ns:
        raise VehicleLinkContractError(
            link, "poll advances", f"{polls} polls returned no message and time_ns() stayed at {now_ns}"
        )
