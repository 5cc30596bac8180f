"""Renders the right camera in a child process that holds its own copy of the world.

TinyRenderer is a single-threaded software rasteriser, and it is most of the simulator's cost. With a second
core, rendering cam1 in a child process while the parent renders cam0 nearly halves the time of a stereo
pair. The child builds the same world from the same config and seed (``World.build`` is deterministic), so
its images are identical to what the parent would render. Objects added to the parent's world after it was
built (test markers) are not in the copy.
"""

from __future__ import annotations

import multiprocessing as mp

import numpy as np

START_TIMEOUT_S = 120.0
RENDER_TIMEOUT_S = 30.0


def _serve(conn, world_config_json: str, seed: int, camera_config_json: str) -> None:
    from sim.camera import StereoCamera, StereoCameraConfig
    from sim.world import World, WorldConfig

    world = World.build(WorldConfig.model_validate_json(world_config_json), seed)
    camera = StereoCamera(StereoCameraConfig.model_validate_json(camera_config_json), world)
    conn.send("ready")
    try:
        while (T_world_body := conn.recv()) is not None:
            conn.send(camera.render_right(T_world_body))
    except EOFError:  # the parent went away
        pass
    finally:
        world.close()


class RightImageWorker:
    """A child process answering body poses with right-camera images.

    Args:
        world_config_json, seed, camera_config_json: what the child needs to rebuild the world and camera.
    """

    def __init__(self, world_config_json: str, seed: int, camera_config_json: str) -> None:
        context = mp.get_context("spawn")  # never fork a process that holds a pybullet client
        self._conn, child_conn = context.Pipe()
        self._process = context.Process(
            target=_serve, args=(child_conn, world_config_json, seed, camera_config_json), daemon=True
        )
        self._process.start()
        child_conn.close()
        if self._receive(START_TIMEOUT_S, "start") != "ready":
            raise RuntimeError("right-image render worker sent an unexpected greeting")

    def _receive(self, timeout_s: float, what: str):
        if not self._conn.poll(timeout_s):
            self.close()
            raise TimeoutError(f"right-image render worker did not {what} within {timeout_s:.0f} s")
        try:
            return self._conn.recv()
        except EOFError:
            self.close()
            raise RuntimeError(
                f"right-image render worker died (exit code {self._process.exitcode})"
            ) from None

    def submit(self, T_world_body: np.ndarray) -> None:
        """Starts rendering the right image for a body pose (4x4, FLU in ENU)."""
        self._conn.send(np.asarray(T_world_body, dtype=float))

    def collect(self) -> np.ndarray:
        """Waits for the image of the last submitted pose (RGB uint8 HxWx3)."""
        return self._receive(RENDER_TIMEOUT_S, "render")

    def close(self) -> None:
        if self._process.is_alive():
            try:
                self._conn.send(None)
            except (BrokenPipeError, OSError):
                pass
            self._process.join(5.0)
            if self._process.is_alive():
                self._process.terminate()
                self._process.join(5.0)
        self._conn.close()
