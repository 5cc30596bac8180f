"""MavlinkVehicleLink against a MAVLink peer that is not Sylvan's simulator (pymavlink and the camera wire
format only), so it runs where sim and pybullet cannot be imported (tests/test_layers.py runs it so).

The peer is an ArduCopter-shaped heartbeat with HIGHRES_IMU at 200 Hz and GPS_RAW_INT at 5 Hz on one TCP
socket, and a lockstep camera stream at 10 Hz on another, all stamped on one clock: what the link must turn
into time-ordered Sylvan messages, FRD converted to FLU.
"""

from __future__ import annotations

import socket
import threading

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mapping.calibration import PinholeCamera, StereoRig
from mapping.camera_wire import (
    ACK,
    FRAME,
    HELLO,
    CameraStreamClosed,
    PacketReader,
    frame_payload,
    hello_payload,
    pack,
    parse_ack,
)
from mapping.contracts import check_vehicle_link
from mapping.messages import GpsFix, ImuSample, StereoFrame
from mission.vehicle.vehicle_link import MavlinkVehicleLink

IMU_PERIOD_NS, GPS_PERIOD_NS, FRAME_PERIOD_NS = 5_000_000, 200_000_000, 100_000_000
ACCEL_FRD = (0.5, -0.25, -9.81)  # m/s^2: level, pushed forward and to the left
GYRO_FRD = (0.01, 0.02, -0.03)  # rad/s
LAT_DEG, LON_DEG, ALT_M = 47.3977, 8.5456, 488.0


def _listener() -> tuple[socket.socket, str]:
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.bind(("127.0.0.1", 0))
    sock.listen(1)
    sock.settimeout(10.0)
    return sock, f"tcp:127.0.0.1:{sock.getsockname()[1]}"


class _Writer:
    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock

    def write(self, data: bytes) -> None:
        self.sock.sendall(data)


class Peer:
    """The vehicle and its camera: streams until stopped, each frame after its IMU, waiting for its ack."""

    def __init__(self, frames: int) -> None:
        self.mav_listener, self.vehicle_url = _listener()
        self.cam_listener, self.camera_url = _listener()
        self.frames = frames
        self.error: BaseException | None = None
        self.acked: list[int] = []
        self.sent_images: dict[int, np.ndarray] = {}
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        try:
            self._serve()
        except BaseException as error:  # reported by the test, not lost in the thread
            self.error = error

    def _serve(self) -> None:
        conn, _ = self.mav_listener.accept()
        mav = mavlink.MAVLink(_Writer(conn), srcSystem=1, srcComponent=1)
        heartbeat = (
            mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
            mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0, mavlink.MAV_STATE_STANDBY,
        )  # fmt: skip
        mav.heartbeat_send(*heartbeat)
        conn.settimeout(0.0)
        camera, _ = self.cam_listener.accept()
        rig = StereoRig(
            PinholeCamera(64, 48, 50.0, 50.0, 32.0, 24.0, np.zeros(5), np.eye(4)),
            PinholeCamera(64, 48, 50.0, 50.0, 32.0, 24.0, np.zeros(5), np.eye(4)),
            rate_hz=10.0,
        )
        rig.cam1.T_body_cam[1, 3] = -0.12  # the right camera 12 cm to the right
        camera.sendall(pack(HELLO, hello_payload(rig, None)))
        reader = PacketReader(camera, "the companion")
        t_ns = 0
        rng = np.random.default_rng(0)
        for k in range(1, self.frames + 1):
            frame_ns = k * FRAME_PERIOD_NS
            while t_ns < frame_ns:
                t_ns += IMU_PERIOD_NS
                mav.highres_imu_send(t_ns // 1000, *ACCEL_FRD, *GYRO_FRD, 0, 0, 0, 0, 0, 0, 20.0, 0)
                if t_ns % GPS_PERIOD_NS == 0:
                    mav.gps_raw_int_send(
                        t_ns // 1000, 3, int(LAT_DEG * 1e7), int(LON_DEG * 1e7), int(ALT_M * 1000),
                        120, 200, 0, 0, 9,
                    )  # fmt: skip
            if k % 10 == 0:
                mav.heartbeat_send(*heartbeat)
            try:
                conn.recv(65536)  # the ground station's heartbeats and requests: read, not answered
            except BlockingIOError:
                pass
            image = rng.integers(0, 256, (48, 64), dtype=np.uint8)
            self.sent_images[frame_ns] = image
            camera.sendall(pack(FRAME, frame_payload(StereoFrame(frame_ns, image, image))))
            try:
                kind, payload = reader.read(10.0, "an ack")
            except CameraStreamClosed:
                return  # the companion is done with the stream
            assert kind == ACK
            self.acked.append(parse_ack(payload).t_ns)
        camera.close()
        conn.close()

    def close(self) -> None:
        self.thread.join(10.0)
        self.mav_listener.close()
        self.cam_listener.close()


@pytest.fixture
def peer():
    served = Peer(frames=8)
    yield served
    served.close()


def test_the_link_meets_its_contract_on_a_peer_that_is_not_the_simulator(peer):
    with MavlinkVehicleLink.connect(peer.vehicle_url, peer.camera_url, timeout_s=10.0) as link:
        check_vehicle_link(link, polls=3)
        assert link.link_ok() and link.landed() and not link.crashed()  # disarmed on the ground
    assert peer.error is None, peer.error


def test_the_link_turns_the_streams_into_time_ordered_flu_messages(peer):
    with MavlinkVehicleLink.connect(peer.vehicle_url, peer.camera_url, timeout_s=10.0) as link:
        batches = [link.poll() for _ in range(5)]
    assert peer.error is None, peer.error
    frames = []
    for batch in batches:
        (frame,) = [m for m in batch if isinstance(m, StereoFrame)]  # one frame a poll, nothing after it
        frames.append(frame.t_ns)
        assert all(m.t_ns <= frame.t_ns for m in batch)
        assert [m.t_ns for m in batch] == sorted(m.t_ns for m in batch)
        np.testing.assert_array_equal(frame.image_left, peer.sent_images[frame.t_ns])
    last = batches[-1]
    imu = [m for m in last if isinstance(m, ImuSample)]
    assert len(imu) == FRAME_PERIOD_NS // IMU_PERIOD_NS  # every sample of the frame period, none lost
    np.testing.assert_allclose(imu[0].specific_force_body_mps2, [0.5, 0.25, 9.81], atol=1e-6)
    np.testing.assert_allclose(imu[0].angular_velocity_body_radps, [0.01, -0.02, 0.03], atol=1e-6)
    fixes = [m for b in batches[1:] for m in b if isinstance(m, GpsFix)]
    assert len(fixes) >= 1
    assert fixes[0].latitude_deg == pytest.approx(LAT_DEG, abs=1e-7)
    assert fixes[0].altitude_m == pytest.approx(ALT_M)
    assert fixes[0].horizontal_accuracy_m == pytest.approx(1.2)  # eph 120 cm
    # Each frame is acknowledged before the next (a first frame that came before any IMU sample is skipped
    # and acknowledged at once, as the link documents).
    assert set(frames[:-1]) <= set(peer.acked) and peer.acked == sorted(peer.acked)
