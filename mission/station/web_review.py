"""The review pages and their JSON API: the grid of individuals, one individual, decisions, photos.

The grid (``/``) is one page of individuals filtered, sorted and paged by the store in SQL
(:mod:`mission.station.review_queries`); its bulk bar posts the selected individuals to ``/decisions``
(assign each to the detector's guess, assign all to one species, confirm them as one new species, reject,
or validate another reviewer's decisions).
The keyboard shortcuts, the zoom and the species search are ``static/*.js`` (the pages carry no inline
script: the CSP allows only the station's own files).
"""

from __future__ import annotations

import datetime as dt
import json
import math
import urllib.parse
import uuid

from flask import Blueprint, Response, abort, g, jsonify, redirect, request

from mission.station import review_view
from mission.station.review_map import flight_map
from mission.station.review_queries import SORTS, GridQuery
from mission.station.store import ACTIONS, DecisionConflictError, ReviewError, StationStore
from mission.station.web_pages import page

STATUSES = ("pending", "confirmed_new", "assigned", "rejected", "merged")
PAGE_SIZES = (25, 50, 100, 200)
MAX_PAGE = 1000
EMBEDDED_CATALOGUE_MAX = 2000  # species (about 150 kB of JSON)
BULK_ACTIONS = ("assign_guess", "assign", "confirm_new", "reject", "validate")
SORT_LABELS = {
    "novel": "possible new species first", "time": "oldest first", "newest": "newest first",
    "confidence": "most confident first", "uncertainty": "least sure first", "species": "by species",
}  # fmt: skip


def grid_query(args) -> GridQuery:
    """The grid's query from the request's arguments; a bad value aborts with 400 saying which."""

    def number(name: str, default, kind=int, low=0, high=10**9):
        raw = args.get(name, "")
        if raw == "":
            return default
        try:
            value = kind(raw)
        except ValueError:
            value = math.nan
        if not math.isfinite(value):
            abort(400, f"{name} must be a number")
        return min(max(value, low), high)

    def day(name: str) -> dt.date | None:
        raw = args.get(name, "")
        try:
            return dt.date.fromisoformat(raw) if raw else None
        except ValueError:
            abort(400, f"{name} must be a date YYYY-MM-DD")

    status = args.get("status", "pending")
    if status != "all" and status not in STATUSES:
        abort(400, f"status must be all or one of {', '.join(STATUSES)}")
    novelty = args.get("novelty", "")
    if novelty not in ("", "new", "known"):
        abort(400, "novelty must be new or known")
    sort = args.get("sort", "novel")
    if sort not in SORTS:
        abort(400, f"sort must be one of {', '.join(SORTS)}")
    return GridQuery(
        status=None if status == "all" else status, species_id=args.get("species") or None,
        novel={"": None, "new": True, "known": False}[novelty],
        min_probability=number("min_probability", None, float, 0.0, 1.0),
        flight_id=args.get("flight") or None, drone_id=args.get("drone") or None,
        date_from=day("from"), date_to=day("to"), sort=sort,
        limit=number("limit", 50, int, 1, MAX_PAGE), offset=number("offset", 0),
    )  # fmt: skip


def _map_points(cards: list[dict]) -> list[dict]:
    return [
        {**c, "species_key": c.get("decided_species_id") or c["species_id"] or "",
         "species_label": c["decided"] or c["guess"], "novel": c["novel"] and not c["decided"]}
        for c in cards
    ]  # fmt: skip


def _catalogue_json(catalogue: list[dict]) -> str | None:
    """The catalogue the species search filters in the page (id, scientific and vernacular name), as JSON;
    None for a catalogue too large to send with every page (the search then asks ``/api/species``)."""
    if len(catalogue) > EMBEDDED_CATALOGUE_MAX:
        return None
    return json.dumps(
        [{"id": c["species_id"], "name": c["scientific_name"], "vernacular": c["vernacular_name"] or ""}
         for c in catalogue]
    )  # fmt: skip


