"""Helpers for tests and benches of the simulated autopilot: free loopback ports and a light world."""

from __future__ import annotations

import socket

from sim.scenario import Scenario, load_scenario


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A loopback port that was free a moment ago (TCP by default, ``socket.SOCK_DGRAM`` for UDP)."""
    with socket.socket(socket.AF_INET, kind) as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def light_scenario(seed: int | None = None) -> Scenario:
    """The default world with a small ground texture (the autopilot renders nothing: this saves time)."""
    scenario = load_scenario(seed=seed)
    terrain = scenario.world.terrain.model_copy(update={"texture_px": 256})
    return scenario.model_copy(update={"world": scenario.world.model_copy(update={"terrain": terrain})})
