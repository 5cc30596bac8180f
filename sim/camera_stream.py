"""The simulated stereo camera as a network stream to a companion computer (one client, TCP, lockstep).

A real rig's camera driver delivers frames to the companion computer over its own channel beside the
autopilot's MAVLink (ZED streaming, a GStreamer pipeline in SITL set-ups); :class:`CameraStreamServer` is
that channel for :class:`sim.autopilot.server.SimAutopilot`, :class:`CameraStreamClient` its companion end.

Framing: every packet is ``MAGIC (4 bytes) | kind (uint8) | payload length (uint32, little endian) |
payload``. Kinds:

* ``HELLO`` (server -> client, once on connect): UTF-8 JSON ``{"version", "calibration_yaml",
  "scenario"}``; ``calibration_yaml`` is the rig as :func:`mapping.calibration_io.write_opencv_yaml` writes
  it, ``scenario`` the served world (report only).
* ``FRAME`` (server -> client): ``t_ns`` int64, ``height``, ``width`` uint16, ``channels`` uint8, truth
  length uint32, the truth JSON, then the left and the right image (uint8, row-major, ``h*w*c`` bytes
  each). The truth (``T_world_body`` of the body FLU in world ENU at ``t_ns``, ``velocity_world_mps``,
  ``collisions``, ``crashed``) is the simulator's ground truth for the flight report only: a navigator must
  never read it.
* ``ACK`` (client -> server): ``t_ns`` int64 of the frame the client has finished with.

Lockstep: with ``lockstep`` the server does not step the simulation further while more than
``frames_ahead`` frames are unacknowledged (``frames_ahead=0``: the vehicle waits at each frame until the
client is done with it, so the command computed on a frame takes effect right after it, as in the in-process
loop; 1: the simulation runs on to the next frame meanwhile, as Gazebo/PX4 lockstep). A client that does
not acknowledge within ``ack_timeout_s`` (wall) is counted and the simulation goes on, so a stalled client
cannot freeze the vehicle. Without a client frames are dropped (counted) and nothing waits.
"""

from __future__ import annotations

import errno
import json
import logging
import select
import socket
import struct
import tempfile
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from mapping.calibration import StereoRig
from mapping.calibration_io import read_opencv_yaml, write_opencv_yaml
from mapping.messages import NavState, StereoFrame

log = logging.getLogger(__name__)

MAGIC = b"SYLC"
VERSION = 1
HELLO, FRAME, ACK = 1, 2, 3
_HEADER = struct.Struct("<4sBI")
_FRAME_HEAD = struct.Struct("<qHHBI")
_ACK = struct.Struct("<q")
MAX_PAYLOAD_BYTES = 64 * 1024 * 1024  # a garbage length must not make the reader allocate gigabytes


class CameraStreamError(RuntimeError):
    """The camera stream is malformed, closed, or silent past its deadline (the message says which)."""


class CameraStreamClosed(CameraStreamError):
    """The other end closed the connection between packets (a clean end of the stream)."""


class CameraStreamConfig(BaseModel):
    """The camera stream of a served vehicle.

    Attributes:
        listen: ``tcp:HOST:PORT`` to listen on for one client.
        lockstep: hold the simulation until frames are acknowledged (see the module docstring).
        frames_ahead: unacknowledged frames the simulation may run ahead by (0 or more).
        ack_timeout_s: wall seconds to wait for an acknowledgement before counting it and going on.
    """

    model_config = ConfigDict(extra="forbid")

    listen: str = "tcp:127.0.0.1:5770"
    lockstep: bool = True
    frames_ahead: int = Field(0, ge=0)
    ack_timeout_s: float = Field(10.0, gt=0.0)


def parse_tcp_url(url: str) -> tuple[str, int]:
    """``tcp:HOST:PORT`` -> (host, port).

    Raises:
        CameraStreamError: another scheme or a malformed address.
    """
    scheme, _, rest = str(url).partition(":")
    host, _, port = rest.rpartition(":")
    if scheme != "tcp" or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise CameraStreamError(f"camera URL {url!r}: expected tcp:HOST:PORT, e.g. tcp:127.0.0.1:5770")
    return host, int(port)


def pack(kind: int, payload: bytes) -> bytes:
    """One packet of the stream."""
    return _HEADER.pack(MAGIC, kind, len(payload)) + payload


def frame_payload(frame: StereoFrame, truth: dict | None = None) -> bytes:
    """The FRAME payload of ``frame`` (uint8 images) with an optional truth record."""
    left, right = np.ascontiguousarray(frame.image_left), np.ascontiguousarray(frame.image_right)
    if left.dtype != np.uint8:
        raise ValueError(f"camera stream images must be uint8, got {left.dtype}")
    h, w = left.shape[:2]
    channels = 1 if left.ndim == 2 else left.shape[2]
    text = json.dumps(truth or {}).encode()
    return _FRAME_HEAD.pack(frame.t_ns, h, w, channels, len(text)) + text + left.tobytes() + right.tobytes()


