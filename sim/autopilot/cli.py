"""``sylvan sim serve`` and ``sylvan sim sitl-json``: the simulated vehicle's services as commands.

:func:`run` serves a scenario's vehicle as a MAVLink vehicle (:class:`sim.autopilot.server.SimAutopilot`)
until it is interrupted or its time is up, and returns the session's summary; :func:`add_subcommand`
registers both commands on the ``sylvan`` CLI, which only parses arguments and calls :func:`run` or
:func:`sim.sitl_json.run`.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import threading
from pathlib import Path

from sim.autopilot.config import AutopilotConfig
from sim.autopilot.server import SimAutopilot
from sim.camera_server import CameraStreamConfig
from sim.scenario import load_scenario
from sim.sitl_json import run as run_json_backend

log = logging.getLogger(__name__)


def run(
    listen: str = "tcp:127.0.0.1:5760",
    world: str | Path | None = None,
    seed: int | None = None,
    speedup: float = 1.0,
    duration_s: float | None = None,
    config: AutopilotConfig | None = None,
    camera: CameraStreamConfig | None = None,
    camera_width_px: int | None = None,
    summary_path: str | Path | None = None,
    params_path: str | Path | None = None,
    transcript_path: str | Path | None = None,
) -> dict:
    """Serves the world's vehicle as a MAVLink vehicle until interrupted (Ctrl-C, SIGTERM) or ``duration_s``.

    Args:
        camera: also serve the stereo camera (and stream every IMU sample and GPS fix on MAVLink).
        camera_width_px: render width (aspect kept); None keeps the scenario's.
        summary_path: where to write the returned summary as JSON at exit.
        params_path: JSON file that keeps the vehicle's parameters (read at start, written on PARAM_SET).
        transcript_path: where to write, at exit, the requests the ground station sent and the answers
            (:mod:`sim.autopilot.transcript`) as JSON.

    Returns:
        counters of the session (messages received / sent, bad data, camera frames, ...) and the final
        state (position, armed, mode, collisions).
    """
    scenario = load_scenario(world, seed=seed)
    if camera_width_px is not None:
        c = scenario.camera
        height = max(16, round(c.height_px * camera_width_px / c.width_px))
        camera_config = c.model_copy(update={"width_px": int(camera_width_px), "height_px": height})
        scenario = scenario.model_copy(update={"camera": camera_config})
    if camera is not None:
        config = (config or AutopilotConfig()).model_copy(update={"sensor_streams": True})
    with SimAutopilot(
        scenario, listen, config=config, speedup=speedup, camera=camera, params_path=params_path
    ) as autopilot:
        log.info(
            "simulated ArduCopter (sysid %d) on %s, speedup %s", autopilot.config.system_id, listen, speedup
        )
        # SIGTERM (a supervisor, a test) ends the session like Ctrl-C: summary written, ports closed. SIGINT
        # alone would not do: a shell starts background jobs with SIGINT ignored.
        main = threading.current_thread() is threading.main_thread()
        previous = signal.signal(signal.SIGTERM, lambda *_: autopilot.stop()) if main else None
        try:
            autopilot.serve(duration_s)
        except KeyboardInterrupt:
            pass
        finally:
            if main:
                signal.signal(signal.SIGTERM, previous)
        log.info("stopped")
        s = autopilot.sim.state
        summary = {
            "sim_time_s": autopilot.sim.t_s,
            "position_world_m": s.position_world_m.tolist(),
            "armed": autopilot.logic.armed,
            "mode": autopilot.logic.mode.name,
            "landed": autopilot.logic.landed,
            "collisions": len(autopilot.sim.collisions),
            **dict(autopilot.counters),
        }
        if autopilot.camera is not None:
            summary.update({f"camera_{k}": v for k, v in autopilot.camera.counters.items()})
        if transcript_path is not None:
            Path(transcript_path).write_text(json.dumps(list(autopilot.transcript.entries), indent=1))
    if summary_path is not None:
        Path(summary_path).write_text(json.dumps(summary, indent=2))
    return summary


def _cmd_serve(args: argparse.Namespace) -> int:
    camera = None
    if args.camera is not None:
        camera = CameraStreamConfig(
            listen=args.camera,
            lockstep=not args.no_lockstep,
            frames_ahead=args.frames_ahead,
            connect_timeout_s=args.connect_timeout,
        )
    run(
        args.listen,
        args.world,
        args.seed,
        args.speedup,
        args.duration,
        camera=camera,
        camera_width_px=args.camera_width,
        summary_path=args.summary,
        params_path=args.params,
        transcript_path=args.transcript,
    )
    return 0


def _cmd_json_backend(args: argparse.Namespace) -> int:
    run_json_backend(args.listen, args.world, args.seed, args.duration)
    return 0


def add_subcommand(subparsers) -> None:
    """Registers ``sylvan sim serve`` and ``sylvan sim sitl-json`` on the CLI's subparsers."""
    sim = subparsers.add_parser(
        "sim", help="simulated vehicle services (MAVLink autopilot, ArduPilot JSON backend)"
    )
    commands = sim.add_subparsers(dest="sim_command", required=True)
    serve = commands.add_parser(
        "serve", help="serve the simulated vehicle as an ArduCopter-like MAVLink vehicle"
    )
    serve.add_argument(
        "--listen", default="tcp:127.0.0.1:5760", help="tcp:HOST:PORT, udp:HOST:PORT or udpout:HOST:PORT"
    )
    serve.add_argument("--world", type=Path, default=None, help="scenario YAML (default world if omitted)")
    serve.add_argument("--seed", type=int, default=None, help="override the scenario seed")
    serve.add_argument("--speedup", type=float, default=1.0, help="simulated seconds per wall second")
    serve.add_argument("--duration", type=float, default=None, help="stop after this many wall seconds")
    serve.add_argument(
        "--camera", default=None, help="serve the stereo camera on tcp:HOST:PORT (e.g. tcp:127.0.0.1:5770)"
    )
    serve.add_argument("--camera-width", type=int, default=None, help="render width in pixels (aspect kept)")
    serve.add_argument(
        "--no-lockstep", action="store_true", help="do not wait for the camera client's acknowledgements"
    )
    serve.add_argument(
        "--frames-ahead",
        type=int,
        default=0,
        help="lockstep: frames the simulation runs ahead of the companion (a fixed latency; default 0)",
    )
    serve.add_argument(
        "--connect-timeout",
        type=float,
        default=60.0,
        help="lockstep: wall seconds the simulation waits at its start for the camera client (default 60)",
    )
    serve.add_argument("--summary", type=Path, default=None, help="write the session summary JSON here")
    serve.add_argument(
        "--params",
        type=Path,
        default=None,
        help="JSON file keeping this vehicle's parameters across sessions",
    )
    serve.add_argument(
        "--transcript", type=Path, default=None, help="write the ground station's requests and answers here"
    )
    serve.set_defaults(func=_cmd_serve)
    backend = commands.add_parser("sitl-json", help="ArduPilot SITL physics backend (--model JSON)")
    backend.add_argument(
        "--listen", default="127.0.0.1:9002", help="HOST:PORT to receive servo packets on (default: loopback)"
    )
    backend.add_argument("--world", type=Path, default=None, help="scenario YAML (default world if omitted)")
    backend.add_argument("--seed", type=int, default=None, help="override the scenario seed")
    backend.add_argument("--duration", type=float, default=None, help="stop after this many wall seconds")
    backend.set_defaults(func=_cmd_json_backend)
