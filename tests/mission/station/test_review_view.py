"""The review pages' words and map: probability bands, times, boxes, and the flight map's geometry."""

from __future__ import annotations

import numpy as np
import pytest

from mission.station.review_map import NOVEL_COLOUR, flight_map
from mission.station.review_view import best_photo, box_style, probability_words, shown_time, species_label
from tests.mission.station._records import at


@pytest.mark.parametrize(
    ("probability", "words"),
    [(1.0, "very likely"), (0.9, "very likely"), (0.899, "likely"), (0.7, "likely"), (0.5, "possible"),
     (0.499, "unsure"), (0.0, "unsure"), (None, "unsure")],
)  # fmt: skip
def test_probability_in_words(probability, words):
    assert probability_words(probability) == words


def test_times_names_and_boxes_as_a_reviewer_reads_them():
    assert shown_time("2026-09-21T14:21:20.123456Z") == "2026-09-21 14:21:20 UTC"
    assert shown_time("2026-09-21T16:21:20+02:00") == "2026-09-21 14:21:20 UTC"
    assert (
        species_label("Sciurus vulgaris", "red squirrel", "shared:squirrel")
        == "Sciurus vulgaris (red squirrel)"
    )
    assert species_label(None, None, "gone:1") == "unknown species gone:1"
    assert box_style({"box": [0.1, 0.2, 0.5, 0.9]}) == "left:10.00%;top:20.00%;width:40.00%;height:70.00%"
    assert box_style({"box": [-1, 0.2, 2, 0.9]}).startswith("left:0.00%;top:20.00%;width:100.00%")
    assert box_style({"box": None}) is None and box_style({"box": [0.5, 0.5, 0.4, 0.6]}) is None
    own = [{"source": "sighting", "part_index": i} for i in (1, 2)]
    assert best_photo(own)["part_index"] == 1
    assert best_photo([*own, {"source": "update", "part_index": 1, "revision": 3}])["source"] == "update"
    assert best_photo([]) is None


def _individual(sighting_id, east_m, north_m, species, novel=False):
    lat, lon = at(east_m, north_m)
    return {"sighting_id": sighting_id, "lat_deg": lat, "lon_deg": lon, "uncertainty_m": 2.0, "novel": novel,
            "species_key": species, "species_label": species.upper()}  # fmt: skip


def test_flight_map_north_up_one_scale_area_and_track_under_the_individuals():
    area = [at(*p) for p in [(0, 0), (100, 0), (100, 50), (0, 50)]]
    flight = {"area_latlon_deg": area, "track_latlon_deg": [at(10, 10), at(90, 10), at(90, 40)]}
    individuals = [_individual("a", 10, 10, "fox"), _individual("b", 90, 40, "wolf")]
    individuals.append(_individual("c", 50, 25, "x", novel=True))
    picture = flight_map(individuals, flight, current="b")
    corners = np.array([[float(v) for v in p.split(",")] for p in picture.area.split()])
    # North up, east right, one scale: the 100 x 50 m area is twice as wide as high.
    assert corners[1, 0] > corners[0, 0] and corners[2, 1] < corners[1, 1]
    width, height = np.ptp(corners, axis=0)
    assert width / height == pytest.approx(2.0, rel=0.01)
    assert all(0 <= v <= picture.width for v in corners[:, 0]) and len(picture.track.split()) == 3
    points = {p.sighting_id: p for p in picture.points}
    assert points["a"].x == pytest.approx(corners[0, 0] + width / 10, abs=0.5) and points["b"].current
    assert points["c"].colour == NOVEL_COLOUR and points["a"].colour != points["b"].colour
    assert picture.legend == [(points["a"].colour, "FOX"), (points["b"].colour, "WOLF"),
                              (NOVEL_COLOUR, "possible new species")]  # fmt: skip
    assert flight_map([], None) is None
