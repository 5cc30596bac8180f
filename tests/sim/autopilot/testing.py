"""Helpers for tests and benches of the simulated autopilot: free loopback ports, light worlds."""

from __future__ import annotations

import socket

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
