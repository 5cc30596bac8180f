"""Helpers for tests and benches of the simulated autopilot: free loopback ports, a light world, a vehicle
served in another process."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
from pathlib import Path

import yaml

from sim.scenario import Scenario, load_scenario


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A loopback port that was free a moment ago (TCP by default, ``socket.SOCK_DGRAM`` for UDP)."""
    with socket.socket(socket.AF_INET, kind) as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def light_scenario(seed: int | None = None, camera_px: tuple[int, int] | None = None) -> Scenario:
    """The default world with a small ground texture (the autopilot renders nothing: this saves time).

    Args:
        seed: overrides the scenario's seed.
        camera_px: (width, height) of a small camera for tests of the camera stream.
    """
    scenario = load_scenario(seed=seed)
    terrain = scenario.world.terrain.model_copy(update={"texture_px": 256})
    update = {"world": scenario.world.model_copy(update={"terrain": terrain})}
    if camera_px is not None:
        size = {"width_px": int(camera_px[0]), "height_px": int(camera_px[1])}
        update["camera"] = scenario.camera.model_copy(update=size)
    return scenario.model_copy(update=update)


def clear_scenario(seed: int | None = None) -> Scenario:
    """:func:`light_scenario` without trees: a clear field where low flights meet nothing (rocks and bushes
    stay under 1.5 m)."""
    scenario = light_scenario(seed)
    trees = scenario.world.trees.model_copy(update={"density_per_ha": 0.0})
    return scenario.model_copy(update={"world": scenario.world.model_copy(update={"trees": trees})})


class ServedProcess:
    """``sylvan sim serve --camera`` for a scenario in another process (``--speedup inf``, lockstep).

    Args:
        scenario: the world to serve (written as YAML into ``folder``).
        folder: where the scenario, the server's log and its exit summary go.
        camera_width_px: render width (None: the scenario's).

    Attributes:
        vehicle_url, camera_url: where the vehicle and its camera listen (free loopback ports).
    """

    def __init__(self, scenario: Scenario, folder: Path, camera_width_px: int | None = None) -> None:
        folder = Path(folder).resolve()  # the server runs in the repository root
        world = folder / "served_world.yaml"
        world.write_text(yaml.safe_dump(scenario.model_dump(mode="json")))
        self.vehicle_url, self.camera_url = f"tcp:127.0.0.1:{free_port()}", f"tcp:127.0.0.1:{free_port()}"
        self.summary_path = folder / "server_summary.json"
        command = [sys.executable, "-m", "mission.cli", "sim", "serve", "--world", str(world)]
        command += ["--speedup", "inf", "--listen", self.vehicle_url, "--camera", self.camera_url]
        command += ["--summary", str(self.summary_path)]
        if camera_width_px is not None:
            command += ["--camera-width", str(int(camera_width_px))]
        self._log = (folder / "server.log").open("w")
        repo = Path(__file__).resolve().parents[3]  # tests/sim/autopilot/testing.py -> the repository
        self.process = subprocess.Popen(command, cwd=repo, stdout=self._log, stderr=subprocess.STDOUT)

    def stop(self, timeout_s: float = 30.0) -> dict:
        """Stops the server (SIGTERM) and returns the summary it wrote at exit.

        Raises:
            RuntimeError: it did not stop within ``timeout_s`` (then killed) or wrote no summary.
        """
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
        try:
            self.process.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
            raise RuntimeError(f"the served vehicle did not stop within {timeout_s:.0f} s") from None
        finally:
            self._log.close()
        if not self.summary_path.is_file():
            raise RuntimeError(f"the served vehicle wrote no summary (exit {self.process.returncode})")
        return json.loads(self.summary_path.read_text())
