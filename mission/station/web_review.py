"""The review pages and their JSON API: the grid of individuals, one individual, decisions, photos.

The grid (``/``) is one page of individuals filtered, sorted and paged by the store in SQL
(:mod:`mission.station.review_queries`); its bulk bar posts the selected individuals to ``/decisions``
(assign each to the detector's guess, assign all to one species, confirm them as one new species, reject).
The keyboard shortcuts, the zoom and the species search are ``static/*.js`` (the pages carry no inline
script: the CSP allows only the station's own files).
"""

from __future__ import annotations

import datetime as dt
import json
import urllib.parse
import uuid

from flask import Blueprint, Response, abort, g, jsonify, redirect, request

from mission.station import review, review_view
from mission.station.review_map import flight_map
from mission.station.review_queries import SORTS, GridQuery
from mission.station.store import ACTIONS, ReviewError, StationStore
from mission.station.web_pages import page

STATUSES = ("pending", "confirmed_new", "assigned", "rejected", "merged")
PAGE_SIZES = (25, 50, 100, 200)
MAX_PAGE = 1000
# The decisions helper's conflict (an individual changed since the page showed it); absent until it lands.
CONFLICT_ERRORS = tuple(e for e in (getattr(review, "DecisionConflictError", None),) if e is not None)
BULK_ACTIONS = ("assign_guess", "assign", "confirm_new", "reject")
SORT_LABELS = {
    "novel": "possible new species first", "time": "oldest first", "newest": "newest first",
    "confidence": "most confident first", "uncertainty": "least sure first", "species": "by species",
}  # fmt: skip


def _bad(message: str):
    abort(400, message)


def grid_query(args) -> GridQuery:
    """The grid's query from the request's arguments; a bad value aborts with 400 saying which."""

    def number(name: str, default, kind=int, low=0, high=10**9):
        raw = args.get(name, "")
        if raw == "":
            return default
        try:
            value = kind(raw)
        except ValueError:
            _bad(f"{name} must be a number")
        return min(max(value, low), high)

    def day(name: str) -> dt.date | None:
        raw = args.get(name, "")
        try:
            return dt.date.fromisoformat(raw) if raw else None
        except ValueError:
            _bad(f"{name} must be a date YYYY-MM-DD")

    status = args.get("status", "pending")
    if status != "all" and status not in STATUSES:
        _bad(f"status must be all or one of {', '.join(STATUSES)}")
    novelty = args.get("novelty", "")
    if novelty not in ("", "new", "known"):
        _bad("novelty must be new or known")
    sort = args.get("sort", "novel")
    if sort not in SORTS:
        _bad(f"sort must be one of {', '.join(SORTS)}")
    return GridQuery(
        status=None if status == "all" else status, species_id=args.get("species") or None,
        novel={"": None, "new": True, "known": False}[novelty],
        min_probability=number("min_probability", None, float, 0.0, 1.0),
        flight_id=args.get("flight") or None, drone_id=args.get("drone") or None,
        date_from=day("from"), date_to=day("to"), sort=sort,
        limit=number("limit", 50, int, 1, MAX_PAGE), offset=number("offset", 0),
    )  # fmt: skip


def _flight(store: StationStore, flight_id: str | None) -> dict | None:
    # The flights API arrives with the lead's flight ingestion; until then the maps draw only individuals.
    if flight_id and hasattr(store, "get_flight"):
        return store.get_flight(flight_id)
    return None


def _map_points(cards: list[dict]) -> list[dict]:
    return [
        {**c, "species_key": c.get("decided_species_id") or c["species_id"] or "",
         "species_label": c["decided"] or c["guess"], "novel": c["novel"] and not c["decided"]}
        for c in cards
    ]  # fmt: skip


def _catalogue_json(catalogue: list[dict]) -> str:
    """The catalogue the species search filters (id, scientific and vernacular name), as JSON."""
    return json.dumps(
        [{"id": c["species_id"], "name": c["scientific_name"], "vernacular": c["vernacular_name"] or ""}
         for c in catalogue]
    )  # fmt: skip


