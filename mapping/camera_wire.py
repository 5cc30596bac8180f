"""The camera stream's wire format: how a stereo camera's frames reach the companion computer over TCP.

A real rig's camera driver delivers frames to the companion computer over its own channel beside the
autopilot's MAVLink (ZED streaming, a GStreamer pipeline in SITL set-ups). This module is that channel's
format, shared by both ends: the simulated camera's server (:mod:`sim.camera_server`) and the companion's
client (:mod:`mission.vehicle.camera_client`).

Framing: every packet is ``MAGIC (4 bytes) | kind (uint8) | payload length (uint32, little endian) |
payload``. Kinds:

* ``HELLO`` (server -> client, once on connect): UTF-8 JSON ``{"version", "calibration_yaml",
  "scenario", "lockstep"}``; ``calibration_yaml`` is the rig as
  :func:`mapping.calibration_io.write_opencv_yaml` writes it, ``scenario`` the served world (report only),
  ``lockstep`` whether the server holds its vehicle for the acknowledgements (see below; absent = false).
* ``FRAME`` (server -> client): ``t_ns`` int64, ``height``, ``width`` uint16, ``channels`` uint8, truth
  length uint32, the truth JSON, then the left and the right image (uint8, row-major, ``h*w*c`` bytes
  each). The truth record (:func:`truth_record`: ``T_world_body`` of the body FLU in world ENU at ``t_ns``,
  ``velocity_world_mps``, ``collisions``, ``crashed``) is a simulator's ground truth for the flight report
  only: a navigator must never read it. A camera without truth sends ``{}``.
* ``ACK`` (client -> server): ``t_ns`` int64 of the frame the client has finished with, then
  ``mavlink_sent`` uint32, ``mavlink_system`` and ``mavlink_component`` uint8: how many MAVLink messages the
  client has sent to the vehicle on its MAVLink link so far, and its MAVLink identity. The 8-byte form
  (``t_ns`` alone) is an acknowledgement from a client that sends no MAVLink.

Lockstep (a served simulated vehicle; ``lockstep`` in HELLO): each FRAME goes out after every MAVLink message
the vehicle sent up to the frame's time, the HIGHRES_IMU stamped at the frame's time last, so a client that
has that sample has everything the vehicle said before the frame; and the vehicle does not simulate past an
acknowledged frame until it has received the ``mavlink_sent`` messages the ACK counts (the command the client
computed on the frame among them). Both ways a message is then read at the same simulated time in every
run, which makes a served flight repeatable.
"""

from __future__ import annotations

import dataclasses
import json
import select
import socket
import struct
import tempfile
import time
from pathlib import Path

import numpy as np

from mapping.calibration import StereoRig
from mapping.calibration_io import read_opencv_yaml, write_opencv_yaml
from mapping.cli_args import parse_address
from mapping.errors import ConfigError, VehicleError
from mapping.messages import Collision, NavState, StereoFrame, TruthRecord

MAGIC = b"SYLC"
VERSION = 2  # 2: ACK counts the client's MAVLink messages, HELLO says lockstep
HELLO, FRAME, ACK = 1, 2, 3
_HEADER = struct.Struct("<4sBI")
_FRAME_HEAD = struct.Struct("<qHHBI")
_ACK_T = struct.Struct("<q")
_ACK = struct.Struct("<qIBB")
MAX_PAYLOAD_BYTES = 64 * 1024 * 1024  # a garbage length must not make the reader allocate gigabytes


class CameraStreamError(VehicleError):
    """The camera stream is malformed, closed, or silent past its deadline (the message says which)."""


class CameraStreamClosed(CameraStreamError):
    """The other end closed the connection between packets (a clean end of the stream)."""


def parse_tcp_url(url: str) -> tuple[str, int]:
    """``tcp:HOST:PORT`` -> (host, port), with :func:`mapping.cli_args.parse_address`.

    Raises:
        CameraStreamError: another scheme or a malformed address.
    """
    try:
        _, host, port = parse_address(url, ("tcp",), "tcp:127.0.0.1:5770")
    except ConfigError as error:
        raise CameraStreamError(f"camera URL: {error}") from None
    return host, port


def pack(kind: int, payload: bytes) -> bytes:
    """One packet of the stream."""
    return _HEADER.pack(MAGIC, kind, len(payload)) + payload


