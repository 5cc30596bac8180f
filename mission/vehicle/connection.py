"""The ground-station end of a MAVLink connection to one vehicle, and the vehicle errors.

:func:`open_link` opens a URL, a :class:`mission.vehicle.mavlink_io.MavlinkIo` runs it, and
:class:`Connection` keeps what one vehicle (one system id) says: its identity, its latest message of each
type, subscriptions that miss nothing, its STATUSTEXT lines, and COMMAND_LONG with retries until the ack.
Every wait has a deadline and ends early, with :class:`VehicleLinkError`, when the vehicle's heartbeat is
lost. The capabilities of :class:`mission.vehicle.vehicle.Vehicle` (telemetry, action, offboard, mission,
RC) all talk through one :class:`Connection`.

Every byte goes through pymavlink's ``mavutil`` (:mod:`mission.vehicle.mavlink_io`). URLs are mavutil's:

* ``udpin:HOST:PORT`` / ``udp:HOST:PORT``: listen (the vehicle sends to us, as SITL ``--out`` or a radio
  bridge), ``udpout:HOST:PORT``: send to a vehicle that listens;
* ``tcp:HOST:PORT``: connect (ArduPilot SITL's SERIAL0 is ``tcp:127.0.0.1:5760``), ``tcpin:`` listen;
* a serial device, ``/dev/ttyACM0`` or ``/dev/ttyUSB0,57600`` (baud after a comma or as ``baud=``).
"""

from __future__ import annotations

import errno
import logging
import os
import queue
import threading
import time
from collections import deque
from collections.abc import Callable

from mapping.cli_args import parse_address
from mapping.errors import ConfigError, VehicleError
from mission.vehicle.mavlink_io import MavlinkIo, mavlink, mavutil

log = logging.getLogger(__name__)

NETWORK_SCHEMES = ("udp", "udpin", "udpout", "tcp", "tcpin")


class VehicleLinkError(VehicleError):
    """The link cannot be opened, or the vehicle's heartbeat was lost."""


class VehicleTimeoutError(VehicleError, TimeoutError):
    """The vehicle did not answer before the deadline; the message says what was awaited."""


class CommandRejectedError(VehicleError):
    """The vehicle answered a command with something other than MAV_RESULT_ACCEPTED.

    As MAVSDK's ``ActionError(result, "arm()")``, the error carries the result and what was refused.

    Attributes:
        origin: the command refused (the MAV_CMD name, or the mission step such as ``"mission upload"``).
        result: the MAV_RESULT (or MAV_MISSION_RESULT) name.
        result_code: its number, when the vehicle sent one.
        reasons: STATUSTEXT lines the vehicle gave with the refusal (e.g. ArduPilot's ``PreArm:`` texts).
    """

    def __init__(
        self, command: str, result: str, reasons: list[str] | None = None, result_code: int | None = None
    ) -> None:
        self.result, self.result_code, self.reasons = result, result_code, list(reasons or [])
        detail = f": {'; '.join(self.reasons)}" if self.reasons else ""
        super().__init__(f"refused by the vehicle ({result}){detail}", origin=command)


class ArmingError(CommandRejectedError):
    """Arming was refused; ``reasons`` holds the pre-arm failures the vehicle reported."""


def command_name(command: int) -> str:
    entry = mavlink.enums["MAV_CMD"].get(command)
    return entry.name if entry is not None else f"MAV_CMD {command}"


def result_name(result: int) -> str:
    entry = mavlink.enums["MAV_RESULT"].get(result)
    return entry.name if entry is not None else f"MAV_RESULT {result}"