def decide_many(
    store: StationStore, ids: list[str], action: str, username: str, expected: dict[str, int | None], **fields
) -> None:
    """Record one decision on several individuals (the store's bulk decision, once it has one)."""
    if hasattr(store, "decide_many"):
        store.decide_many(ids, action, username, expected=expected, **fields)
        return
    fields.pop("reason", None)
    for sighting_id in ids:
        store.decide(sighting_id, action, username, **fields)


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
        flights = {c["flight_id"] for c in cards if c["flight_id"]}
        flight = _flight(store, query.flight_id or (flights.pop() if len(flights) == 1 else None))
        facets = store.review_facets()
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
            species=species, map=flight_map(_map_points(cards), flight), flight=flight,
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
        expected = {i: int(form[f"seen-{i}"]) if form.get(f"seen-{i}", "").isdigit() else None for i in ids}
        fields = {"note": form.get("note", ""), "reason": form.get("reason") or None}
        try:
            if action == "assign_guess":
                # Each to its own guess: one bulk decision per guessed species.
                by_guess: dict[str, list[str]] = {}
                for sighting_id in ids:
                    guess = (store.get_sighting(sighting_id) or {}).get("species_id")
                    if not guess:
                        raise ReviewError(f"individual {sighting_id} has no species guess to assign it to")
                    by_guess.setdefault(guess, []).append(sighting_id)
                for guess, group in by_guess.items():
                    decide_many(
                        store, group, "assign", g.user, _only(expected, group), species_id=guess, **fields
                    )
            elif action == "confirm_new":
                # One new species for all: the first confirms it, the others are assigned to it.
                decide_many(store, ids[:1], "confirm_new", g.user, _only(expected, ids[:1]),
                            scientific_name=form.get("scientific_name", ""), **fields)  # fmt: skip
                new_species = (store.get_sighting(ids[0]) or {}).get("decided_species_id")
                if ids[1:]:
                    decide_many(store, ids[1:], "assign", g.user, _only(expected, ids[1:]),
                                species_id=new_species, **fields)  # fmt: skip
            else:
                species_id = form.get("species_id") if action == "assign" else None
                decide_many(store, ids, action, g.user, expected, species_id=species_id, **fields)
        except CONFLICT_ERRORS as error:
            return page("error.html", e=error, back=back), 409
        except ReviewError as error:
            return page("error.html", e=error, back=back), 400
        return redirect(back, code=303)

    @bp.get("/sightings/<sighting_id>")
    def detail(sighting_id: str):
        s = sighting_or_404(sighting_id)
        rows, _ = store.review_page(GridQuery(status=None, flight_id=s["flight_id"], limit=300))
        neighbours = [review_view.card(row) for row in rows]
        this = review_view.card({**s, **next((r for r in rows if r["sighting_id"] == sighting_id), {}),
                                 "photos": s["all_photos"]})  # fmt: skip
        if not any(c["sighting_id"] == sighting_id for c in neighbours):
            neighbours.append(this)
        shown = [
            {**p, "box_style": review_view.box_style(p), "label": f"{p['source']} {p['part_index']}"}
            for p in s["all_photos"]
        ]
        main = this["photo"] or (shown[0] if shown else None)
        return page(
            "detail.html", s=s, card=this, photos=shown, main=main,
            main_box=review_view.box_style(main), scores=review_view.score_rows(s["scores"]),
            catalogue_json=_catalogue_json(store.catalogue()), shown_time=review_view.shown_time,
            map=flight_map(_map_points(neighbours), _flight(store, s["flight_id"]), current=sighting_id),
        )  # fmt: skip

    def decide(sighting_id: str, form: dict) -> dict:
        sighting_or_404(sighting_id)
        fields = {k: form.get(k) for k in ("action", "species_id", "scientific_name", "note", "reason")}
        if any(v is not None and not isinstance(v, str) for v in fields.values()):
            raise ReviewError("decision fields must be strings")
        extra = {}
        if hasattr(store, "decide_many"):  # the decisions helper's history: a change needs a reason
            seen = str(form.get("expected_decision_id") or "")
            extra = {
                "reason": fields["reason"] or None,
                "expected_decision_id": int(seen) if seen.isdigit() else None,
            }
        return store.decide(
            sighting_id, fields["action"] or "", g.user, note=fields["note"] or "",
            species_id=fields["species_id"], scientific_name=fields["scientific_name"], **extra,
        )  # fmt: skip

    @bp.post("/sightings/<sighting_id>/decision")
    def decide_form(sighting_id: str):
        form = request.form.to_dict()
        if form.get("action") == "confirm_new":
            # The page's species list belongs to "assign": a new species gets a new id.
            form.pop("species_id", None)
        try:
            decide(sighting_id, form)
        except CONFLICT_ERRORS as error:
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
        except CONFLICT_ERRORS as error:
            return jsonify(error=str(error)), 409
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


def _only(expected: dict[str, int | None], ids: list[str]) -> dict[str, int | None]:
    return {i: expected[i] for i in ids}