def review_blueprint(store: StationStore) -> Blueprint:
    """The review routes over ``store`` (behind the app's login wall)."""
    bp = Blueprint("review", __name__)

    def status_arg() -> str | None:
        status = request.args.get("status", "pending")
        if status == "all":
            return None
        if status not in STATUSES:
            abort(400, f"status must be all or one of {', '.join(STATUSES)}")
        return status

    def int_arg(name: str, default: int, high: int) -> int:
        try:
            value = int(request.args.get(name, default))
        except ValueError:
            abort(400, f"{name} must be an integer")
        return min(max(value, 0), high)

    def sighting_or_404(sighting_id: str) -> dict:
        try:
            uuid.UUID(sighting_id)
        except ValueError:
            abort(404)
        found = store.get_sighting(sighting_id)
        if found is None:
            abort(404)
        return found

    @bp.get("/")
    def queue():
        query = grid_query(request.args)
        rows, total = store.review_page(query)
        cards = [review_view.card(row) for row in rows]
        # The base layer: the flight filtered on, or the one flight every card on the page is of.
        flight_ids = {c["flight_id"] for c in cards if c["flight_id"]}
        flight_id = query.flight_id or (next(iter(flight_ids)) if len(flight_ids) == 1 else None)
        flight = store.get_flight(flight_id) if flight_id else None
        facets = store.review_facets()
        flight_options = [
            (fid, f"{drone} · {review_view.shown_time(started)}" if drone else fid)
            for fid, drone, started in facets["flights"]
        ]
        catalogue = store.catalogue()
        species = sorted(
            ((c["species_id"], review_view.species_label(c["scientific_name"], c["vernacular_name"], None))
             for c in catalogue), key=lambda item: item[1].lower(),
        )  # fmt: skip
        args = {k: v for k, v in request.args.items() if v != ""}

        def link(**changes) -> str:
            return "/?" + urllib.parse.urlencode({**args, **{k: v for k, v in changes.items()}})

        return page(
            "queue.html", cards=cards, total=total, q=query, args=args, link=link, statuses=STATUSES,
            counts=store.counts(), sorts=SORT_LABELS, page_sizes=PAGE_SIZES, facets=facets,
            species=species, flight_options=flight_options, map=flight_map(_map_points(cards), flight),
            back=urllib.parse.urlencode(args), catalogue_json=_catalogue_json(catalogue),
        )  # fmt: skip

    @bp.post("/decisions")
    def decide_bulk():
        form = request.form
        ids = [i for i in form.getlist("id") if _is_uuid(i)]
        action = form.get("action", "")
        back = "/?" + urllib.parse.urlencode(urllib.parse.parse_qsl(form.get("back", "")))
        if not ids:
            return page("error.html", e="select at least one individual"), 400
        if action not in BULK_ACTIONS:
            return page("error.html", e=f"action must be one of {', '.join(BULK_ACTIONS)}"), 400
        # The decision each card showed (empty: undecided), so a stale page overwrites nothing.
        expected = {i: form.get(f"seen-{i}") or None for i in ids}
        fields = {"note": form.get("note", ""), "reason": form.get("reason") or None}
        try:
            if action == "assign_guess":
                store.assign_to_guesses(ids, g.user, expected=expected, **fields)
            else:
                store.decide_many(
                    ids, action, g.user, species_id=form.get("species_id") if action == "assign" else None,
                    scientific_name=form.get("scientific_name") or None, expected=expected, fetch=False,
                    **fields,
                )  # fmt: skip
        except DecisionConflictError as error:
            return page("error.html", e=error, back=back), 409
        except ReviewError as error:
            return page("error.html", e=error, back=back), 400
        return redirect(back, code=303)

    @bp.get("/sightings/<sighting_id>")
    def detail(sighting_id: str):
        s = sighting_or_404(sighting_id)
        (row,), _ = store.review_page(GridQuery(status=s["status"], sighting_id=sighting_id))
        this = review_view.card({**row, "photos": s["all_photos"]})
        # The map: its flight's individuals, or (no flight known) its drone's of that day.
        if s["flight_id"]:
            around = GridQuery(status=None, flight_id=s["flight_id"], limit=300)
        else:
            day = dt.date.fromisoformat(s["time_utc"][:10])
            around = GridQuery(status=None, drone_id=s["drone_id"], date_from=day, date_to=day, limit=300)
        neighbours = [review_view.card(r) for r in store.review_page(around)[0]]
        if not any(c["sighting_id"] == sighting_id for c in neighbours):
            neighbours.append(this)
        shown = [
            {**p, "box_style": review_view.box_style(p), "label": f"{p['source']} {p['part_index']}"}
            for p in s["all_photos"]
        ]
        main = this["photo"] or (shown[0] if shown else None)
        flight = store.get_flight(s["flight_id"]) if s["flight_id"] else None
        return page(
            "detail.html", s=s, card=this, photos=shown, main=main,
            main_box=review_view.box_style(main), scores=review_view.score_rows(s["scores"]),
            catalogue_json=_catalogue_json(store.catalogue()), shown_time=review_view.shown_time,
            map=flight_map(_map_points(neighbours), flight, current=sighting_id),
        )  # fmt: skip

    def decide(sighting_id: str, form: dict) -> dict:
        sighting_or_404(sighting_id)
        fields = {k: form.get(k) for k in ("action", "species_id", "scientific_name", "note", "reason")}
        if any(v is not None and not isinstance(v, str) for v in fields.values()):
            raise ReviewError("decision fields must be strings")
        # The decision the reviewer saw: absent or empty for an undecided individual, so a stale page
        # cannot overwrite a decision it never showed.
        expected = form.get("expected_decision_id")
        if isinstance(expected, bool) or not isinstance(expected, str | int | None):
            raise ReviewError("expected_decision_id must be a decision id or empty")
        return store.decide(
            sighting_id, fields["action"] or "", g.user, note=fields["note"] or "",
            species_id=fields["species_id"], scientific_name=fields["scientific_name"],
            expected_decision_id=expected, reason=fields["reason"],
        )  # fmt: skip

    @bp.post("/sightings/<sighting_id>/decision")
    def decide_form(sighting_id: str):
        form = request.form.to_dict()
        if form.get("action") == "confirm_new":
            # The page's species list belongs to "assign": a new species gets a new id.
            form.pop("species_id", None)
        try:
            decide(sighting_id, form)
        except DecisionConflictError as error:
            return page("error.html", e=error, back=f"/sightings/{sighting_id}"), 409
        except ReviewError as error:
            return page("error.html", e=error, back=f"/sightings/{sighting_id}"), 400
        return redirect("/", code=303)

    @bp.get("/images/<sighting_id>/<int:part_index>")
    def image(sighting_id: str, part_index: int):
        data = store.get_image(sighting_id, part_index) if part_index < 64 else None
        if data is None:
            return jsonify(error="no such image"), 404
        return Response(data, mimetype="image/jpeg")

    @bp.get("/api/sightings")
    def api_list():
        return jsonify(
            store.list_sightings(status_arg(), int_arg("limit", 100, 1000), int_arg("offset", 0, 10**9))
        )

    @bp.get("/api/sightings/<sighting_id>")
    def api_get(sighting_id: str):
        return jsonify(sighting_or_404(sighting_id))

    @bp.post("/api/sightings/<sighting_id>/decision")
    def api_decide(sighting_id: str):
        body = request.get_json(silent=True)
        if not isinstance(body, dict):
            return jsonify(error="body must be a JSON object"), 400
        try:
            return jsonify(decide(sighting_id, body))
        except DecisionConflictError as error:
            return jsonify(error=str(error), current_decision=error.current), 409
        except ReviewError as error:
            return jsonify(error=str(error)), 400

    @bp.get("/api/catalogue")
    def api_catalogue():
        return jsonify(store.catalogue())

    @bp.get("/api/counts")
    def api_counts():
        return jsonify(store.counts())

    @bp.get("/api/actions")
    def api_actions():
        return jsonify(list(ACTIONS))

    return bp


def _is_uuid(text: str) -> bool:
    try:
        uuid.UUID(text)
    except ValueError:
        return False
    return True