def open_link(url: str, source_system: int = 255, source_component: int = 190, baud: int = 57600):
    """Opens a mavutil connection; errors name the URL and the cause.

    Raises:
        VehicleLinkError: unknown URL form, port in use, connection refused, device missing.
    """
    if not isinstance(url, str) or not url:
        raise VehicleLinkError(f"vehicle URL must be a non-empty string, got {url!r}")
    is_network = url.startswith(tuple(f"{scheme}:" for scheme in NETWORK_SCHEMES))
    if not is_network and (":" in url.split(",")[0] and not url.startswith(("/", "COM"))):
        raise VehicleLinkError(
            f"vehicle URL {url!r}: use udp:, udpin:, udpout:, tcp:, tcpin: or a serial device"
        )
    if is_network:
        try:
            parse_address(url, NETWORK_SCHEMES, "tcp:127.0.0.1:5760")
        except ConfigError as error:
            raise VehicleLinkError(f"vehicle URL {url!r}: expected SCHEME:HOST:PORT ({error})") from None
    elif not os.path.exists(url.split(",")[0]):
        raise VehicleLinkError(f"serial device {url.split(',')[0]} does not exist")
    try:
        conn = mavutil.mavlink_connection(
            url,
            baud=baud,
            source_system=source_system,
            source_component=source_component,
            dialect="ardupilotmega",
            retries=1,
            autoreconnect=False,
        )
    except OSError as error:
        reason = (
            "address already in use" if error.errno == errno.EADDRINUSE else (error.strerror or str(error))
        )
        raise VehicleLinkError(f"cannot open vehicle link {url}: {reason}") from None
    except Exception as error:  # pyserial and mavutil raise their own types
        raise VehicleLinkError(f"cannot open vehicle link {url}: {error}") from None
    conn.mav.robust_parsing = True
    return conn


