"""The ``sylvan`` command line. Each subcommand parses arguments and calls a headless ``run`` function."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

log = logging.getLogger("sylvan")


def _cmd_record_survey(args: argparse.Namespace) -> int:
    from sim.scenario import load_scenario
    from sim.scripted_survey import run_scripted_survey

    summary = run_scripted_survey(load_scenario(args.scenario, seed=args.seed), args.out)
    log.info(
        "survey: %.0f s simulated, %.0f m flown, %d/%d waypoints, %d frames, %d collisions, landed=%s",
        summary.duration_s,
        summary.distance_flown_m,
        summary.waypoints_reached,
        summary.waypoints,
        summary.frames,
        len(summary.collisions),
        summary.landed,
    )
    log.info(
        "recording: %s   picture: %s   summary: %s",
        summary.dataset_dir,
        summary.picture,
        Path(args.out) / "summary.json",
    )
    return 0 if not summary.collisions and summary.landed else 1


def _cmd_world_picture(args: argparse.Namespace) -> int:
    from sim.camera import StereoCamera
    from sim.picture import write_world_picture
    from sim.scenario import load_scenario
    from sim.world import World

    scenario = load_scenario(args.scenario, seed=args.seed)
    world = World.build(scenario.world, scenario.seed)
    try:
        path = write_world_picture(world, Path(args.out), camera=StereoCamera(scenario.camera, world))
    finally:
        world.close()
    log.info("wrote %s", path)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sylvan", description="Species-survey drone stack")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    commands = parser.add_subparsers(dest="command", required=True)

    record = commands.add_parser(
        "record-survey", help="fly a scripted (open-loop) survey above the canopy and record the sensors"
    )
    record.add_argument("--scenario", type=Path, default=None, help="scenario YAML (default world if absent)")
    record.add_argument("--seed", type=int, default=None, help="override the scenario seed")
    record.add_argument("--out", type=Path, default=Path("out/survey"), help="output folder")
    record.set_defaults(func=_cmd_record_survey)

    picture = commands.add_parser("world-picture", help="write a top-down map and a camera view of a world")
    picture.add_argument(
        "--scenario", type=Path, default=None, help="scenario YAML (default world if omitted)"
    )
    picture.add_argument("--seed", type=int, default=None, help="override the scenario seed")
    picture.add_argument("--out", type=Path, default=Path("out/world.png"), help="PNG to write")
    picture.set_defaults(func=_cmd_world_picture)

    # Subcommands owned by their modules: each registers its arguments and a headless run().
    from detection import bench, catalogue, train
    from mapping import replay, stereo_calibration
    from mission import fly
    from mission.link import cli as link_cli
    from mission.station import cli as station_cli
    from sim import autopilot

    for module in (
        fly,
        replay,
        stereo_calibration,
        station_cli,
        link_cli,
        autopilot,
        train,
        catalogue,
        bench,
    ):
        module.add_subcommand(commands)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s"
    )
    try:
        return args.func(args)
    except (ValueError, FileNotFoundError) as error:
        # Bad input (scenario, paths): a clear message, not a traceback.
        log.error("%s", error)
        return 2


if __name__ == "__main__":
    sys.exit(main())
