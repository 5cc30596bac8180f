"""The simulated vehicle in a child process: ``sylvan sim serve --camera`` on free loopback ports.

``sylvan fly --pipeline`` flies through :class:`SimProcess`: the simulator (physics, controller, rendering)
runs in the child while this process runs the companion (estimator, mapper, detector, planner), so on two
cores the two overlap. The child serves in lockstep with ``frames_ahead`` frames of latency (1 by default:
it simulates up to the next frame while the companion works on the latest), which keeps the flight
repeatable bit for bit (:mod:`sim.autopilot.server`).

The child gets the flight's scenario as a YAML file, ``--speedup inf``, its log and its exit summary in
``folder``; every wait has a wall deadline (start, stop), and the child is killed when it does not stop in
time.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import yaml

from mapping.errors import SimulationError
from mapping.tasks import SINGLE_THREAD_ENV
from sim.scenario import Scenario

log = logging.getLogger(__name__)

READY_LINE = "simulated ArduCopter"  # what sim.autopilot.cli logs once both ports listen
_ROOT = Path(__file__).resolve().parents[2]  # the checkout the child imports (mission/simulated/ -> root)


class SimProcessError(SimulationError):
    """The served child did not start, or did not stop, within its deadline (the message says which)."""


def free_loopback_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (the child binds it right after)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


class SimProcess:
    """``sylvan sim serve --camera`` for ``scenario`` in a child process; ``with`` stops it.

    Args:
        scenario: the world to serve (its camera size included).
        folder: where the scenario YAML, the child's log (``server.log``) and summary go (created).
        frames_ahead: lockstep frames the simulation runs ahead of the companion.
        start_timeout_s: wall seconds for the child to listen on both ports.

    Attributes:
        vehicle_url, camera_url: the child's MAVLink and camera stream (``tcp:127.0.0.1:PORT``).

    Raises:
        SimProcessError: the child exited or did not listen within ``start_timeout_s``.
    """

    def __init__(
        self, scenario: Scenario, folder: str | Path, frames_ahead: int = 1, start_timeout_s: float = 120.0
    ) -> None:
        self.folder = Path(folder).resolve()  # the child runs in the repository root: no relative paths
        self.folder.mkdir(parents=True, exist_ok=True)
        world = self.folder / "served_world.yaml"
        world.write_text(yaml.safe_dump(scenario.model_dump(mode="json")))
        self.vehicle_url = f"tcp:127.0.0.1:{free_loopback_port()}"
        self.camera_url = f"tcp:127.0.0.1:{free_loopback_port()}"
        self.summary_path = self.folder / "server_summary.json"
        self.log_path = self.folder / "server.log"
        command = [sys.executable, "-m", "mission.cli", "sim", "serve", "--world", str(world)]
        command += ["--speedup", "inf", "--listen", self.vehicle_url, "--camera", self.camera_url]
        command += ["--frames-ahead", str(int(frames_ahead)), "--summary", str(self.summary_path)]
        # One thread per numeric library: the child has one core of two, the companion the other.
        env = {**os.environ, **SINGLE_THREAD_ENV}
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(_ROOT), env.get("PYTHONPATH", "")) if p)
        self._log = self.log_path.open("w")
        self.process = subprocess.Popen(
            command, cwd=_ROOT, env=env, stdout=self._log, stderr=subprocess.STDOUT
        )
        try:
            self._wait_ready(start_timeout_s)
        except BaseException:
            self.stop()
            raise

    def _wait_ready(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise SimProcessError(
                    f"the served vehicle exited with {self.process.returncode} at start: see {self.log_path}"
                )
            if READY_LINE in self.log_path.read_text(errors="replace"):
                log.info("served vehicle (pid %d) on %s, camera %s", self.process.pid, *self.urls)
                return
            time.sleep(0.1)
        raise SimProcessError(
            f"the served vehicle did not listen within {timeout_s:.0f} s: see {self.log_path}"
        )

    @property
    def urls(self) -> tuple[str, str]:
        return self.vehicle_url, self.camera_url

    def stop(self, timeout_s: float = 30.0) -> dict:
        """Stops the child (SIGTERM, then SIGKILL after ``timeout_s``) and returns its exit summary ({} when
        it wrote none)."""
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
        try:
            self.process.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            log.error("the served vehicle did not stop within %.0f s: killed", timeout_s)
            self.process.kill()
            self.process.wait(timeout=timeout_s)
        finally:
            self._log.close()
        if not self.summary_path.is_file():
            return {}
        return json.loads(self.summary_path.read_text())

    def __enter__(self) -> SimProcess:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