class Connection:
    """One vehicle's end of a running :class:`MavlinkIo`: its identity, latest messages, waits and commands.

    Messages from other system ids, GCS heartbeats and messages addressed to another ground station are
    dropped. Build with :meth:`open`.

    Args:
        conn: an open mavutil connection (see :func:`open_link`).
        target_system: the vehicle's system id; None takes the first autopilot heartbeat's.
        target_component: the vehicle's component id (replaced by the heartbeat's when ``target_system``
            is None).
        heartbeat_timeout_s: vehicle heartbeat silence, wall seconds, after which the link counts as lost.
    """

    def __init__(
        self, conn, target_system: int | None, target_component: int, heartbeat_timeout_s: float
    ) -> None:
        self.target_system = target_system
        self.target_component = target_component
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self.ignored_other_system = 0
        self._cond = threading.Condition()
        self._latest: dict[str, object] = {}
        self._received_wall_s: dict[str, float] = {}
        self._acks: dict[int, list] = {}
        self._statustexts: deque[tuple[float, int, str]] = deque(maxlen=200)
        self._subscribers: list[tuple[frozenset[str], queue.Queue]] = []
        self._source_system = conn.mav.srcSystem
        self.io = MavlinkIo(conn, self._on_message)

    @classmethod
    def open(
        cls,
        url: str,
        timeout_s: float = 10.0,
        target_system: int | None = None,
        source_system: int = 255,
        source_component: int = 190,
        heartbeat_timeout_s: float = 3.0,
        signing_key: bytes | None = None,
        baud: int = 57600,
    ) -> Connection:
        """Opens ``url`` and waits for a vehicle heartbeat (of ``target_system`` when given).

        Args:
            url: a mavutil URL (see the module docstring).
            timeout_s: wall seconds for the link to open and the first heartbeat to arrive.
            target_system: the vehicle's system id (None: the first autopilot heard).
            source_system, source_component: our own MAVLink identity.
            heartbeat_timeout_s: see the class.
            signing_key: 32-byte MAVLink 2 signing key; outgoing messages are then signed.
            baud: serial baud rate.

        Raises:
            VehicleLinkError: the URL cannot be opened (port in use, refused, no such device).
            VehicleTimeoutError: no vehicle heartbeat within ``timeout_s``.
            ValueError: ``signing_key`` is not 32 bytes.
        """
        deadline = time.monotonic() + timeout_s
        while True:  # a TCP vehicle that is still starting refuses: retry until the deadline
            try:
                conn = open_link(url, source_system, source_component, baud)
                break
            except VehicleLinkError as error:
                if "refused" not in str(error).lower() or time.monotonic() + 0.5 > deadline:
                    raise
                time.sleep(0.5)
        if signing_key is not None:
            if len(signing_key) != 32:
                conn.close()
                raise ValueError(f"signing_key must be 32 bytes, got {len(signing_key)}")
            conn.setup_signing(bytes(signing_key), sign_outgoing=True, allow_unsigned_callback=None)
        connection = cls(conn, target_system, 1, heartbeat_timeout_s)
        try:
            connection.wait(
                lambda: "HEARTBEAT" in connection._latest,
                max(deadline - time.monotonic(), 0.1),
                f"HEARTBEAT from a vehicle on {url}",
            )
        except VehicleError:
            connection.close()
            raise
        return connection

    def close(self) -> None:
        self.io.close()

    # ------------------------------------------------------------------------------------- receive
    def _on_message(self, msg) -> None:
        kind = msg.get_type()
        source = msg.get_srcSystem()
        if self.target_system is None:
            if (
                kind != "HEARTBEAT"
                or msg.type == mavlink.MAV_TYPE_GCS
                or msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID
            ):
                return
            self.target_system, self.target_component = source, msg.get_srcComponent()
        if source != self.target_system:
            self.ignored_other_system += 1
            return
        if kind == "HEARTBEAT" and msg.type == mavlink.MAV_TYPE_GCS:
            return  # another ground station borrowing the system id
        target = getattr(msg, "target_system", 0)
        if target not in (0, self._source_system):
            return  # addressed to another ground station
        now = time.monotonic()
        with self._cond:
            if kind == "COMMAND_ACK":
                entry = self._acks.setdefault(msg.command, [None, 0])
                entry[0], entry[1] = msg.result, entry[1] + 1
            elif kind == "STATUSTEXT":
                text = msg.text if isinstance(msg.text, str) else msg.text.decode(errors="replace")
                self._statustexts.append((now, msg.severity, text.rstrip("\x00")))
                log.info("vehicle: %s", text)
            for kinds, subscriber in self._subscribers:
                if kind in kinds:
                    try:
                        subscriber.put_nowait(msg)
                    except queue.Full:
                        self.io.counters["subscriber_overflow"] += 1
            self._latest[kind] = msg
            self._received_wall_s[kind] = now
            self._cond.notify_all()

    def wait(self, predicate: Callable[[], object], timeout_s: float, what: str):
        """Waits until ``predicate()`` is truthy and returns its value.

        The predicate runs under the connection's lock, so it sees a consistent set of latest messages
        (it may call :meth:`message`).

        Raises:
            VehicleTimeoutError: not within ``timeout_s`` wall seconds; the message names ``what``.
            VehicleLinkError: the vehicle's heartbeat was lost while waiting.
        """
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                value = predicate()
                if value:
                    return value
                now = time.monotonic()
                if now >= deadline:
                    who = f"system {self.target_system}" if self.target_system is not None else "the vehicle"
                    raise VehicleTimeoutError(f"no {what} from {who} within {timeout_s:.1f} s")
                age = self.heartbeat_age_s
                if age is not None and age > self.heartbeat_timeout_s:
                    raise VehicleLinkError(
                        f"heartbeat of system {self.target_system} lost ({age:.1f} s silent) "
                        f"while waiting for {what}"
                    )
                self._cond.wait(min(0.1, deadline - now))

    def subscribe(self, *kinds: str, maxsize: int = 100_000) -> queue.Queue:
        """A queue that receives every message of these types from the vehicle, in arrival order.

        Unlike :meth:`message`, which keeps only the latest, nothing is skipped (a VIO needs every
        HIGHRES_IMU). A full queue drops new messages and counts them in ``link.counters``.
        """
        subscriber: queue.Queue = queue.Queue(maxsize)
        with self._cond:
            self._subscribers.append((frozenset(kinds), subscriber))
        return subscriber

    def message(self, name: str):
        """The latest message of that type from the vehicle, or None."""
        with self._cond:
            return self._latest.get(name)

    def wait_message(self, name: str, timeout_s: float = 3.0, newer_than_s: float | None = None):
        """Waits for a message of type ``name`` received after wall time ``newer_than_s`` (default: now)."""
        since = time.monotonic() if newer_than_s is None else newer_than_s
        self.wait(lambda: self._received_wall_s.get(name, -1.0) > since, timeout_s, name)
        return self.message(name)

    def statustexts(self, since_s: float = 0.0) -> list[str]:
        """STATUSTEXT lines received after wall time ``since_s`` (time.monotonic)."""
        with self._cond:
            return [text for t, _, text in self._statustexts if t >= since_s]

    # ---------------------------------------------------------------------------------- link state
    @property
    def source(self) -> tuple[int, int]:
        """Our own MAVLink identity: (system, component)."""
        mav = self.io.conn.mav
        return int(mav.srcSystem), int(mav.srcComponent)

    @property
    def messages_sent(self) -> int:
        """MAVLink messages sent to the link so far (our heartbeats included)."""
        return self.io.sent

    @property
    def heartbeat_age_s(self) -> float | None:
        """Wall seconds since the vehicle's last heartbeat (None before the first)."""
        t = self._received_wall_s.get("HEARTBEAT")
        return None if t is None else time.monotonic() - t

    @property
    def link_ok(self) -> bool:
        """The vehicle's heartbeat arrived within ``heartbeat_timeout_s``."""
        age = self.heartbeat_age_s
        return age is not None and age <= self.heartbeat_timeout_s

    def set_gcs_heartbeat(self, enabled: bool) -> None:
        """Starts or stops our GCS heartbeat (stopping it exercises the vehicle's GCS failsafe)."""
        self.io.heartbeat_enabled = enabled

    # -------------------------------------------------------------------------------------- send
    def send_to_vehicle(self, name: str, **fields) -> None:
        """Sends one message addressed to the vehicle (its target system and component filled in)."""
        self.io.send(name, target_system=self.target_system, target_component=self.target_component, **fields)

    def command_long(
        self, command: int, params: list[float] | tuple = (), timeout_s: float = 1.0, retries: int = 3
    ) -> int:
        """Sends COMMAND_LONG until its COMMAND_ACK arrives (``retries`` tries, ``confirmation`` counting up).

        Args:
            command: the MAV_CMD.
            params: up to 7 parameters (the rest are 0).
            timeout_s: wall seconds each try waits for the ack.
            retries: tries before giving up.

        Returns:
            the MAV_RESULT value of the ack.

        Raises:
            VehicleTimeoutError: no ack after all tries (``origin``: the MAV_CMD name).
        """
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        with self._cond:
            seen = self._acks.get(command, [None, 0])[1]

        def answered():
            entry = self._acks.get(command)
            return entry is not None and entry[1] > seen and entry[0] != mavlink.MAV_RESULT_IN_PROGRESS

        for attempt in range(max(1, retries)):
            self.send_to_vehicle(
                "COMMAND_LONG",
                command=command,
                confirmation=attempt,
                param1=p[0],
                param2=p[1],
                param3=p[2],
                param4=p[3],
                param5=p[4],
                param6=p[5],
                param7=p[6],
            )
            try:
                self.wait(answered, timeout_s, f"COMMAND_ACK for {command_name(command)}")
                with self._cond:
                    return self._acks[command][0]
            except VehicleTimeoutError:
                log.debug("%s: no ack (try %d of %d)", command_name(command), attempt + 1, retries)
        raise VehicleTimeoutError(
            f"no COMMAND_ACK for {command_name(command)} from system {self.target_system} "
            f"after {retries} tries of {timeout_s:.1f} s",
            origin=command_name(command),
        )

    def command_ok(self, command: int, params=(), timeout_s: float = 1.0, retries: int = 3) -> None:
        """:meth:`command_long` that must be accepted.

        Raises:
            CommandRejectedError: any other MAV_RESULT, with the STATUSTEXT lines that came with it.
            VehicleTimeoutError: no ack after all tries.
        """
        since = time.monotonic()
        result = self.command_long(command, params, timeout_s, retries)
        if result != mavlink.MAV_RESULT_ACCEPTED:
            time.sleep(0.1)  # STATUSTEXT explaining a refusal may trail the ack
            raise CommandRejectedError(
                command_name(command), result_name(result), self.statustexts(since), result_code=result
            )
