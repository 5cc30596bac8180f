"""The companion computer's end of the camera stream (:mod:`mapping.camera_wire`): stereo frames over TCP.

:class:`CameraStreamClient` connects to a camera server (the simulated camera of ``sylvan sim serve
--camera``), reads the rig's calibration from its HELLO, then waits for frames (every wait has a deadline)
and acknowledges each when done with it, which a lockstep server waits for; the acknowledgement can carry
how many MAVLink messages the companion has sent, which a lockstep server waits for too
(:mod:`mapping.camera_wire`).
"""

from __future__ import annotations

import logging
import socket
import time
from dataclasses import dataclass

from mapping.calibration import StereoRig
from mapping.camera_wire import (
    ACK,
    FRAME,
    HELLO,
    CameraStreamError,
    PacketReader,
    ack_payload,
    pack,
    parse_frame,
    parse_hello,
    parse_tcp_url,
    parse_truth_record,
)
from mapping.messages import StereoFrame, TruthRecord

log = logging.getLogger(__name__)


@dataclass
class StreamedFrame:
    """A frame from the stream and the simulator's truth at its time (report only; None without truth)."""

    frame: StereoFrame
    truth: TruthRecord | None


class CameraStreamClient:
    """The companion end. Build with :meth:`connect`; ``with`` closes it.

    Attributes:
        rig: the calibration from HELLO.
        scenario: the served scenario (a dict, report only), or None.
        lockstep: the server holds its vehicle in lockstep with the acknowledgements (from HELLO).
    """

    def __init__(
        self, sock: socket.socket, url: str, rig: StereoRig, scenario: dict | None, lockstep: bool = False
    ) -> None:
        self.sock, self.url, self.rig, self.scenario, self.lockstep = sock, url, rig, scenario, lockstep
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
            hello = parse_hello(payload, url)
        except CameraStreamError:
            sock.close()
            raise
        client = cls(sock, url, hello.rig, hello.scenario, hello.lockstep)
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
                frame, record = parse_frame(payload)
                return StreamedFrame(frame, parse_truth_record(record, frame.t_ns))
            log.debug("camera stream: ignoring packet kind %d", kind)

    def ack(
        self, t_ns: int, mavlink_sent: int | None = None, mavlink_source: tuple[int, int] | None = None
    ) -> None:
        """Tells the server the frame at ``t_ns`` (and every earlier one) is done.

        Args:
            t_ns: the frame's time.
            mavlink_sent: how many MAVLink messages the companion has sent to the vehicle so far (None: it
                sends none); a lockstep server steps on once it has received them.
            mavlink_source: the companion's MAVLink (system, component).
        """
        try:
            self.sock.sendall(pack(ACK, ack_payload(t_ns, mavlink_sent, mavlink_source)))
        except OSError as error:
            raise CameraStreamError(
                f"camera stream {self.url}: ack failed: {error.strerror or error}"
            ) from None
