"""The simulated autopilot's mission: the MISSION_ITEM_INT transfer protocol and AUTO execution, as ArduPilot.

Protocol (MAVLink mission microservice, as ArduPilot speaks it): upload is MISSION_COUNT from the ground
station, then the vehicle asks for each item with MISSION_REQUEST_INT and ends with MISSION_ACK; download is
MISSION_REQUEST_LIST, MISSION_COUNT from the vehicle, MISSION_REQUEST_INT per item answered with
MISSION_ITEM_INT, and the ground station's MISSION_ACK. Item 0 is always home (ArduPilot convention): a
download reports the vehicle's home there (frame GLOBAL, absolute altitude) even with no mission, and AUTO
skips it. An item that fails :func:`sim.autopilot.mission_items.check_item` refuses the whole upload with
its MAV_MISSION_RESULT and a STATUSTEXT naming the item; the old mission stays. MISSION_ITEM_INT with
``current`` 2 is a GUIDED target (MAVProxy's ``guided`` with ``guided_use_reposition 0``) and ``current`` 3
an altitude change, each answered with MISSION_ACK. Fence and rally transfers are answered as an empty
list (uploads of either are refused as unsupported: the fence is the FENCE_* cylinder).

AUTO executes NAV_TAKEOFF, NAV_WAYPOINT (param1 = hold time, s), NAV_LOITER_UNLIM, NAV_LOITER_TIME,
NAV_LAND, NAV_RETURN_TO_LAUNCH, NAV_DELAY, CONDITION_DELAY, CONDITION_YAW, DO_JUMP and DO_CHANGE_SPEED, at
the WPNAV speeds with WP_YAW_BEHAVIOR (:mod:`sim.autopilot.navigation`). Every NAV item reached is
announced with MISSION_ITEM_REACHED; an intermediate waypoint is reached within WPNAV_RADIUS, the last one
when the vehicle has stopped there. At the end the vehicle holds on the last waypoint, MISSION_CURRENT
keeps pointing at the last item with mission_state COMPLETE (ArduPilot's semantics, never past the end).
"""

from __future__ import annotations

import logging
import math
import time

import numpy as np

from mapping.frames import ned_to_enu
from sim.autopilot import mission_items as items_
from sim.autopilot.connection import mavlink
from sim.autopilot.mission_items import StoredItem, check_item
from sim.autopilot.modes import CopterMode, Severity
from sim.autopilot.navigation import waypoint_setpoint
from sim.controller import PositionSetpoint

log = logging.getLogger(__name__)

MISSION, FENCE, RALLY = 0, 1, 2  # MAV_MISSION_TYPE
TRANSFER_TIMEOUT_S = 5.0
MAX_ITEMS = 700
STOPPED_MPS = 0.3  # the last waypoint is reached when the vehicle is within WPNAV_RADIUS and this slow


