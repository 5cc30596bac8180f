"""pymavlink set up for Sylvan (MAVLink 2, ArduPilot dialect) and the thread that runs one link.

Importing this module selects MAVLink 2 before pymavlink parses anything; ``mavlink`` and ``mavutil`` are
the modules every vehicle-side caller uses. :class:`MavlinkIo` owns a mavutil connection: a receiver thread
that hands each parsed message to a callback, a GCS heartbeat, and a lock that makes sending thread-safe.
"""

from __future__ import annotations

import logging
import os
import select
import threading
import time
from collections import Counter
from collections.abc import Callable

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":  # imported earlier without MAVLINK20: switch to MAVLink 2
    os.environ["MAVLINK20"] = "1"
    mavutil.set_dialect("ardupilotmega")
mavlink = mavutil.mavlink
log = logging.getLogger(__name__)

RECEIVE_POLL_S = 0.05


class MavlinkIo:
    """A receiver thread that hands every parsed message to a callback, plus a 1 Hz GCS heartbeat.

    Args:
        conn: a mavutil connection (see :func:`mission.vehicle.connection.open_link`).
        on_message: called on the receiver thread for every message that parsed (not BAD_DATA).
        heartbeat_rate_hz: GCS heartbeat rate (0 disables).
    """

    def __init__(self, conn, on_message: Callable, heartbeat_rate_hz: float = 1.0) -> None:
        self.conn = conn
        self.on_message = on_message
        self.heartbeat_rate_hz = heartbeat_rate_hz
        self.heartbeat_enabled = heartbeat_rate_hz > 0.0
        self.counters: Counter[str] = Counter()
        # pymavlink connections are not thread-safe: a udpin connection adds peers to a set while
        # receiving and iterates that set while sending. Every read and write of ``conn`` holds this
        # lock; the receiver waits for data with select() outside it, so senders never wait on it.
        self._io_lock = threading.Lock()
        self._sent = 0
        self._stop = threading.Event()
        self._threads = [
            threading.Thread(target=self._receive_loop, name="mavlink-rx", daemon=True),
            threading.Thread(target=self._heartbeat_loop, name="mavlink-hb", daemon=True),
        ]
        for thread in self._threads:
            thread.start()

    def send(self, name: str, **fields) -> None:
        """Sends one message by name (``"COMMAND_LONG"``, ...) with its fields; thread-safe."""
        with self._io_lock:
            getattr(self.conn.mav, name.lower() + "_send")(**fields)
            self._sent += 1

    @property
    def sent(self) -> int:
        """Messages sent so far (heartbeats included): each was handed to the link before it was counted."""
        with self._io_lock:
            return self._sent

    def write_raw(self, data: bytes) -> None:
        """Writes bytes as they are (tests use it to put garbage on the link)."""
        with self._io_lock:
            self.conn.write(data)

    def close(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        for thread in self._threads:
            if thread is not threading.current_thread():
                thread.join(timeout_s)
        self.conn.close()

    def _receive_one(self):
        """Waits up to RECEIVE_POLL_S for data, then parses under the I/O lock; None when nothing came."""
        fd = getattr(self.conn, "fd", None)
        if fd is None:  # no selectable descriptor (e.g. some serial ports): pymavlink's own timed wait
            with self._io_lock:
                return self.conn.recv_match(blocking=True, timeout=RECEIVE_POLL_S)
        select.select([fd], [], [], RECEIVE_POLL_S)
        with self._io_lock:
            # Parse what has arrived, and what an earlier read left buffered, without blocking.
            return self.conn.recv_match(blocking=False)

    def _receive_loop(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self._receive_one()
            except (mavlink.MAVError, ValueError, IndexError, TypeError, OSError) as error:
                self.counters["bad_data"] += 1
                log.debug("bad data on the link: %s", error)
                if self._stop.is_set():
                    return
                time.sleep(0.01)
                continue
            if msg is None:
                continue
            if msg.get_type() in ("BAD_DATA", "UNKNOWN"):
                self.counters["bad_data"] += 1
                continue
            self.counters["received"] += 1
            try:
                self.on_message(msg)
            except Exception:  # a bad message must not kill the receiver
                log.exception("error handling %s", msg.get_type())

    def send_gcs_heartbeat(self) -> None:
        """Sends one HEARTBEAT of a ground station (MAV_TYPE_GCS, active), as the heartbeat thread does.

        Raises:
            OSError: the link refused it.
        """
        self.send(
            "HEARTBEAT",
            type=mavlink.MAV_TYPE_GCS,
            autopilot=mavlink.MAV_AUTOPILOT_INVALID,
            base_mode=0,
            custom_mode=0,
            system_status=mavlink.MAV_STATE_ACTIVE,
        )

    def _heartbeat_loop(self) -> None:
        period = 1.0 / self.heartbeat_rate_hz if self.heartbeat_rate_hz > 0 else 1.0
        while not self._stop.is_set():
            if not self.heartbeat_enabled:
                self._stop.wait(period)
                continue
            try:
                self.send_gcs_heartbeat()
            except OSError as error:
                self.counters["send_errors"] += 1
                log.debug("heartbeat not sent: %s", error)
            self._stop.wait(period)