def parse_frame(payload: bytes) -> tuple[StereoFrame, dict]:
    """Inverse of :func:`frame_payload`.

    Raises:
        CameraStreamError: sizes that do not add up, or a truth record that is not JSON.
    """
    if len(payload) < _FRAME_HEAD.size:
        raise CameraStreamError(f"FRAME payload of {len(payload)} bytes is shorter than its header")
    t_ns, h, w, channels, n_truth = _FRAME_HEAD.unpack_from(payload)
    image_bytes = h * w * channels
    expected = _FRAME_HEAD.size + n_truth + 2 * image_bytes
    if channels not in (1, 3, 4) or image_bytes == 0 or len(payload) != expected:
        raise CameraStreamError(
            f"FRAME t_ns={t_ns}: {h}x{w}x{channels} images need {expected} bytes, payload has {len(payload)}"
        )
    start = _FRAME_HEAD.size
    try:
        truth = json.loads(payload[start : start + n_truth]) if n_truth else {}
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise CameraStreamError(f"FRAME t_ns={t_ns}: truth record is not JSON ({error})") from None
    shape = (h, w) if channels == 1 else (h, w, channels)
    images = np.frombuffer(payload, np.uint8, 2 * image_bytes, start + n_truth).reshape(2, *shape)
    return StereoFrame(int(t_ns), images[0].copy(), images[1].copy()), truth


def truth_record(state: NavState, collisions: list, crashed: bool) -> dict:
    """The FRAME truth record (report only) from the simulator's ground truth and collision list."""
    return {
        "T_world_body": np.asarray(state.T_world_body).reshape(-1).tolist(),
        "velocity_world_mps": np.asarray(state.velocity_world_mps).tolist(),
        "collisions": [
            {
                "t_ns": c.t_ns,
                "object_id": c.object_id,
                "kind": c.kind,
                "position_world_m": list(c.position_world_m),
                "speed_mps": c.speed_mps,
            }
            for c in collisions
        ],
        "crashed": bool(crashed),
    }


def rig_to_yaml(rig: StereoRig) -> str:
    """The rig as OpenCV YAML text (:func:`mapping.calibration_io.write_opencv_yaml`)."""
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "rig.yaml"
        write_opencv_yaml(path, rig)
        return path.read_text()


def rig_from_yaml(text: str) -> StereoRig:
    """Inverse of :func:`rig_to_yaml` (errors from :func:`mapping.calibration_io.read_opencv_yaml`)."""
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "rig.yaml"
        path.write_text(text)
        return read_opencv_yaml(path)


class PacketReader:
    """Reads whole packets from a socket, with a wall deadline for each.

    Args:
        sock: a connected stream socket.
        name: what the socket is, for error messages.
    """

    def __init__(self, sock: socket.socket, name: str) -> None:
        self.sock = sock
        self.name = name
        self._buffer = bytearray()

    def _fill(self, size: int, deadline: float | None, what: str) -> bool:
        """Reads until ``size`` bytes are buffered; False when ``deadline`` passes (None = do not wait)."""
        while len(self._buffer) < size:
            remaining = 0.0 if deadline is None else deadline - time.monotonic()
            if not select.select([self.sock], [], [], max(remaining, 0.0))[0]:
                if deadline is None or remaining <= 0.0:
                    return False
                continue
            try:
                chunk = self.sock.recv(max(size - len(self._buffer), 1 << 16))
            except OSError as error:
                raise CameraStreamError(
                    f"{self.name}: {error.strerror or error} while reading {what}"
                ) from None
            if not chunk:
                if self._buffer:
                    raise CameraStreamError(f"{self.name}: connection closed mid-packet while reading {what}")
                raise CameraStreamClosed(f"{self.name}: connection closed while waiting for {what}")
            self._buffer += chunk
        return True

    def read(self, timeout_s: float | None, what: str = "a packet") -> tuple[int, bytes] | None:
        """The next (kind, payload); None when nothing complete arrived within ``timeout_s`` (None: no wait).

        Raises:
            CameraStreamError: bad magic, oversized length, closed connection.
        """
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        if not self._fill(_HEADER.size, deadline, what):
            return None
        magic, kind, length = _HEADER.unpack_from(self._buffer)
        if magic != MAGIC:
            raise CameraStreamError(
                f"{self.name}: bad packet magic {bytes(magic)!r} (not a Sylvan camera stream)"
            )
        if length > MAX_PAYLOAD_BYTES:
            raise CameraStreamError(f"{self.name}: packet length {length} exceeds {MAX_PAYLOAD_BYTES} bytes")
        if not self._fill(_HEADER.size + length, deadline, what):
            if self._buffer and deadline is not None:
                raise CameraStreamError(
                    f"{self.name}: truncated packet ({len(self._buffer)} of {_HEADER.size + length} bytes) "
                    f"while reading {what}"
                )
            return None
        payload = bytes(self._buffer[_HEADER.size : _HEADER.size + length])
        del self._buffer[: _HEADER.size + length]
        return kind, payload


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
        hello = {"version": VERSION, "calibration_yaml": rig_to_yaml(rig), "scenario": scenario_json}
        self._hello = pack(HELLO, json.dumps(hello).encode())
        self._client: socket.socket | None = None
        self._reader: PacketReader | None = None
        self._unacked: list[int] = []
        self._waiting_since: float | None = None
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
            self.counters["clients"] += 1
            log.info("camera client %s:%d connected", *peer)
            if not self._write(self._hello):
                return
        self.read_acks(None)

    def read_acks(self, timeout_s: float | None) -> None:
        """Reads acknowledgements (waiting up to ``timeout_s`` for the first; None: no wait)."""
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
            if kind != ACK or len(payload) != _ACK.size:
                self.counters["bad_packets"] += 1
                continue
            (t_ns,) = _ACK.unpack(payload)
            self._unacked = [t for t in self._unacked if t > t_ns]
            self._waiting_since = None
            self.counters["acks"] += 1

    def _write(self, data: bytes) -> bool:
        try:
            self._client.sendall(data)
            return True
        except OSError as error:
            self.counters["client_errors"] += 1
            self._drop_client(f"send failed: {error.strerror or error}")
            return False

    def send_frame(self, frame: StereoFrame, truth: dict | None = None) -> None:
        """Sends one frame to the client (dropped and counted without a client)."""
        if self._client is None:
            self.counters["frames_dropped"] += 1
            return
        if self._write(pack(FRAME, frame_payload(frame, truth))):
            self._unacked.append(frame.t_ns)
            self.counters["frames_sent"] += 1

    def must_wait(self) -> bool:
        """Whether lockstep holds the simulation now; gives up (counted) once ``ack_timeout_s`` passed."""
        if not (self.config.lockstep and self._client is not None):
            return False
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