@dataclasses.dataclass(frozen=True)
class Hello:
    """What a HELLO says: the rig, the served scenario (a dict, report only, or None) and whether the server
    holds its vehicle in lockstep with the acknowledgements."""

    rig: StereoRig
    scenario: dict | None
    lockstep: bool = False


@dataclasses.dataclass(frozen=True)
class Ack:
    """An acknowledgement: the frame's ``t_ns``, and (None from a client that sends no MAVLink) how many
    MAVLink messages the client has sent to the vehicle, from ``mavlink_source`` (system, component)."""

    t_ns: int
    mavlink_sent: int | None = None
    mavlink_source: tuple[int, int] | None = None


def hello_payload(rig: StereoRig, scenario_json: dict | None, lockstep: bool = False) -> bytes:
    """The HELLO payload: the wire version, the rig's calibration YAML, the served scenario (or None) and
    whether the server runs in lockstep."""
    hello = {
        "version": VERSION,
        "calibration_yaml": rig_to_yaml(rig),
        "scenario": scenario_json,
        "lockstep": bool(lockstep),
    }
    return json.dumps(hello).encode()


def parse_hello(payload: bytes, source: str) -> Hello:
    """Inverse of :func:`hello_payload`.

    Args:
        payload: the HELLO payload.
        source: where it came from, for error messages.

    Raises:
        CameraStreamError: not JSON, no readable calibration, or another wire version.
    """
    try:
        hello = json.loads(payload)
        rig = rig_from_yaml(hello["calibration_yaml"])
    except (UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError, ValueError) as error:
        raise CameraStreamError(f"camera stream {source}: malformed HELLO ({error})") from None
    if hello.get("version") != VERSION:
        raise CameraStreamError(f"camera stream {source}: version {hello.get('version')}, expected {VERSION}")
    return Hello(rig, hello.get("scenario"), bool(hello.get("lockstep", False)))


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


def ack_payload(
    t_ns: int, mavlink_sent: int | None = None, mavlink_source: tuple[int, int] | None = None
) -> bytes:
    """The ACK payload for the frame at ``t_ns``; with ``mavlink_sent``, the count of MAVLink messages the
    client has sent from ``mavlink_source`` (system, component) (the short form without)."""
    if mavlink_sent is None:
        return _ACK_T.pack(int(t_ns))
    system, component = mavlink_source or (0, 0)
    return _ACK.pack(int(t_ns), int(mavlink_sent) & 0xFFFFFFFF, int(system), int(component))


def parse_ack(payload: bytes) -> Ack | None:
    """Inverse of :func:`ack_payload`; None when ``payload`` is not an ACK payload."""
    if len(payload) == _ACK_T.size:
        return Ack(int(_ACK_T.unpack(payload)[0]))
    if len(payload) != _ACK.size:
        return None
    t_ns, sent, system, component = _ACK.unpack(payload)
    return Ack(int(t_ns), int(sent), (int(system), int(component)))


def truth_record(state: NavState, collisions: list[Collision], crashed: bool) -> dict:
    """The FRAME truth record (report only) from a simulator's ground truth and collision list."""
    return {
        "T_world_body": np.asarray(state.T_world_body).reshape(-1).tolist(),
        "velocity_world_mps": np.asarray(state.velocity_world_mps).tolist(),
        "collisions": [dataclasses.asdict(c) for c in collisions],
        "crashed": bool(crashed),
    }


def parse_truth_record(record: dict, t_ns: int) -> TruthRecord | None:
    """Inverse of :func:`truth_record` for the frame at ``t_ns``; None for a camera without truth (``{}``).

    Raises:
        CameraStreamError: a record without a pose, or with fields of the wrong shape or type.
    """
    if not record:
        return None
    try:
        T = np.asarray(record["T_world_body"], dtype=float).reshape(4, 4)
        state = NavState(int(t_ns), T, np.asarray(record["velocity_world_mps"], dtype=float))
        collisions = tuple(
            Collision(
                int(c["t_ns"]),
                int(c.get("object_id", -1)),
                str(c["kind"]),
                tuple(float(v) for v in c["position_world_m"]),
                float(c["speed_mps"]),
            )
            for c in record.get("collisions", [])
        )
    except (KeyError, TypeError, ValueError, AttributeError) as error:
        raise CameraStreamError(f"FRAME t_ns={t_ns}: malformed truth record ({error!r})") from None
    return TruthRecord(state, collisions, bool(record.get("crashed", False)))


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
