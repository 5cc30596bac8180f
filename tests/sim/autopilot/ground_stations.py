"""Real ground stations (MAVSDK-Python's native binding, MAVProxy through a pty) flying ``sylvan sim serve``.

Each driver flies the same pilot's session, step by step, each step with a deadline: connect and read the
parameters, take off, go to a lat/lon point, upload a mission with a speed change, download and compare it,
fly AUTO to its end, change WPNAV_SPEED and see the speed change, RTL, land and disarm. It returns a
:class:`FlightRecord` of the steps (wall seconds each) and of what the client itself observed (speeds,
positions), which the tests assert on and ``bench/ground_stations.py`` prints. Points are given in metres
east/north of home and converted with :class:`mapping.frames.LocalTangentPlane`.

A failed step raises :class:`StepFailed` naming the step. Both clients are test-only dependencies.
"""

from __future__ import annotations

import json
import math
import os
import re
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from mapping.frames import LocalTangentPlane
from sim.scenario import Scenario

SPEEDUP = 10.0
ALTITUDE_M = 5.0
WP_RADIUS_M = 2.0
GOTO_EN_M = (0.0, 20.0)
MISSION_EN_M = ((20.0, 20.0), (20.0, 0.0))  # the speed changes to MISSION_SPEED_MPS between them
MISSION_SPEED_MPS = 3.0
NEW_WPNAV_SPEED_CMS = 400
# A shorter RTL (the steps are the same): return at the present height, the slow descent from 1 m only.
SETUP_PARAMS = {"RTL_ALT": 300.0, "LAND_ALT_LOW": 100.0}


class StepFailed(AssertionError):
    """A step of the flight did not complete in its deadline (or was refused)."""


@dataclass
class FlightRecord:
    """What one client's session did and observed.

    Attributes:
        steps: step name -> wall seconds it took (in order).
        cruise_mps: leg name -> median ground speed the client saw in the middle third of the leg.
        errors_m: point name -> horizontal distance from the point when the client saw the vehicle stop.
        held_m: largest distance from the last waypoint over the hold after the mission's end.
        download_matches: the downloaded mission equals the uploaded one (commands, positions, speed).
        home_error_m: distance from home after landing.
    """

    steps: dict[str, float] = field(default_factory=dict)
    cruise_mps: dict[str, float] = field(default_factory=dict)
    errors_m: dict[str, float] = field(default_factory=dict)
    held_m: float = math.nan
    download_matches: bool = False
    home_error_m: float = math.nan


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