@dataclass
class StreamedFrame:
    """A frame from the stream and its truth record (report only)."""

    frame: StereoFrame
    truth: dict


class CameraStreamClient:
    """The companion end. Build with :meth:`connect`; ``with`` closes it.

    Attributes:
        rig: the calibration from HELLO.
        scenario: the served scenario (a dict, report only), or None.
    """

    def __init__(self, sock: socket.socket, url: str, rig: StereoRig, scenario: dict | None) -> None:
        self.sock, self.url, self.rig, self.scenario = sock, url, rig, scenario
        self._reader = PacketReader(sock, f"camera stream {url}")

    @classmethod
    def connect(cls, url: str, timeout_s: float = 10.0) -> CameraStreamClient:
        """Connects (retrying while refused) and reads HELLO, within ``timeout_s`` wall.

        Raises:
            CameraStreamError: bad URL, nothing listening, no or malformed HELLO before the deadline.
        """
        host, port = parse_tcp_url(url)
        deadline = time.monotonic() + timeout_s
        while True:
            sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            sock.settimeout(max(deadline - time.monotonic(), 0.1))
            try:
                sock.connect((host, port))
                break
            except OSError as error:
                sock.close()
                if time.monotonic() + 0.2 > deadline:
                    raise CameraStreamError(f"cannot connect to camera stream {url}: {error}") from None
                time.sleep(0.2)
        sock.settimeout(None)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        reader = PacketReader(sock, f"camera stream {url}")
        try:
            packet = reader.read(max(deadline - time.monotonic(), 0.1), "HELLO")
            if packet is None:
                raise CameraStreamError(f"camera stream {url}: no HELLO within {timeout_s:.1f} s")
            kind, payload = packet
            if kind != HELLO:
                raise CameraStreamError(f"camera stream {url}: first packet is kind {kind}, not HELLO")
            try:
                hello = json.loads(payload)
                rig = rig_from_yaml(hello["calibration_yaml"])
            except (UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError, ValueError) as error:
                raise CameraStreamError(f"camera stream {url}: malformed HELLO ({error})") from None
            if hello.get("version") != VERSION:
                raise CameraStreamError(
                    f"camera stream {url}: version {hello.get('version')}, expected {VERSION}"
                )
        except CameraStreamError:
            sock.close()
            raise
        client = cls(sock, url, rig, hello.get("scenario"))
        client._reader = reader  # keeps whatever followed HELLO in its buffer
        return client

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> CameraStreamClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def next_frame(self, timeout_s: float) -> StreamedFrame:
        """Waits for the next frame.

        Raises:
            CameraStreamError: no frame within ``timeout_s`` wall, or a malformed stream.
        """
        deadline = time.monotonic() + timeout_s
        while True:
            packet = self._reader.read(max(deadline - time.monotonic(), 0.0), "a FRAME")
            if packet is None:
                raise CameraStreamError(f"camera stream {self.url}: no frame within {timeout_s:.1f} s")
            kind, payload = packet
            if kind == FRAME:
                frame, truth = parse_frame(payload)
                return StreamedFrame(frame, truth)
            log.debug("camera stream: ignoring packet kind %d", kind)

    def ack(self, t_ns: int) -> None:
        """Tells the server the frame at ``t_ns`` (and every earlier one) is done."""
        try:
            self.sock.sendall(pack(ACK, _ACK.pack(int(t_ns))))
        except OSError as error:
            raise CameraStreamError(
                f"camera stream {self.url}: ack failed: {error.strerror or error}"
            ) from None
