"""The simulated stereo camera's server end: frames to one companion client over TCP, in lockstep.

:class:`CameraStreamServer` is the camera channel of :class:`sim.autopilot.server.SimAutopilot`; it speaks
the format of :mod:`mapping.camera_wire` to the companion's
:class:`mission.vehicle.camera_client.CameraStreamClient`.

Lockstep: with ``lockstep`` the server does not step the simulation past frame ``k + frames_ahead`` until it
has consumed the acknowledgement of frame ``k`` (``frames_ahead=0``: the vehicle waits at each frame until
the client is done with it, so the command computed on a frame takes effect right after it, as in the
in-process loop; N >= 1: the simulation runs on to frame ``k + N`` meanwhile, a fixed N-frame latency as a
real camera pipeline has). Acknowledgements are queued as they arrive and consumed one at a time by
:meth:`CameraStreamServer.must_wait`, each at the frame that waits for it, so a fast client's later
acknowledgement never releases an earlier frame's hold. It also holds the simulation at its start until the
first client has connected, so the client's first frame is the simulation's first (up to
``connect_timeout_s`` wall, then it runs on without, counted in ``connect_timeouts``). Each
acknowledgement carries how many MAVLink messages the client has sent (:class:`mapping.camera_wire.Ack`);
:attr:`CameraStreamServer.mavlink_expected` hands the consumed one's count to the autopilot, which holds
the simulation until it has received them (and with N >= 1 handles MAVLink messages only at those holds,
:mod:`sim.autopilot.server`). A served flight is then repeatable for every ``frames_ahead``: the same
scenario, seed and code give the same flight, bit for bit.

A client that does not acknowledge within ``ack_timeout_s`` (wall) is counted and the simulation goes on, so
a stalled client cannot freeze the vehicle. Without a client (once the first has gone, or after
``connect_timeout_s``) frames are dropped (counted) and nothing waits.
"""

from __future__ import annotations

import errno
import logging
import socket
import time
from collections import Counter, deque

from pydantic import BaseModel, ConfigDict, Field

from mapping.calibration import StereoRig
from mapping.camera_wire import (
    ACK,
    FRAME,
    HELLO,
    Ack,
    CameraStreamClosed,
    CameraStreamError,
    PacketReader,
    frame_payload,
    hello_payload,
    pack,
    parse_ack,
    parse_tcp_url,
)
from mapping.messages import StereoFrame
from sim.listen_warning import warn_if_exposed

log = logging.getLogger(__name__)


class CameraStreamConfig(BaseModel):
    """The camera stream of a served vehicle.

    Attributes:
        listen: ``tcp:HOST:PORT`` to listen on for one client.
        lockstep: hold the simulation until frames are acknowledged (see the module docstring).
        frames_ahead: unacknowledged frames the simulation may run ahead by (0 or more).
        ack_timeout_s: wall seconds to wait for an acknowledgement (and the MAVLink messages it counts)
            before counting it and going on.
        connect_timeout_s: lockstep: wall seconds the simulation waits at its start for the first client
            before it runs on without one.
    """

    model_config = ConfigDict(extra="forbid")

    listen: str = "tcp:127.0.0.1:5770"
    lockstep: bool = True
    frames_ahead: int = Field(0, ge=0)
    ack_timeout_s: float = Field(10.0, gt=0.0)
    connect_timeout_s: float = Field(60.0, ge=0.0)


