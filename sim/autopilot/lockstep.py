"""Lockstep of the simulated autopilot with its camera client (a mixin of
:class:`sim.autopilot.server.SimAutopilot`).

The contract of :mod:`mapping.camera_wire`, so that a served flight is repeatable bit for bit:

* The simulation starts when the camera client has connected (``connect_timeout_s``).
* Each simulation step sends its telemetry first, then its sensor samples (GPS_RAW_INT, then HIGHRES_IMU),
  then its camera frame: a companion that has the HIGHRES_IMU of the frame's time has every MAVLink message
  sent before the frame.
* The simulation holds right after frame ``k + frames_ahead`` until the acknowledgement of frame ``k`` has
  come (:mod:`sim.camera_server`) and then until it has received the MAVLink messages that acknowledgement
  counts from that system and component (the command computed on frame ``k`` among them), within
  ``ack_timeout_s`` wall (then counted in ``mavlink_wait_timeouts`` and it goes on).
* With ``frames_ahead`` >= 1 the simulation runs while the companion works, so MAVLink messages are queued
  as they arrive and handled only at those holds: at the hold for frame ``k``'s acknowledgement, the
  messages it counts (and, until it has come, every message that arrived: a companion may wait for a
  command's answer before it acknowledges). The command computed on frame ``k`` then always takes effect
  right after frame ``k + frames_ahead``, whichever step it arrived at: a fixed latency of
  ``frames_ahead`` frames, as a real camera pipeline has.
* While held the link is still polled, so commands are answered (a command that changes the mode or the
  arming is followed by a HEARTBEAT of the new state right after its COMMAND_ACK), and the last HEARTBEAT is
  sent again every wall second (``HEARTBEAT_WALL_PERIOD_S``), so the ground station does not think the link
  lost and learns nothing that simulated time has not yet told it.
"""

from __future__ import annotations

import logging
import time

log = logging.getLogger(__name__)

HEARTBEAT_WALL_PERIOD_S = 1.0  # while lockstep holds the simulation


class LockstepMixin:
    """Holds the simulation for the camera client and queues MAVLink messages for the holds.

    Expects of the class it is mixed into: ``camera`` (a :class:`sim.camera_server.CameraStreamServer` or
    None), ``conn``, ``counters``, ``_stop``, ``_end_wall_s``, ``_received_from``, ``_inbox``,
    ``_after_frame``, ``_acks_released``, ``_heartbeat_wall_s``, ``_last_heartbeat`` and the methods
    ``_poll_link``, ``_handle``, ``_flush_events``, ``_send_heartbeat``, ``_heartbeat_fields``.
    """

    def _receive(self, msg) -> None:
        """Counts a message from the link and handles it, or with a pipelined camera client queues it for
        the next hold (module docstring)."""
        if msg.get_type() in ("BAD_DATA", "UNKNOWN"):
            self.counters["bad_data"] += 1
            return
        self.counters["received"] += 1
        source = (msg.get_srcSystem(), msg.get_srcComponent())
        self._received_from[source] += 1
        if self.camera is not None and (self._inbox or self.camera.pipelined):
            self._inbox.append((msg, source, self._received_from[source]))
        else:
            self._handle(msg, source)

    def _hold(self) -> bool:
        """Lockstep: waits, polling both links, while the camera client is behind or the MAVLink messages
        its consumed acknowledgement counts have not all arrived (module docstring); True if stopping."""
        camera = self.camera
        if camera is None:
            return False
        if camera.pipelined:
            if not self._after_frame:
                return False  # between frames the simulation runs and the inbox waits
            stopping = self._hold_pipelined()
            self._after_frame = stopping
            return stopping
        if self._inbox:
            self._handle_inbox(None)  # the client has gone: nothing is held back any more
        if not (camera.must_wait() or self._mavlink_behind()):
            return False
        behind_since = None
        while not self._stop.is_set() and time.monotonic() < self._end_wall_s:
            camera.poll()
            self._poll_link()
            self._flush_events()
            if camera.must_wait():
                behind_since = None
            elif self._mavlink_behind():
                now = time.monotonic()
                behind_since = now if behind_since is None else behind_since
                if now - behind_since > camera.config.ack_timeout_s:
                    self._give_up_mavlink_wait(now - behind_since)
                    return False
            else:
                return False
            self._wait_held(behind_since is None and camera.connected)
        return True

    def _hold_pipelined(self) -> bool:
        """``frames_ahead`` >= 1, right after a frame: holds until the acknowledgement this frame waits for
        has come and the messages it counts have arrived, then handles those (module docstring)."""
        camera = self.camera
        behind_since = None
        while not self._stop.is_set() and time.monotonic() < self._end_wall_s:
            camera.poll()
            self._poll_link()
            # An acknowledgement sent before the messages just read is read before any of them is handled.
            camera.read_acks(None)
            if camera.must_wait():
                behind_since = None
                self._handle_inbox(None)  # before the acknowledgement: the acknowledged frame's own work
            elif camera.acks_consumed == self._acks_released:
                return False  # no acknowledgement due at this frame (the first frames_ahead frames)
            else:
                self._handle_inbox(camera.mavlink_expected)
                if not self._mavlink_behind():
                    self._acks_released = camera.acks_consumed
                    return False
                now = time.monotonic()
                behind_since = now if behind_since is None else behind_since
                if now - behind_since > camera.config.ack_timeout_s:
                    self._give_up_mavlink_wait(now - behind_since)
                    self._acks_released = camera.acks_consumed
                    return False
            self._wait_held(behind_since is None and camera.connected)
        return True

    def _give_up_mavlink_wait(self, waited_s: float) -> None:
        source, count = self.camera.mavlink_expected
        self.counters["mavlink_wait_timeouts"] += 1
        missing = count - self._received_from[source]
        log.warning(
            "%d of %d MAVLink messages from %d/%d missing after %.1f s: simulation goes on",
            missing, count, *source, waited_s,
        )  # fmt: skip
        self._handle_inbox(self.camera.mavlink_expected)
        self.camera.mavlink_expected = None

    def _wait_held(self, for_camera: bool) -> None:
        """One short wait of a hold: on the camera's acknowledgements, or on the MAVLink link."""
        self._flush_events()
        if time.monotonic() - self._heartbeat_wall_s >= HEARTBEAT_WALL_PERIOD_S:
            self._send_heartbeat(self._last_heartbeat or self._heartbeat_fields())
        if for_camera:
            self.camera.read_acks(0.002)
        else:  # MAVLink behind, or no camera client yet (its MAVLink link comes first)
            self.conn.select(0.002)

    def _handle_inbox(self, upto: tuple[tuple[int, int], int] | None) -> None:
        """Handles queued messages in arrival order: all, or (``upto`` = (source, count)) those up to the
        ``count``-th from ``source``; the first beyond it and everything after stay queued."""
        while self._inbox:
            msg, source, number = self._inbox[0]
            if upto is not None and source == upto[0] and number > upto[1]:
                return
            self._inbox.popleft()
            self._handle(msg, source)
        self._flush_events()

    def _mavlink_behind(self) -> bool:
        """Whether messages the camera client's latest acknowledgement counts have not arrived yet."""
        expected = self.camera.mavlink_expected
        return expected is not None and self._received_from[expected[0]] < expected[1]