class MissionStore:
    """Mission items, the transfer protocol handler and the AUTO executor for one vehicle.

    Args:
        tangent_plane: converts global item positions to world ENU.
        send: callable(name, **fields) that sends a MAVLink message to the ground station.
        clock: wall clock, s.
        flush_events: callable that sends the queued STATUSTEXTs now (a refusal's reason goes before its
            MISSION_ACK, so a ground station can print them together).
    """

    def __init__(self, tangent_plane, send, clock=time.monotonic, flush_events=lambda: None) -> None:
        self.tangent_plane = tangent_plane
        self.send = send
        self.flush_events = flush_events
        self.clock = clock
        self.items: list[StoredItem] = []
        self.current_seq = 0
        self.complete = False
        self._upload: list[StoredItem | None] | None = None
        self._upload_deadline = 0.0
        self._phase_target: np.ndarray | None = None
        self._phase_start_ns: int | None = None
        self._jumps_done: dict[int, int] = {}
        self._yaw_override_rad: float | None = None
        self._nav_target: np.ndarray | None = (
            None  # the last NAV item's target: held by delays and at the end
        )

    # ---------------------------------------------------------------------------------- protocol
    def has_items(self) -> bool:
        return len(self.items) > 1

    @property
    def count(self) -> int:
        """Items including home (always at least home)."""
        return max(len(self.items), 1)

    def handle(self, msg, logic, link_target: tuple[int, int]) -> None:
        """Handles one mission-protocol message addressed to this vehicle."""
        kind = msg.get_type()
        system, component = link_target
        mission_type = getattr(msg, "mission_type", MISSION)
        if kind == "MISSION_COUNT":
            self._start_upload(msg, system, component, logic)
        elif kind in ("MISSION_ITEM_INT", "MISSION_ITEM"):
            if msg.current in (2, 3):
                self._guided_item(msg, system, component, logic)
            else:
                self._receive_item(msg, system, component, logic)
        elif kind == "MISSION_REQUEST_LIST":
            count = self.count if mission_type == MISSION else 0
            self.send(
                "MISSION_COUNT",
                target_system=system,
                target_component=component,
                count=count,
                mission_type=mission_type,
            )
        elif kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            if mission_type != MISSION:
                self._ack(system, component, mavlink.MAV_MISSION_INVALID_SEQUENCE, mission_type)
            else:
                self._send_item(msg.seq, system, component, logic)
        elif kind == "MISSION_CLEAR_ALL":
            if mission_type == MISSION:
                self.items, self.current_seq, self.complete = [], 0, False
            self._ack(system, component, mavlink.MAV_MISSION_ACCEPTED, mission_type)
        elif kind == "MISSION_SET_CURRENT":
            ok, reason = self.set_current(msg.seq)
            if not ok:
                logic.say(Severity.WARNING, reason)
            self.send_current(logic)  # ArduPilot's answer: the current item, changed or not

    def set_current(self, seq: int) -> tuple[bool, str]:
        """Makes ``seq`` current (MISSION_SET_CURRENT, DO_SET_MISSION_CURRENT); returns (accepted, reason)."""
        if not 1 <= seq < len(self.items):
            return False, f"Mission: no item {seq} (1 to {len(self.items) - 1})"
        self.current_seq, self.complete = seq, False
        self._phase_target = self._phase_start_ns = None
        return True, ""

    def send_current(self, logic) -> None:
        """MISSION_CURRENT with ArduPilot's fields (seq never past the last item)."""
        if not self.has_items():
            state = mavlink.MISSION_STATE_NO_MISSION
        elif self.complete:
            state = mavlink.MISSION_STATE_COMPLETE
        elif logic.mode is CopterMode.AUTO:
            state = mavlink.MISSION_STATE_ACTIVE
        else:
            state = mavlink.MISSION_STATE_NOT_STARTED
        self.send(
            "MISSION_CURRENT",
            seq=min(self.current_seq, self.count - 1),
            total=self.count - 1,
            mission_state=state,
            mission_mode=int(logic.mode is CopterMode.AUTO),
        )

    def _ack(self, system: int, component: int, result: int, mission_type: int = MISSION) -> None:
        self.flush_events()
        self.send(
            "MISSION_ACK",
            target_system=system,
            target_component=component,
            type=result,
            mission_type=mission_type,
        )

    def _request(self, seq: int, system: int, component: int) -> None:
        self.send(
            "MISSION_REQUEST_INT",
            target_system=system,
            target_component=component,
            seq=seq,
            mission_type=MISSION,
        )

    def _start_upload(self, msg, system: int, component: int, logic) -> None:
        mission_type = getattr(msg, "mission_type", MISSION)
        if mission_type != MISSION:
            result = mavlink.MAV_MISSION_ACCEPTED if msg.count == 0 else mavlink.MAV_MISSION_UNSUPPORTED
            if msg.count:
                logic.say(Severity.WARNING, "Mission: fence and rally points unsupported (use FENCE_*)")
            self._ack(system, component, result, mission_type)
            return
        if msg.count > MAX_ITEMS:
            logic.say(Severity.WARNING, f"Mission: {msg.count} items, at most {MAX_ITEMS}")
            self._ack(system, component, mavlink.MAV_MISSION_NO_SPACE)
            return
        if msg.count == 0:
            self.items, self.current_seq, self.complete = [], 0, False
            self._ack(system, component, mavlink.MAV_MISSION_ACCEPTED)
            return
        self._upload = [None] * msg.count
        self._upload_deadline = self.clock() + TRANSFER_TIMEOUT_S
        self._request(0, system, component)

    def _receive_item(self, msg, system: int, component: int, logic) -> None:
        if self._upload is None:
            return  # not uploading: a stray item (ArduPilot ignores it too)
        if not 0 <= msg.seq < len(self._upload):
            self._ack(system, component, mavlink.MAV_MISSION_INVALID_SEQUENCE)
            return
        item = StoredItem.from_message(msg)
        result, reason = check_item(item) if msg.seq > 0 else (mavlink.MAV_MISSION_ACCEPTED, "")
        if result != mavlink.MAV_MISSION_ACCEPTED:
            self._upload = None
            logic.say(Severity.WARNING, f"Mission: item {msg.seq}: {reason}")
            self._ack(system, component, result)
            return
        self._upload[msg.seq] = item
        self._upload_deadline = self.clock() + TRANSFER_TIMEOUT_S
        missing = [i for i, stored in enumerate(self._upload) if stored is None]
        if missing:
            self._request(missing[0], system, component)
            return
        self.items = list(self._upload)
        self._upload = None
        self.current_seq, self.complete = 0, False
        logic.say(Severity.INFO, f"Mission: {len(self.items) - 1} items received")
        self._ack(system, component, mavlink.MAV_MISSION_ACCEPTED)

    def _guided_item(self, msg, system: int, component: int, logic) -> None:
        """A GUIDED target (current 2) or altitude change (current 3) sent as a mission item."""
        item = StoredItem.from_message(msg)
        ok = item.frame in items_.GLOBAL_FRAMES | items_.LOCAL_FRAMES and logic.mode is CopterMode.GUIDED
        if ok:
            target = self.item_position_world_m(item, logic)
            if msg.current == 3:  # altitude only: keep the present horizontal target
                target[:2] = logic.guided_target_world_m()[:2]
            ok = bool(np.all(np.isfinite(target))) and logic.guided_position(target, None, auto_yaw=True)
        if not ok:
            logic.say(Severity.WARNING, "Guided: target refused (GUIDED mode, global frame needed)")
        self._ack(system, component, mavlink.MAV_MISSION_ACCEPTED if ok else mavlink.MAV_MISSION_ERROR)

    def _send_item(self, seq: int, system: int, component: int, logic) -> None:
        if not 0 <= seq < self.count:
            self._ack(system, component, mavlink.MAV_MISSION_INVALID_SEQUENCE)
            return
        if seq == 0:  # home, as ArduPilot reports it: absolute altitude in MAV_FRAME_GLOBAL
            lat, lon, alt = self.tangent_plane.to_wgs84(logic.home_world_m)
            item = StoredItem(0, mavlink.MAV_FRAME_GLOBAL, items_.NAV_WAYPOINT, 0, 1, 0, 0, 0, 0, 0, 0, alt)
            item.x, item.y = round(lat * 1e7), round(lon * 1e7)
        else:
            item = self.items[seq]
        self.send(
            "MISSION_ITEM_INT",
            target_system=system,
            target_component=component,
            seq=seq,
            frame=item.download_frame(),
            command=item.command,
            current=int(seq == self.current_seq),
            autocontinue=item.autocontinue,
            param1=item.param1,
            param2=item.param2,
            param3=item.param3,
            param4=item.param4,
            x=item.x,
            y=item.y,
            z=item.z,
            mission_type=MISSION,
        )

    def poll(self) -> None:
        """Abandons an upload whose ground station went quiet."""
        if self._upload is not None and self.clock() > self._upload_deadline:
            log.warning("mission upload timed out")
            self._upload = None

    # ---------------------------------------------------------------------------------- AUTO
    def start(self) -> None:
        """Starts (or restarts after completion) the mission from item 1, or resumes the current item."""
        if self.complete or self.current_seq < 1:
            self.current_seq = 1
        self.complete = False
        self._phase_target = self._phase_start_ns = None
        self._jumps_done = {}
        self._yaw_override_rad = None
        self._nav_target = None

    def item_position_world_m(self, item: StoredItem, logic) -> np.ndarray:
        """Target of a NAV item in world ENU (m); zero lat/lon means 'here'."""
        here = logic.sim.state.position_world_m
        plane = self.tangent_plane
        if item.frame in items_.LOCAL_FRAMES:
            return ned_to_enu(np.array([item.x * 1e-4, item.y * 1e-4, item.z], float))
        if item.frame not in items_.GLOBAL_FRAMES:
            return here.copy()
        if item.x == 0 and item.y == 0:
            xy = here[:2].copy()
        else:
            xy = plane.to_enu(item.x * 1e-7, item.y * 1e-7, plane.alt_m)[:2]
        if item.frame in items_.ABSOLUTE_FRAMES:
            z = float(plane.to_enu(plane.lat_deg, plane.lon_deg, item.z)[2])
        else:  # relative to home (terrain-relative flies as home-relative: the sim has no terrain database)
            z = logic.home_world_m[2] + item.z
        return np.array([xy[0], xy[1], z])

    def _last_nav_seq(self) -> int:
        nav = [i for i, item in enumerate(self.items) if i > 0 and item.command < 100]
        return nav[-1] if nav else len(self.items) - 1

    def _elapsed_s(self, logic) -> float:
        if self._phase_start_ns is None:
            self._phase_start_ns = logic.sim.t_ns
        return (logic.sim.t_ns - self._phase_start_ns) * 1e-9

    def update(self, logic):
        """The AUTO setpoint for this period (advances through the items)."""
        while not self.complete and self.current_seq < len(self.items):
            setpoint = self._run_item(self.items[self.current_seq], logic)
            if setpoint is not None:
                return setpoint
        if not self.complete:
            self.complete = True
            self.current_seq = len(self.items) - 1
            logic.say(Severity.INFO, "Mission complete")
        return waypoint_setpoint(logic, self._hold_target(logic), yaw_rad=None)

    def _run_item(self, item: StoredItem, logic):
        """The setpoint for the current item, or None when it completed (``current_seq`` moved on)."""
        c = item.command
        position = logic.sim.state.position_world_m
        if c == items_.NAV_TAKEOFF:
            if self._phase_target is None:
                self._phase_target = position.copy()
                self._phase_target[2] = logic.home_world_m[2] + item.z
                self._nav_target = self._phase_target
            if logic.height_above_home_m >= 0.95 * item.z:
                return self._advance(logic, reached=True)
            return waypoint_setpoint(logic, self._phase_target, yaw_rad=self._yaw_override_rad)
        if c in (items_.NAV_WAYPOINT, items_.NAV_LOITER_UNLIM, items_.NAV_LOITER_TIME):
            if self._phase_target is None:
                self._phase_target = self._nav_target = self.item_position_world_m(item, logic)
            target = self._phase_target
            distance = float(np.linalg.norm(position - target))
            last = self.current_seq == self._last_nav_seq()
            stopped = float(np.linalg.norm(logic.sim.state.velocity_world_mps)) < STOPPED_MPS
            arrived = distance < logic.config.wp_radius_m and (stopped or not last)
            hold_s = {items_.NAV_WAYPOINT: item.param1, items_.NAV_LOITER_TIME: item.param1}.get(c, math.inf)
            if arrived or self._phase_start_ns is not None:
                if self._phase_start_ns is None:
                    self.send("MISSION_ITEM_REACHED", seq=self.current_seq)
                if self._elapsed_s(logic) >= hold_s:
                    return self._advance(logic, reached=False)
            return waypoint_setpoint(logic, target, yaw_rad=self._yaw_override_rad)
        if c == items_.NAV_LAND:
            if self._phase_target is None:
                self._phase_target = self.item_position_world_m(item, logic)
            if logic.landed:
                self.send("MISSION_ITEM_REACHED", seq=self.current_seq)
                self.complete = True
                logic.disarm("Land complete: Disarming")
                return PositionSetpoint(position.copy())
            horizontal = float(np.hypot(*(position[:2] - self._phase_target[:2])))
            if horizontal > logic.config.wp_radius_m:  # fly there at altitude first, as ArduCopter
                target = np.array([*self._phase_target[:2], position[2]])
                return waypoint_setpoint(logic, target, yaw_rad=self._yaw_override_rad)
            return logic._land(self._phase_target[:2])
        if c == items_.NAV_RETURN_TO_LAUNCH:
            self.send("MISSION_ITEM_REACHED", seq=self.current_seq)
            self.complete = True
            logic._enter(CopterMode.RTL)
            return logic._rtl()
        if c in (items_.NAV_DELAY, items_.CONDITION_DELAY):
            if self._elapsed_s(logic) >= item.param1:
                return self._advance(logic, reached=True)
            return waypoint_setpoint(logic, self._hold_target(logic), yaw_rad=self._yaw_override_rad)
        if c == items_.DO_CHANGE_SPEED:
            ok, reason = logic.change_speed(round(item.param1), item.param2)
            if not ok:
                logic.say(Severity.WARNING, f"Mission: item {self.current_seq}: {reason}")
            return self._advance(logic, reached=True)  # ArduCopter reports DO items done as reached too
        if c == items_.CONDITION_YAW:
            heading_deg = (
                item.param1 if not item.param4 else 90.0 - math.degrees(logic.sim.state.yaw_rad) + item.param1
            )
            self._yaw_override_rad = math.radians(90.0 - heading_deg)  # compass (CW from north) -> ENU
            return self._advance(logic, reached=True)
        if c == items_.DO_JUMP:
            done = self._jumps_done.get(self.current_seq, 0)
            if (item.param2 < 0 or done < item.param2) and 1 <= round(item.param1) < len(self.items):
                self._jumps_done[self.current_seq] = done + 1
                self.current_seq = round(item.param1)
                self._phase_target = self._phase_start_ns = None
                return None
            return self._advance(logic, reached=False)
        logic.say(Severity.WARNING, f"Mission: skipping unsupported command {c}")
        return self._advance(logic, reached=False)

    def _hold_target(self, logic) -> np.ndarray:
        """Where the vehicle holds between NAV items and after the end: the last NAV target, else here."""
        if self._nav_target is None:
            self._nav_target = logic.sim.state.position_world_m.copy()
        return self._nav_target

    def _advance(self, logic, reached: bool):
        """Moves to the next item; after the last one the mission is complete and holds on its target."""
        if reached:
            self.send("MISSION_ITEM_REACHED", seq=self.current_seq)
        self._phase_target, self._phase_start_ns = None, None
        if self.current_seq + 1 >= len(self.items):
            self.complete = True  # stays on the last item, as ArduPilot's MISSION_CURRENT
            logic.say(Severity.INFO, "Mission complete")
            return waypoint_setpoint(logic, self._hold_target(logic), yaw_rad=None)
        self.current_seq += 1
        return None