class CameraStreamServer:
    """The vehicle end: serves frames to one client; the autopilot loop calls it (not thread-safe).

    Args:
        config: where to listen, lockstep settings.
        rig: the calibration sent in HELLO.
        scenario_json: the served scenario (report only), sent in HELLO.

    Raises:
        CameraStreamError: bad URL or port in use.
    """

    def __init__(self, config: CameraStreamConfig, rig: StereoRig, scenario_json: dict | None = None) -> None:
        self.config = config
        host, port = parse_tcp_url(config.listen)
        warn_if_exposed(host, "the camera stream")
        self._listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            self._listener.bind((host, port))
        except OSError as error:
            self._listener.close()
            reason = (
                "address already in use" if error.errno == errno.EADDRINUSE else (error.strerror or error)
            )
            raise CameraStreamError(f"cannot listen on {config.listen}: {reason}") from None
        self._listener.listen(1)
        self._listener.setblocking(False)
        self._hello = pack(HELLO, hello_payload(rig, scenario_json, config.lockstep))
        self._client: socket.socket | None = None
        self._reader: PacketReader | None = None
        self._unacked: list[int] = []  # frames sent whose acknowledgement has not been consumed
        self._acks: deque[Ack] = deque()  # acknowledgements received, not yet consumed
        self._waiting_since: float | None = None
        self._connect_wait_since: float | None = None
        self._awaiting_first_client = config.lockstep and config.connect_timeout_s > 0.0
        self.mavlink_expected: tuple[tuple[int, int], int] | None = None
        """The latest acknowledgement's MAVLink count: ((system, component), messages sent), or None."""
        self.acks_consumed = 0
        """Acknowledgements :meth:`must_wait` has consumed (each releases one frame's hold)."""
        self.counters: Counter[str] = Counter()

    @property
    def connected(self) -> bool:
        return self._client is not None

    def close(self) -> None:
        self._drop_client("server closing")
        self._listener.close()

    def _drop_client(self, reason: str) -> None:
        if self._client is not None:
            log.info("camera client dropped: %s", reason)
            self._client.close()
        self._client, self._reader, self._unacked, self._waiting_since = None, None, [], None
        self._acks.clear()
        self.mavlink_expected = None

    def poll(self) -> None:
        """Accepts a client and reads its acknowledgements, without blocking."""
        if self._client is None:
            try:
                client, peer = self._listener.accept()
            except BlockingIOError:
                return
            client.setblocking(True)
            client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._client, self._reader = client, PacketReader(client, f"camera client {peer[0]}:{peer[1]}")
            self._awaiting_first_client = False
            self.counters["clients"] += 1
            log.info("camera client %s:%d connected", *peer)
            if not self._write(self._hello):
                return
        self.read_acks(None)

    def read_acks(self, timeout_s: float | None) -> None:
        """Queues the acknowledgements that arrived (waiting up to ``timeout_s`` for the first; None: no
        wait); :meth:`must_wait` consumes them."""
        while self._reader is not None:
            try:
                packet = self._reader.read(timeout_s, "an ACK")
            except CameraStreamError as error:
                closed = isinstance(error, CameraStreamClosed)
                self.counters["clients_closed" if closed else "client_errors"] += 1
                self._drop_client(str(error))
                return
            if packet is None:
                return
            timeout_s = None
            kind, payload = packet
            ack = parse_ack(payload) if kind == ACK else None
            if ack is None:
                self.counters["bad_packets"] += 1
                continue
            self._acks.append(ack)
            self.counters["acks"] += 1

    def _consume_acks(self) -> None:
        """Consumes queued acknowledgements, oldest first, while more than ``frames_ahead`` frames wait for
        one: the MAVLink count of the last consumed is the one the frame now held for waits for."""
        while self._acks and len(self._unacked) > self.config.frames_ahead:
            ack = self._acks.popleft()
            self._unacked = [t for t in self._unacked if t > ack.t_ns]
            self._waiting_since = None
            self.acks_consumed += 1
            if ack.mavlink_sent is not None:
                self.mavlink_expected = (ack.mavlink_source, ack.mavlink_sent)

    def _write(self, data: bytes) -> bool:
        try:
            self._client.sendall(data)
            return True
        except OSError as error:
            self.counters["client_errors"] += 1
            self._drop_client(f"send failed: {error.strerror or error}")
            return False

    def send_frame(self, frame: StereoFrame, truth: dict | None = None) -> None:
        """Sends one frame with its truth record (:func:`mapping.camera_wire.truth_record`) to the client;
        dropped and counted without a client."""
        if self._client is None:
            self.counters["frames_dropped"] += 1
            return
        if self._write(pack(FRAME, frame_payload(frame, truth))):
            self._unacked.append(frame.t_ns)
            self.counters["frames_sent"] += 1

    @property
    def pipelined(self) -> bool:
        """Lockstep with ``frames_ahead`` >= 1 and a client connected: the autopilot then handles MAVLink
        messages only while the simulation is held (:mod:`sim.autopilot.server`)."""
        return self.config.lockstep and self.config.frames_ahead > 0 and self._client is not None

    def must_wait(self) -> bool:
        """Whether lockstep holds the simulation now (consuming the acknowledgement it waited for, if it has
        come): more than ``frames_ahead`` frames unacknowledged (given up on, counted, once
        ``ack_timeout_s`` passed), or the first client not yet connected (``connect_timeout_s``)."""
        if self._awaiting_first_client:
            now = time.monotonic()
            if self._connect_wait_since is None:
                self._connect_wait_since = now
            if now - self._connect_wait_since <= self.config.connect_timeout_s:
                return True
            self._awaiting_first_client = False
            self.counters["connect_timeouts"] += 1
            waited_s = now - self._connect_wait_since
            log.warning("no camera client within %.1f s: the simulation starts without", waited_s)
        if not (self.config.lockstep and self._client is not None):
            return False
        self._consume_acks()
        if len(self._unacked) <= self.config.frames_ahead:
            return False
        now = time.monotonic()
        if self._waiting_since is None:
            self._waiting_since = now
        if now - self._waiting_since > self.config.ack_timeout_s:
            self.counters["ack_timeouts"] += 1
            log.warning("camera client silent %.1f s: simulation goes on", now - self._waiting_since)
            self._unacked = self._unacked[-self.config.frames_ahead :] if self.config.frames_ahead else []
            self._waiting_since = None
            return False
        return True
