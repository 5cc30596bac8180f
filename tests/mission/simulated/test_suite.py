"""`sylvan suite`: the same world flown twice is bit-identical; bad suite files, baselines of another suite
and Ray addresses that do not answer are refused with the reason; compare finds a regression;
a finished run resumes without flying."""

from __future__ import annotations

import json
import multiprocessing
import os
import shutil
import signal
import socket
import threading
import time
from html.parser import HTMLParser

import cv2
import pytest

from mapping.errors import ConfigError, SimulationError
from mission.cli import main
from mission.simulated.suite_compare import compare
from mission.simulated.suite_config import validate_suite
from mission.simulated.suite_page import THUMBNAIL_PX, write_page
from mission.simulated.suite_run import run_suite
from mission.simulated.suite_world import WALL_CLOCK_FIELDS

# One short world: a 5 m x 2 m survey near home in seed 11's sparse forest, cut at 12 s of mission time.
TINY = {
    "name": "tiny",
    "survey_xy_m": [(-9, -2), (-2, -2), (-2, 2), (-9, 2)],
    "line_spacing_m": 4.0,
    "max_mission_s": 12.0,
}


def tiny_suite(seeds: str = "11", **changes):
    return validate_suite({**TINY, "worlds": [{"seeds": seeds}], **changes})


def without_wall_clock(data: dict) -> dict:
    return {k: v for k, v in data.items() if k not in WALL_CLOCK_FIELDS}


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    """The tiny suite flown twice into two folders, each world in a fresh worker process."""
    root = tmp_path_factory.mktemp("suite")
    for name in ("a", "b"):
        run_suite(tiny_suite(), root / name, progress=False)
    return root / "a", root / "b"


@pytest.mark.sim
def test_the_same_world_twice_is_bit_identical(two_runs):
    a, b = two_runs
    row_a, row_b = (json.loads((d / "summary.json").read_text())["worlds"][0] for d in (a, b))
    assert "failed" not in row_a, row_a.get("failed")
    assert len(row_a["flight_digest"]) == 64
    assert row_a["flight_digest"] == row_b["flight_digest"]
    assert row_a["map_digest"] == row_b["map_digest"]
    # The whole report, byte for byte, but for the figures measured on the wall clock.
    report_a, report_b = (json.loads((d / row_a["key"] / "report.json").read_text()) for d in (a, b))
    assert json.dumps(without_wall_clock(report_a)) == json.dumps(without_wall_clock(report_b))
    assert without_wall_clock(row_a) == without_wall_clock(row_b)
    for field in (
        "seed",
        "collisions",
        "waypoints_reached",
        "waypoints_reachable",
        "path_ratio",
        "ate_rmse_m",
    ):
        assert field in row_a
    assert (a / "junit.xml").read_text().count("<testcase") == 1


@pytest.mark.sim
def test_compare_passes_identical_runs_and_fails_a_regression(two_runs, tmp_path, capsys):
    a, b = two_runs
    assert main(["suite", "compare", str(a), str(b)]) == 0
    assert "0 regression(s)" in capsys.readouterr().out
    worse = tmp_path / "worse"
    shutil.copytree(b, worse)
    summary = json.loads((worse / "summary.json").read_text())
    summary["worlds"][0]["ate_rmse_m"] += 0.2  # beyond the 0.05 m tolerance
    (worse / "summary.json").write_text(json.dumps(summary))
    assert main(["suite", "compare", str(a), str(worse)]) == 1
    out = capsys.readouterr().out
    assert "REGRESSED" in out and "ate_rmse_m" in out and "1 regression(s)" in out


@pytest.mark.sim
def test_a_finished_run_resumes_without_flying_and_refuses_another_suite(two_runs):
    a, _ = two_runs
    row_file = next((a / "rows").iterdir())
    before = row_file.read_bytes()
    start = time.perf_counter()
    run_suite(tiny_suite(), a, progress=False)
    assert time.perf_counter() - start < 5.0  # nothing flew
    assert row_file.read_bytes() == before
    with pytest.raises(ConfigError, match="max_mission_s: 12.0 != 13.0"):
        run_suite(tiny_suite(max_mission_s=13.0), a, progress=False)


def test_compare_refuses_a_baseline_of_another_suite(tmp_path):
    for name, seeds in (("base", "1-2"), ("cur", "1-3")):
        out = tmp_path / name
        out.mkdir()
        from mission.simulated.suite_run import write_summary

        config = tiny_suite(seeds)
        write_summary(out, config, [])
    with pytest.raises(ConfigError, match=r"worlds: .*'1-2'.*'1-3'"):
        compare(tmp_path / "base", tmp_path / "cur")


