"""The review pages and their JSON API: the queue of individuals, one individual, decisions, photos."""

# ruff: noqa: E501  (SVG strings read better unwrapped)
from __future__ import annotations

import math
import uuid

from flask import Blueprint, Response, abort, g, jsonify, redirect, request

from mapping.frames import LocalTangentPlane
from mission.station.store import ACTIONS, DecisionConflictError, ReviewError, StationStore
from mission.station.web_pages import page

STATUSES = ("pending", "confirmed_new", "assigned", "rejected", "merged")


def positions_svg(
    points: list[tuple[float, float, float]], highlight: int | None = None, size_px: int = 360
) -> str:
    """A local map (no tiles: none can be fetched here) of (lat_deg, lon_deg, uncertainty_m) in ENU metres."""
    if not points:
        return ""
    lat0, lon0 = points[0][0], points[0][1]
    plane = LocalTangentPlane(lat0, lon0, 0.0)
    enu = [plane.to_enu(lat, lon, 0.0)[:2] for lat, lon, _ in points]
    extent = max(
        [10.0] + [abs(c) + u for (c_e, c_n), (_, _, u) in zip(enu, points, strict=True) for c in (c_e, c_n)]
    )
    scale = (size_px / 2 - 10) / extent
    parts = [f'<svg id="map" width="{size_px}" height="{size_px}" viewBox="0 0 {size_px} {size_px}">']
    for index, ((east, north), (_, _, unc)) in enumerate(zip(enu, points, strict=True)):
        x, y = size_px / 2 + east * scale, size_px / 2 - north * scale
        colour = "#c30" if index == highlight else "#264"
        if math.isfinite(x) and math.isfinite(y):
            parts.append(f'<circle cx="{x:.1f}" cy="{y:.1f}" r="{max(unc * scale, 1):.1f}" fill="{colour}" '
                         'fill-opacity="0.15" stroke="none"/>')  # fmt: skip
            parts.append(f'<circle class="pt" cx="{x:.1f}" cy="{y:.1f}" r="3" fill="{colour}"/>')
    bar_m = 10 ** math.floor(math.log10(extent))
    parts.append(f'<line x1="10" y1="{size_px - 10}" x2="{10 + bar_m * scale:.1f}" y2="{size_px - 10}" '
                 f'stroke="#000"/><text x="12" y="{size_px - 14}" font-size="11">{bar_m:g} m · N up</text></svg>')  # fmt: skip
    return "".join(parts)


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
        sightings = store.list_sightings(
            status_arg(), int_arg("limit", 200, 1000), int_arg("offset", 0, 10**9)
        )
        svg = positions_svg([(s["lat_deg"], s["lon_deg"], s["uncertainty_m"]) for s in sightings])
        return page("queue.html", sightings=sightings, statuses=STATUSES, counts=store.counts(), svg=svg)

    @bp.get("/sightings/<sighting_id>")
    def detail(sighting_id: str):
        s = sighting_or_404(sighting_id)
        others = [o for o in store.list_sightings(None, 200) if o["sighting_id"] != sighting_id]
        points = [(s["lat_deg"], s["lon_deg"], s["uncertainty_m"])]
        points += [(o["lat_deg"], o["lon_deg"], o["uncertainty_m"]) for o in others]
        return page("detail.html", s=s, catalogue=store.catalogue(), svg=positions_svg(points, highlight=0))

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
            return page("error.html", e=error), 409
        except ReviewError as error:
            return page("error.html", e=error), 400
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
