"""`sylvan fly` with the embedded station: specimens beside a short flight reach the station's store and
review page, georeferenced within a few metres of the truth, once each, and the report lists them."""

from __future__ import annotations

import argparse
import json
import socket

import numpy as np
import pytest
from dwca.read import DwCAReader

from mapping.frames import LocalTangentPlane
from mission.onboard.mission_config import MissionConfig
from mission.simulated.fly import run
from mission.simulated.fly_cli import add_subcommand
from mission.station.exports import build_camtrap_dp, build_dwca
from mission.station.service import Station
from mission.station.store import StationStore
from sim.world import World
from tests.mission.onboard.test_runner import small_forest
from tests.mission.station._review_page import PagePoller, ReviewClient, read_login
from tests.mission.station.camtrap_offline import validate_package

# Sightings of these specimens landed 0.1-1.8 m from the specimen's base centre over 7 flights (the point
# measured is on the side facing the camera; the flight is not bit-for-bit repeatable). False detections in
# this world lie 3 m or more from any specimen.
GEOREF_TOLERANCE_M = 2.5
DWC = "http://rs.tdwg.org/dwc/terms/"


def specimens_beside_the_path():
    """test_fly's forest (seed 11), with three catalogue specimens 2-7 m past the survey's far end.

    The survey flies home -> (-3.5, 0) -> (-7.5, 0) -> home, so the camera faces them on the way out.
    """
    scenario = small_forest(seed=11, density_per_ha=40.0)
    w = scenario.world
    world = w.model_copy(
        update={
            "survey_area": w.survey_area.model_copy(
                update={"xmin_m": -14.0, "xmax_m": -10.0, "ymin_m": -2.5, "ymax_m": 2.5}
            ),
            "specimens": w.specimens.model_copy(
                update={"count": 3, "species": ["sim:cat", "sim:duck", "sim:teddy"]}
            ),
        }
    )
    return scenario.model_copy(update={"world": world})


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.sim
def test_sightings_of_specimens_beside_the_path_reach_the_station(tmp_path):
    scenario = specimens_beside_the_path()
    with World.build(scenario.world, scenario.seed) as world:
        truth = [(o.species_id, o.position_world_m[:2].copy()) for o in world.objects if o.kind == "specimen"]
        home = world.config.home
    assert len(truth) == 3
    mission = MissionConfig(
        area={"vertices": [(-8, -1), (-3, -1), (-3, 1), (-8, 1)]}, line_spacing_m=4.0, inset_m=0.5
    )
    port = _free_port()
    poller = PagePoller(tmp_path / "station_login.txt", period_s=1.0)
    poller.start()
    try:
        summary = run(tmp_path, scenario, mission=mission, progress=False, station_http=f"127.0.0.1:{port}")
    finally:
        poller.stop()
    assert summary.completed and summary.collisions == 0

    # The review page answered during the flight, and showed only sightings of this flight.
    data = json.loads((tmp_path / "report.json").read_text())
    report = data["sightings"]
    ids = [item["sighting_id"] for item in report["items"]]
    assert poller.error is None and poller.pages >= 3, (poller.error, poller.pages)
    assert poller.seen <= set(ids), poller.seen - set(ids)
    assert report["station_url"] == f"http://127.0.0.1:{port}/"

    # Every sighting is in the store exactly once, with all its images; nothing is left undelivered.
    assert len(ids) == len(set(ids)) and ids
    delivery = {k: report[k] for k in ("delivered", "undelivered", "pending_parts", "drain_wait_s", "link")}
    assert report["delivered"] == len(ids) and not report["undelivered"], delivery
    assert report["pending_parts"] == 0
    store = StationStore(tmp_path / "station.db")
    try:
        stored = {row["sighting_id"]: row for row in store.list_sightings(None, 1000)}
    finally:
        store.close()
    assert set(stored) == set(ids)
    for row in stored.values():
        assert len(row["images"]) == len(row["metadata"]["image_sha256"])

    # Each specimen is one individual with its species, within GEOREF_TOLERANCE_M of the truth (the
    # station's row holds the individual's latest state: its first record with the updates applied).
    plane = LocalTangentPlane(home.lat_deg, home.lon_deg, home.alt_m)
    for species, xy in truth:
        errors = [
            float(np.linalg.norm(plane.to_enu(row["lat_deg"], row["lon_deg"], row["alt_m"])[:2] - xy))
            for row in stored.values()
            if not row["novel"] and row["species_id"] == species
        ]
        near = [e for e in errors if e < GEOREF_TOLERANCE_M]
        assert len(near) == 1, f"{species} at {xy}: sightings of it at {sorted(errors)} m"
    assert report["specimens_sighted"] == 3, report["items"]

    # The report lists every sighting; the map shows them.
    text = (tmp_path / "report.md").read_text()
    for sighting_id in ids:
        assert sighting_id[:8] in text
    assert f"{len(ids)} of {len(ids)}" in text

    # After the flight the same database serves every sighting on the review page.
    station = Station(tmp_path / "station.db", http="127.0.0.1:0", link="udp:127.0.0.1:0").start()
    try:
        login = read_login(tmp_path / "station_login.txt")
        host, http_port = station.http_address
        client = ReviewClient(f"http://{host}:{http_port}/", login["username"], login["password"])
        assert set(client.queue_ids()) == set(ids)
    finally:
        station.stop()

    # The flight's exports read back with the real libraries (issue 17): the Camtrap DP package validates
    # with frictionless (offline, against the Camtrap DP 1.0 constraints), and python-dwca-reader finds one
    # occurrence per named individual, each with its photos.
    with StationStore(tmp_path / "station.db") as store:
        package, archive = build_camtrap_dp(store), build_dwca(store)
    report = validate_package(package, tmp_path / "camtrap-dp")
    assert report.valid, report.flatten(["rowNumber", "fieldName", "type", "note"])
    (tmp_path / "dwca.zip").write_bytes(archive)
    with DwCAReader(str(tmp_path / "dwca.zip")) as dwca:
        rows = {row.id.removeprefix("urn:uuid:"): row for row in dwca.rows}
        assert set(rows) == {sid for sid, row in stored.items() if not row["novel"]}
        assert all(row.extensions and row.data[DWC + "scientificName"] for row in rows.values())


def test_no_station_and_station_http_options():
    parser = argparse.ArgumentParser()
    add_subcommand(parser.add_subparsers())
    args = parser.parse_args(["fly", "--report", "out"])
    assert not args.no_station and args.station_http == "127.0.0.1:0"
    assert args.detect_every == 1
    args = parser.parse_args(
        ["fly", "--report", "out", "--no-station", "--station-http", "0.0.0.0:8080", "--detect-every", "3"]
    )
    assert args.no_station and args.station_http == "0.0.0.0:8080" and args.detect_every == 3


def test_bad_station_address_fails_before_take_off(tmp_path):
    with pytest.raises(ValueError, match="127.0.0.1:8080"):
        run(tmp_path, specimens_beside_the_path(), station_http="no-port", progress=False)
    with pytest.raises(ValueError, match="detect_every_n_frames"):
        run(tmp_path, specimens_beside_the_path(), detect_every_n_frames=0, progress=False)
    assert not any(tmp_path.iterdir())
