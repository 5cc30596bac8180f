"""``sylvan fly``'s command line: parses its arguments and calls :func:`~mission.simulated.fly.run`.

``sylvan fly [--world SCENARIO.yaml] [--seed N] [--mission MISSION.yaml] --report DIR [--camera-width PX]
[--known-map] [--vehicle URL --camera URL | --pipeline] [--serial-render] [--no-station]
[--station-http HOST:PORT] [--detect-every N] [--save-map PATH] [--load-map PATH]``
flies one simulated survey and writes ``report.md`` / ``report.json`` into ``DIR``; it prints the report's
path and exits 0 when the flight had no collision, 1 otherwise. ``--pipeline`` runs the simulator in a
child process (``sylvan sim serve`` on free loopback ports, one frame of lockstep latency) beside the
companion, so the two overlap on two cores; without it the in-process simulator renders the right image in a
second process (``--serial-render``: in this one). Bad input raises before take-off (see
:func:`~mission.simulated.fly.run`).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from mission.simulated.fly import run


def add_subcommand(subparsers) -> argparse.ArgumentParser:
    """Registers ``fly [--world SCENARIO.yaml] [--seed N] [--mission MISSION.yaml] --report DIR``."""
    parser = subparsers.add_parser("fly", help="fly a simulated survey mission and write a report")
    parser.add_argument("--world", type=Path, default=None, help="scenario YAML (default world when omitted)")
    parser.add_argument("--seed", type=int, default=None, help="overrides the scenario seed")
    parser.add_argument("--mission", type=Path, default=None, help="mission YAML (default: the world's area)")
    parser.add_argument("--report", type=Path, required=True, help="directory for report.md / report.json")
    parser.add_argument("--camera-width", type=int, default=320, help="render width in pixels (default 320)")
    parser.add_argument(
        "--known-map", action="store_true", help="check waypoints against the world's obstacles"
    )
    parser.add_argument(
        "--vehicle", default=None, help="fly over MAVLink the vehicle served there (e.g. tcp:127.0.0.1:5760)"
    )
    parser.add_argument(
        "--camera", default=None, help="with --vehicle: its camera stream (e.g. tcp:127.0.0.1:5770)"
    )
    parser.add_argument(
        "--pipeline",
        action="store_true",
        help="simulate in a child process beside the companion (two cores; one frame of latency)",
    )
    parser.add_argument(
        "--serial-render",
        action="store_true",
        help="render both images in this process (default: the right one in a second process)",
    )
    parser.add_argument(
        "--no-station", action="store_true", help="fly without the detector and the embedded base station"
    )
    parser.add_argument(
        "--station-http",
        default="127.0.0.1:0",
        help="review page address HOST:PORT while flying (default: a free port on 127.0.0.1)",
    )
    parser.add_argument(
        "--detect-every", type=int, default=1, help="run the detector on every N-th frame (default 1)"
    )
    parser.add_argument("--save-map", type=Path, default=None, help="write the flight's survey map there")
    parser.add_argument(
        "--load-map",
        type=Path,
        default=None,
        help="relocalise against this survey map (refused ones are skipped)",
    )
    parser.set_defaults(func=_main)
    return parser


def _main(args) -> int:
    summary = run(
        args.report,
        args.world,
        args.seed,
        args.mission,
        camera_width_px=args.camera_width,
        parallel_render=not args.serial_render,
        known_map=args.known_map,
        vehicle_url=args.vehicle,
        camera_url=args.camera,
        pipeline=args.pipeline,
        station=not args.no_station,
        station_http=args.station_http,
        detect_every_n_frames=args.detect_every,
        save_map=args.save_map,
        load_map=args.load_map,
    )
    print(f"report: {args.report / 'report.md'}")  # noqa: T201 - the command's one line of output
    return 0 if summary.collisions == 0 else 1