class ServedVehicle:
    """``sylvan sim serve --listen tcp:127.0.0.1:PORT`` of a scenario, in another process (the contract).

    Args:
        scenario: the world (written as YAML into ``folder``).
        folder: scenario, log and summary go here.
        speedup: simulated seconds per wall second.
    """

    def __init__(self, scenario: Scenario, folder: Path, speedup: float = SPEEDUP) -> None:
        self.folder = Path(folder)
        world = self.folder / "served_world.yaml"
        world.write_text(yaml.safe_dump(scenario.model_dump(mode="json")))
        self.port = free_port()
        self.url = f"tcp:127.0.0.1:{self.port}"
        command = [sys.executable, "-m", "mission.cli", "sim", "serve", "--listen", self.url]
        command += ["--world", str(world), "--speedup", str(speedup)]
        command += ["--summary", str(self.folder / "summary.json")]
        command += ["--transcript", str(self.folder / "transcript.json")]
        repo = Path(__file__).resolve().parents[3]
        self._log = (self.folder / "serve.log").open("w")
        self.process = subprocess.Popen(command, cwd=repo, stdout=self._log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline:  # listening once a connect succeeds... and is closed again:
            if self.process.poll() is not None:  # the vehicle then waits for the real client
                raise StepFailed(f"sylvan sim serve exited {self.process.returncode}: see {self._log.name}")
            try:
                with socket.create_connection(("127.0.0.1", self.port), timeout=0.2):
                    break
            except OSError:
                time.sleep(0.1)
        else:
            raise StepFailed("sylvan sim serve did not listen within 30 s")
        time.sleep(0.3)  # the vehicle notices the probe's disconnection before the client connects

    def close(self) -> dict:
        """Stops the vehicle (SIGTERM); returns its exit summary ({} if it wrote none)."""
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        self._log.close()
        summary, transcript = self.folder / "summary.json", self.folder / "transcript.json"
        self.summary = json.loads(summary.read_text()) if summary.is_file() else {}
        self.transcript = json.loads(transcript.read_text()) if transcript.is_file() else []
        return self.summary

    def __enter__(self) -> ServedVehicle:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _wait(condition, timeout_s: float, step: str, period_s: float = 0.02):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(period_s)
    raise StepFailed(f"step {step!r}: not done within {timeout_s:.0f} s")


def cruise_speed(
    samples: list[tuple], start_en, end_en, window_s: tuple[float, float] | None = None
) -> float:
    """Median speed of the samples (east/north m, speed m/s[, wall time s]) in the middle third of a leg,
    on its line (and within ``window_s``, wall times, when given)."""
    start, end = np.asarray(start_en, float), np.asarray(end_en, float)
    direction = (end - start) / np.linalg.norm(end - start)
    length = np.linalg.norm(end - start)
    speeds = []
    for position, speed, *stamp in samples:
        if window_s is not None and not window_s[0] <= stamp[0] <= window_s[1]:
            continue
        along = float((position - start) @ direction)
        across = float(np.linalg.norm(position - start - along * direction))
        if length / 3 <= along <= 2 * length / 3 and across < 1.0:
            speeds.append(speed)
    if len(speeds) < 3:
        raise StepFailed(f"only {len(speeds)} speed samples in the middle of the leg {start_en} -> {end_en}")
    return float(np.median(speeds))


class _Steps:
    """Times each step into a FlightRecord."""

    def __init__(self, record: FlightRecord) -> None:
        self.record = record

    def __call__(self, name: str):
        steps = self

        class _Step:
            def __enter__(self):
                self.t0 = time.monotonic()

            def __exit__(self, kind, error, tb):
                if error is None:
                    steps.record.steps[name] = time.monotonic() - self.t0
                elif not isinstance(error, StepFailed):
                    raise StepFailed(f"step {name!r}: {type(error).__name__}: {error}") from error

        return _Step()


# ------------------------------------------------------------------------------------------------ MAVSDK
def fly_mavsdk(url: str) -> FlightRecord:
    """The pilot's session with MAVSDK-Python 4 (native binding) on ``url`` (``tcp:HOST:PORT``)."""
    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.action import Action
    from mavsdk.plugins.mission import Mission
    from mavsdk.plugins.mission.mission import MissionItem, MissionPlan
    from mavsdk.plugins.mission_raw import MissionRaw
    from mavsdk.plugins.mission_raw.mission_raw import MissionItem as RawItem
    from mavsdk.plugins.param import Param
    from mavsdk.plugins.telemetry import Telemetry

    record, step = FlightRecord(), None
    step = _Steps(record)
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        with step("connect"):
            sdk.add_any_connection("tcpout://" + url.split(":", 1)[1])
            system = sdk.first_autopilot(15.0)
            if system is None:
                raise StepFailed("step 'connect': no autopilot within 15 s")
            action, telemetry, param = Action(system), Telemetry(system), Param(system)
            mission, raw = Mission(system), MissionRaw(system)
        with step("health"):
            _wait(
                lambda: (h := telemetry.health()).is_global_position_ok and h.is_home_position_ok,
                20,
                "health",
            )
            home = telemetry.home()
            plane = LocalTangentPlane(home.latitude_deg, home.longitude_deg, home.absolute_altitude_m)
        with step("parameters"):
            if param.get_param_float("WPNAV_SPEED") != 500.0:
                raise StepFailed("step 'parameters': WPNAV_SPEED is not ArduCopter's 500 cm/s")
            for name, value in SETUP_PARAMS.items():
                param.set_param_float(name, value)

        def east_north() -> np.ndarray:
            p = telemetry.position()
            return plane.to_enu(p.latitude_deg, p.longitude_deg, plane.alt_m)[:2]

        def speed() -> float:
            v = telemetry.velocity_ned()
            return math.hypot(v.north_m_s, v.east_m_s)

        def fly_to(target_en, seconds: float, name: str, stop: bool = True) -> list:
            """Samples until the vehicle is within WPNAV_RADIUS of the target (and stopped there)."""
            samples = []

            def there():
                samples.append((east_north(), speed()))
                near = np.linalg.norm(samples[-1][0] - target_en) < WP_RADIUS_M
                return near and (samples[-1][1] < 0.3 or not stop)

            _wait(there, seconds, name, period_s=0.01)
            if stop:
                record.errors_m[name] = float(np.linalg.norm(east_north() - target_en))
            return samples

        def global_of(east_north_m) -> tuple[float, float]:
            lat, lon, _ = plane.to_wgs84(np.array([*east_north_m, 0.0]))
            return lat, lon

        with step("arm and take off"):
            action.set_takeoff_altitude(ALTITUDE_M)
            action.arm()
            action.takeoff()
            _wait(lambda: telemetry.position().relative_altitude_m > ALTITUDE_M - 0.3, 20, "take off")
        with step("go to a lat/lon point"):
            start = east_north()
            lat, lon = global_of(GOTO_EN_M)
            action.goto_location(lat, lon, home.absolute_altitude_m + ALTITUDE_M, math.nan)
            samples = fly_to(np.array(GOTO_EN_M), 30, "goto")
            record.cruise_mps["goto at WPNAV_SPEED 500"] = cruise_speed(samples, start, GOTO_EN_M)
        with step("upload a mission with a speed change"):
            nan = math.nan
            no_camera, no_action = MissionItem.CameraAction.NONE, MissionItem.VehicleAction.NONE
            plan = [  # the Mission plugin's form (its DO_CHANGE_SPEED travels in MAV_FRAME_MISSION)
                MissionItem(
                    *global_of(en), ALTITUDE_M, MISSION_SPEED_MPS, False, nan, nan, no_camera,
                    nan, nan, nan, nan, nan, no_action,
                )
                for en in MISSION_EN_M
            ]  # fmt: skip
            mission.upload_mission(MissionPlan(plan))
            items = _raw_mission(RawItem, plane, home)
            raw.upload_mission(items)  # ArduPilot's form: home first (MAVSDK's Mission plugin omits it)
        with step("download and compare"):
            back = raw.download_mission()
            record.download_matches = _same_mission(items, back)
            if not record.download_matches:
                raise StepFailed("step 'download and compare': the downloaded mission differs")
        with step("fly AUTO to the end"):
            start = east_north()
            raw.start_mission()
            samples = fly_to(np.array(MISSION_EN_M[0]), 30, "waypoint 1", stop=False)  # passed through
            samples += fly_to(np.array(MISSION_EN_M[1]), 40, "last waypoint")
            record.cruise_mps["mission leg 1 (WPNAV_SPEED)"] = cruise_speed(samples, start, MISSION_EN_M[0])
            record.cruise_mps["mission leg 2 (DO_CHANGE_SPEED 3)"] = cruise_speed(samples, *MISSION_EN_M)
            _wait(lambda: raw.is_mission_finished(), 10, "mission finished")
            held = [np.linalg.norm(east_north() - MISSION_EN_M[1]) for _ in range(50) if not time.sleep(0.02)]
            record.held_m = float(max(held))
        with step("change WPNAV_SPEED and fly"):
            param.set_param_float("WPNAV_SPEED", float(NEW_WPNAV_SPEED_CMS))
            start = east_north()
            lat, lon = global_of(GOTO_EN_M)
            action.goto_location(lat, lon, home.absolute_altitude_m + ALTITUDE_M, math.nan)
            samples = fly_to(np.array(GOTO_EN_M), 40, "goto after WPNAV_SPEED")
            record.cruise_mps[f"goto at WPNAV_SPEED {NEW_WPNAV_SPEED_CMS}"] = cruise_speed(
                samples, start, GOTO_EN_M
            )
        with step("RTL, land, disarm"):
            action.return_to_launch()
            _wait(lambda: not telemetry.armed(), 60, "disarm")
            record.home_error_m = float(np.linalg.norm(east_north()))
    finally:
        sdk.destroy()
    return record


def _raw_mission(RawItem, plane: LocalTangentPlane, home) -> list:
    """Home, waypoint 1, DO_CHANGE_SPEED (MAV_FRAME_MISSION), waypoint 2, as MissionRaw items."""
    relative, mission_frame = 6, 2
    rows = [(0, 16, 0.0, 0.0, home.latitude_deg, home.longitude_deg, home.absolute_altitude_m)]
    for i, en in enumerate(MISSION_EN_M):
        lat, lon, _ = plane.to_wgs84(np.array([*en, 0.0]))
        rows.append((relative, 16, 0.0, 0.0, lat, lon, ALTITUDE_M))
        if i == 0:
            rows.append((mission_frame, 178, 1.0, MISSION_SPEED_MPS, 0.0, 0.0, 0.0))
    return [
        RawItem(
            seq, frame, command, int(seq == 0), 1, p1, p2, 0.0, 0.0, round(lat * 1e7), round(lon * 1e7), z, 0
        )
        for seq, (frame, command, p1, p2, lat, lon, z) in enumerate(rows)
    ]


def _same_mission(sent: list, back: list) -> bool:
    """Same commands, positions, altitudes and speed; item 0 is the vehicle's home (not compared)."""
    if len(sent) != len(back):
        return False
    relative = {3, 6}
    for a, b in zip(sent[1:], back[1:], strict=True):
        same_frame = a.frame == b.frame or (a.frame in relative and b.frame in relative) or a.command == 178
        if not (same_frame and a.command == b.command and (a.x, a.y) == (b.x, b.y)):
            return False
        if abs(a.z - b.z) > 1e-3 or abs(a.param2 - b.param2) > 1e-6:
            return False
    return True


# ---------------------------------------------------------------------------------------------- MAVProxy
class _Pilot:
    """MAVProxy on a pty, typed at as a pilot would; every expectation has a deadline."""

    def __init__(self, url: str, folder: Path) -> None:
        import pexpect

        self.pexpect = pexpect
        self.tlog = folder / "mavproxy.tlog"
        env = {
            "PATH": os.path.dirname(sys.executable) + ":/usr/bin:/bin",
            "HOME": str(folder),
            "TERM": "dumb",
        }
        args = [f"--master={url}", f"--state-basedir={folder}", f"--logfile={self.tlog}"]
        self.child = pexpect.spawn(
            os.path.join(os.path.dirname(sys.executable), "mavproxy.py"), args, encoding="utf-8", env=env
        )
        self.child.logfile_read = (folder / "mavproxy.log").open("w")

    def expect(self, pattern: str, timeout_s: float, step: str) -> re.Match:
        try:
            self.child.expect(pattern, timeout=timeout_s)
        except (self.pexpect.TIMEOUT, self.pexpect.EOF):
            raise StepFailed(
                f"step {step!r}: MAVProxy did not print /{pattern}/ within {timeout_s:.0f} s"
            ) from None
        return self.child.match

    def type(
        self, line: str, expect: str | None = None, timeout_s: float = 10.0, step: str = ""
    ) -> re.Match | None:
        self.child.sendline(line)
        return self.expect(expect, timeout_s, step or line) if expect else None

    def value(self, message: str, name: str) -> float:
        match = self.type(f"status {message}", rf"{message} {{[^}}]*\b{name} : (-?[0-9.e+-]+)", 5, message)
        return float(match.group(1))

    def close(self) -> None:
        self.child.sendline("exit")
        self.child.close(force=True)
        self.child.logfile_read.close()


def fly_mavproxy(url: str, folder: Path) -> FlightRecord:
    """The pilot's session with MAVProxy (``mavproxy.py --master URL``), typed through a pty."""
    record = FlightRecord()
    step = _Steps(record)
    folder = Path(folder)
    pilot = _Pilot(url, folder)
    try:
        with step("connect"):
            pilot.expect(r"Received \d+ parameters", 40, "connect")  # MAVFTP refused: PARAM_* at once
        with step("parameters"):
            pilot.type("param show WPNAV_SPEED", r"WPNAV_SPEED\s+500", step="parameters")
            for name, value in SETUP_PARAMS.items():
                pilot.type(f"param set {name} {value:g}")
            lat0 = pilot.value("GLOBAL_POSITION_INT", "lat") * 1e-7
            lon0 = pilot.value("GLOBAL_POSITION_INT", "lon") * 1e-7
            alt0 = pilot.value("GLOBAL_POSITION_INT", "alt") * 1e-3
            plane = LocalTangentPlane(lat0, lon0, alt0)

        def global_of(east_north_m) -> tuple[float, float]:
            lat, lon, _ = plane.to_wgs84(np.array([*east_north_m, 0.0]))
            return lat, lon

        def east_north() -> np.ndarray:
            lat = pilot.value("GLOBAL_POSITION_INT", "lat") * 1e-7
            lon = pilot.value("GLOBAL_POSITION_INT", "lon") * 1e-7
            return plane.to_enu(lat, lon, plane.alt_m)[:2]

        def arrive(target_en, seconds: float, name: str) -> None:
            def there():
                near = np.linalg.norm(east_north() - target_en) < WP_RADIUS_M
                return near and pilot.value("VFR_HUD", "groundspeed") < 0.3

            _wait(there, seconds, name, period_s=0.05)
            record.errors_m[name] = float(np.linalg.norm(east_north() - target_en))

        with step("arm and take off"):
            pilot.type("mode GUIDED", "Mode GUIDED", step="mode GUIDED")
            pilot.type("arm throttle", "ARMED", step="arm")
            pilot.type(f"takeoff {ALTITUDE_M:g}", "NAV_TAKEOFF: ACCEPTED", step="takeoff")
            _wait(
                lambda: pilot.value("GLOBAL_POSITION_INT", "relative_alt") > (ALTITUDE_M - 0.3) * 1e3,
                20,
                "climb",
            )
        with step("go to a lat/lon point"):
            marks = {"goto": (east_north(), GOTO_EN_M, time.time())}  # tlog stamps are wall time
            lat, lon = global_of(GOTO_EN_M)
            pilot.type(f"guided {lat:.7f} {lon:.7f} {ALTITUDE_M:g}", "DO_REPOSITION: ACCEPTED", step="guided")
            arrive(np.array(GOTO_EN_M), 30, "goto")
            marks["goto"] += (time.time(),)
        with step("go to a point as a GUIDED item"):
            pilot.type("set guided_use_reposition 0")
            lat, lon = global_of((0.0, 15.0))
            pilot.type(f"guided {lat:.7f} {lon:.7f} {ALTITUDE_M:g}", "MISSION_ACK: TYPE_MISSION: ACCEPTED")
            arrive(np.array((0.0, 15.0)), 30, "guided item")
            pilot.type("set guided_use_reposition 1")
        plan, back = folder / "mission.txt", folder / "downloaded.txt"
        with step("upload a mission with a speed change"):
            rows = [f"0\t1\t0\t16\t0\t0\t0\t0\t{lat0:.7f}\t{lon0:.7f}\t{alt0:.3f}\t1"]
            lat, lon = global_of(MISSION_EN_M[0])
            rows.append(f"1\t0\t3\t16\t0\t0\t0\t0\t{lat:.7f}\t{lon:.7f}\t{ALTITUDE_M:g}\t1")
            rows.append(f"2\t0\t3\t178\t1\t{MISSION_SPEED_MPS:g}\t-1\t0\t0\t0\t0\t1")
            lat, lon = global_of(MISSION_EN_M[1])
            rows.append(f"3\t0\t3\t16\t0\t0\t0\t0\t{lat:.7f}\t{lon:.7f}\t{ALTITUDE_M:g}\t1")
            plan.write_text("QGC WPL 110\n" + "\n".join(rows) + "\n")
            pilot.type(f"wp load {plan}", r"MISSION_ACK: TYPE_MISSION: ACCEPTED", step="wp load")
        with step("download and compare"):
            pilot.type(f"wp save {back}", r"Saved \d+ waypoints", step="wp save")
            record.download_matches = _same_wpl(plan.read_text(), back.read_text())
            if not record.download_matches:
                raise StepFailed("step 'download and compare': the downloaded mission differs")
        with step("fly AUTO to the end"):
            marks["leg 1"] = (east_north(), MISSION_EN_M[0], time.time())
            pilot.type("mode AUTO", "Mode AUTO", step="mode AUTO")
            pilot.expect("Mission complete", 60, "mission complete")
            arrive(np.array(MISSION_EN_M[1]), 20, "last waypoint")
            marks["leg 1"] += (time.time(),)
            marks["leg 2"] = (*MISSION_EN_M, marks["leg 1"][2], time.time())
            held = [np.linalg.norm(east_north() - MISSION_EN_M[1]) for _ in range(10)]
            record.held_m = float(max(held))
        with step("change WPNAV_SPEED and fly"):
            pilot.type(f"param set WPNAV_SPEED {NEW_WPNAV_SPEED_CMS}")
            pilot.type(
                "param show WPNAV_SPEED", rf"WPNAV_SPEED\s+{NEW_WPNAV_SPEED_CMS}", step="WPNAV_SPEED set"
            )
            pilot.type("mode GUIDED", "Mode GUIDED", step="mode GUIDED")
            marks["goto after"] = (east_north(), GOTO_EN_M, time.time())
            lat, lon = global_of(GOTO_EN_M)
            pilot.type(f"guided {lat:.7f} {lon:.7f} {ALTITUDE_M:g}", "DO_REPOSITION: ACCEPTED", step="guided")
            arrive(np.array(GOTO_EN_M), 40, "goto after WPNAV_SPEED")
            marks["goto after"] += (time.time(),)
        with step("RTL, land, disarm"):
            pilot.type("mode RTL", "Mode RTL", step="mode RTL")
            pilot.expect("Land complete: Disarming", 60, "land")
            pilot.expect("DISARMED", 10, "disarmed")
            record.home_error_m = float(np.linalg.norm(east_north()))
    finally:
        pilot.close()
    samples = _tlog_samples(pilot.tlog, plane)  # what MAVProxy received, as it logged it
    legs = {
        "goto at WPNAV_SPEED 500": "goto",
        "mission leg 1 (WPNAV_SPEED)": "leg 1",
        "mission leg 2 (DO_CHANGE_SPEED 3)": "leg 2",
        f"goto at WPNAV_SPEED {NEW_WPNAV_SPEED_CMS}": "goto after",
    }
    for name, mark in legs.items():
        start, end, t0, t1 = marks[mark]
        record.cruise_mps[name] = cruise_speed(samples, start, end, (t0, t1))
    return record


def _same_wpl(sent: str, back: str) -> bool:
    """QGC WPL files equal in commands, frames, params and positions (item 0, home, not compared)."""
    rows_a = [line.split("\t") for line in sent.strip().splitlines()[2:]]
    rows_b = [line.split("\t") for line in back.strip().splitlines()[2:]]
    if len(rows_a) != len(rows_b):
        return False
    return all(
        a[2:4] == b[2:4] and np.allclose([float(v) for v in a[4:11]], [float(v) for v in b[4:11]], atol=1e-6)
        for a, b in zip(rows_a, rows_b, strict=True)
    )


def _tlog_samples(tlog: Path, plane: LocalTangentPlane) -> list[tuple[np.ndarray, float]]:
    """(east/north m, ground speed m/s, wall time s) of every GLOBAL_POSITION_INT in MAVProxy's log."""
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(tlog))
    samples = []
    while (msg := log.recv_match(type="GLOBAL_POSITION_INT")) is not None:
        east_north = plane.to_enu(msg.lat * 1e-7, msg.lon * 1e-7, plane.alt_m)[:2]
        samples.append((east_north, math.hypot(msg.vx, msg.vy) * 1e-2, msg._timestamp))
    return samples