@pytest.mark.parametrize(
    ("text", "field"),
    [
        ("worlds: [{seeds: 0-3}]\nnavigators: [dijkstra]\n", "navigators.0"),
        ("worlds: [{seeds: 5-2}]\n", "worlds.0.seeds"),
        ("worlds: [{seeds: 1-x}]\n", "worlds.0.seeds"),
        ("worlds: [{seeds: 1-2}]\ncamera: {width_px: 3}\n", "camera.width_px"),
        ("worlds: [{seeds: 1-2}]\ntolerances: {speed: 1}\n", "tolerances"),
        ("worlds: []\n", "worlds"),
    ],
)
def test_a_bad_suite_file_names_the_field_before_any_world_flies(tmp_path, capsys, caplog, text, field):
    path = tmp_path / "suite.yaml"
    path.write_text(text)
    start = time.perf_counter()
    assert main(["suite", "run", str(path), "--out", str(tmp_path / "out"), "--no-progress"]) == 2
    assert f"field {field}" in caplog.text
    assert not (tmp_path / "out").exists()  # nothing flew, nothing written
    assert time.perf_counter() - start < 10.0


def test_a_ray_address_that_does_not_answer_is_a_clear_error_within_30_s(tmp_path):
    with socket.socket() as s:  # a loopback port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    start = time.perf_counter()
    with pytest.raises(SimulationError, match=f"127.0.0.1:{port} does not answer"):
        run_suite(tiny_suite(), tmp_path / "out", ray=f"127.0.0.1:{port}", progress=False)
    assert time.perf_counter() - start < 30.0
    assert not (tmp_path / "out" / "rows").exists() or not any((tmp_path / "out" / "rows").iterdir())


def test_a_world_that_fails_is_reported_with_the_reason_and_the_suite_goes_on(tmp_path):
    from mission.simulated.suite_pool import fly_worlds
    from mission.simulated.suite_run import write_junit
    from mission.simulated.suite_world import WorldSpec

    # A scenario file that is not there: the worker's flight raises before take-off.
    bad = WorldSpec("missing_world", 3, scenario_file=str(tmp_path / "absent.yaml"))
    rows = [row for _, row in fly_worlds([bad], tmp_path, workers=1)]
    assert len(rows) == 1 and not rows[0]["success"]
    assert "absent.yaml" in rows[0]["failed"]
    write_junit(tmp_path / "junit.xml", "s", rows)
    assert '<error message="' in (tmp_path / "junit.xml").read_text()


class _Page(HTMLParser):
    """The rows, images and links of the suite page."""

    def __init__(self) -> None:
        super().__init__()
        self.rows: list[str] = []
        self.images: list[str] = []
        self.links: list[str] = []

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        if tag == "tr" and "class" in attrs:
            self.rows.append(attrs["class"])
        elif tag == "img":
            self.images.append(attrs["src"])
        elif tag == "a":
            self.links.append(attrs["href"])


@pytest.mark.sim
def test_the_page_shows_each_flown_world_with_its_thumbnail(two_runs):
    out = two_runs[0]
    summary = json.loads((out / "summary.json").read_text())
    page = _Page()
    page.feed((out / "index.html").read_text())
    assert len(page.rows) == len(summary["worlds"]) == 1
    assert page.rows[0] == ("pass" if summary["worlds"][0]["success"] else "fail")
    for src in page.images + page.links:
        assert (out / src).is_file(), src  # every image and link of the page is there
    thumb = cv2.imread(str(out / page.images[0]))
    assert thumb.shape[1] == THUMBNAIL_PX and thumb.std() > 5.0  # a picture, not a blank


def test_the_page_names_why_a_world_failed_or_did_not_fly(tmp_path):
    rows = [
        {"key": "seed001_tangent_bug", "seed": 1, "failed": "SimulationError: boom <b>", "success": False},
        {
            "key": "seed002_tangent_bug",
            "seed": 2,
            "success": False,
            "collisions": 1,
            "waypoints_reached": 2,
            "waypoints_reachable": 4,
        },
    ]
    path = write_page(tmp_path, {"suite": "s", "complete": False, "totals": {"worlds": 2}, "worlds": rows})
    text = path.read_text()
    page = _Page()
    page.feed(text)
    assert page.rows == ["error", "fail"] and page.images == []
    assert "did not fly: SimulationError: boom &lt;b&gt;" in text  # escaped, not markup
    assert "1 collision(s), 2/4 reachable waypoints" in text
    assert "in progress" in text


@pytest.mark.slow  # two flights of the world (~30 s): make test is over its ~10 min
def test_a_world_whose_worker_is_killed_mid_flight_flies_again_to_the_same_result(two_runs, tmp_path):
    from mission.simulated.suite_config import suite_worlds
    from mission.simulated.suite_pool import fly_worlds

    killed: list[int] = []

    def kill_the_first_worker() -> None:
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline and not killed:
            for child in multiprocessing.active_children():
                time.sleep(6.0)  # spawned, imported, flying
                os.kill(child.pid, signal.SIGKILL)
                killed.append(child.pid)
                return
            time.sleep(0.1)

    killer = threading.Thread(target=kill_the_first_worker, daemon=True)
    killer.start()
    rows = [row for _, row in fly_worlds(suite_worlds(tiny_suite()), tmp_path, workers=1)]
    killer.join(timeout=5.0)
    assert killed, "no worker was killed"
    assert len(rows) == 1 and "failed" not in rows[0], rows[0].get("failed")
    first_run = json.loads((two_runs[0] / "summary.json").read_text())["worlds"][0]
    assert rows[0]["flight_digest"] == first_run["flight_digest"]
