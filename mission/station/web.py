"""The reviewers' web page and JSON API (Flask), on localhost behind a login.

Every route but ``/login`` needs a valid session cookie: pages redirect to the login, ``/api/``, ``/images/``
and ``/export/`` answer 401. Every POST must carry the session's CSRF token (form field ``csrf_token`` or
header ``X-CSRF-Token``); the login form uses a double-submit cookie. Cookies are HttpOnly and
SameSite=Strict. Templates are Jinja2 with autoescaping, so sighting text cannot inject markup.
"""

# ruff: noqa: E501  (HTML templates read better unwrapped)
from __future__ import annotations

import hmac
import logging
import math
import re
import secrets
import uuid

from flask import Flask, Response, abort, g, jsonify, redirect, render_template_string, request

from mapping.frames import LocalTangentPlane
from mission.station import auth
from mission.station.exports import build_csv, build_dwca
from mission.station.store import ACTIONS, ReviewError, StationStore

log = logging.getLogger(__name__)
SESSION_COOKIE = "sylvan_session"
LOGIN_CSRF_COOKIE = "sylvan_login_csrf"
STATUSES = ("pending", "confirmed_new", "assigned", "rejected", "merged")

_BASE = """<!doctype html><html><head><meta charset="utf-8"><title>Sylvan review</title>
<style>body{font-family:sans-serif;margin:1.5em}table{border-collapse:collapse}td,th{padding:4px 8px;
border-bottom:1px solid #ccc}.novel{color:#a40}img.thumb{width:64px;height:64px;object-fit:cover}
img.burst{max-width:320px;margin:4px}svg{background:#eef3e8;border:1px solid #9a9}</style></head><body>
{% if user %}<form method="post" action="/logout" style="float:right">{{ user }}
<input type="hidden" name="csrf_token" value="{{ csrf }}"><button id="logout">Log out</button></form>{% endif %}
<h1><a href="/">Sylvan review queue</a></h1>{% block body %}{% endblock %}</body></html>"""

_LOGIN = _BASE.replace(
    "{% block body %}{% endblock %}",
    """
{% if error %}<p id="error" style="color:#b00">{{ error }}</p>{% endif %}
<form method="post" action="/login"><input type="hidden" name="csrf_token" value="{{ login_csrf }}">
<p><label>User <input id="username" name="username" autocomplete="username"></label></p>
<p><label>Password <input id="password" name="password" type="password"></label></p>
<button id="login" type="submit">Log in</button></form>""",
)

_QUEUE = _BASE.replace(
    "{% block body %}{% endblock %}",
    """
<p>{% for s in statuses %}<a href="/?status={{ s }}">{{ s }}</a> ({{ counts.get(s, 0) }}) {% endfor %}
| <a id="export-dwca" href="/export/dwca.zip">Darwin Core Archive</a>
| <a id="export-csv" href="/export/occurrences.csv">CSV</a></p>
{{ svg|safe }}
<table id="queue"><tr><th></th><th>time (UTC)</th><th>position</th><th>species / novel</th><th>scores</th>
<th>status</th></tr>{% for s in sightings %}
<tr class="sighting" data-id="{{ s.sighting_id }}"><td>{% if 1 in s.images %}
<img class="thumb" src="/images/{{ s.sighting_id }}/1" alt="thumbnail">{% else %}(image pending){% endif %}</td>
<td><a class="open" href="/sightings/{{ s.sighting_id }}">{{ s.time_utc }}</a>
{% if s.clock_suspect %}<b title="drone clock ahead">⚠ clock</b>{% endif %}</td>
<td>{{ '%.6f'|format(s.lat_deg) }}, {{ '%.6f'|format(s.lon_deg) }} ±{{ '%.0f'|format(s.uncertainty_m) }} m</td>
<td>{% if s.novel %}<span class="novel">possible new species</span>{% else %}{{ s.species_id }}{% endif %}</td>
<td>{% for k, v in s.scores.items() %}{{ k }} {{ '%.2f'|format(v) }} {% endfor %}</td><td>{{ s.status }}</td>
</tr>{% endfor %}</table>""",
)

_DETAIL = _BASE.replace(
    "{% block body %}{% endblock %}",
    """
<h2 id="title">Sighting {{ s.sighting_id }}</h2>
<p>Time {{ s.time_utc }} (received {{ s.received_utc }}{% if s.clock_suspect %}, <b>drone clock ahead by
{{ '%.0f'|format(s.clock_skew_s) }} s</b>{% endif %}) · drone {{ s.drone_id }} · model {{ s.model_version }}</p>
<p>Position {{ '%.7f'|format(s.lat_deg) }}, {{ '%.7f'|format(s.lon_deg) }}, {{ '%.1f'|format(s.alt_m) }} m
± {{ '%.1f'|format(s.uncertainty_m) }} m</p>
<p>{% if s.novel %}<span class="novel">Possible new species</span>{% else %}Detector match: {{ s.species_id }}
{% endif %} · scores: {% for k, v in s.scores.items() %}{{ k }} {{ '%.3f'|format(v) }} {% endfor %}</p>
<p id="status">Status: {{ s.status }}{% if s.scientific_name %} — {{ s.scientific_name }}{% endif %}
{% if s.merged_into %} — the same individual as <a id="survivor" href="/sightings/{{ s.merged_into }}">
{{ s.merged_into }}</a>{% endif %}</p>
<p>Seen {{ s.observations }} time(s){% if s.revision %}, refined {{ s.revision }} time(s) by the drone{% endif %}</p>
{% if s.members %}<h3>Also reported by</h3><ul id="members">{% for m in s.members %}<li class="member">
<a href="/sightings/{{ m.sighting_id }}">{{ m.sighting_id }}</a> · drone {{ m.drone_id }} · {{ m.time_utc }} ·
{{ '%.7f'|format(m.lat_deg) }}, {{ '%.7f'|format(m.lon_deg) }} ± {{ '%.1f'|format(m.uncertainty_m) }} m</li>
{% endfor %}</ul>{% endif %}
{{ svg|safe }}<div id="photos">{% for p in s.all_photos %}<img class="burst"
src="/images/{{ p.link_id }}/{{ p.part_index }}" alt="photo {{ loop.index }}">{% endfor %}
{% if s.images|length < s.part_count - 1 %}<p>
{{ s.part_count - 1 - s.images|length }} image(s) still in transfer</p>{% endif %}</div>
<form method="post" action="/sightings/{{ s.sighting_id }}/decision" id="decide">
<input type="hidden" name="csrf_token" value="{{ csrf }}">
<p><label><input type="radio" name="action" value="confirm_new" id="action-confirm"> Confirm as new species,
name <input name="scientific_name" id="scientific-name" placeholder="Genus sp. nov."></label></p>
<p><label><input type="radio" name="action" value="assign" id="action-assign"> Assign to catalogue species
<select name="species_id" id="species">{% for c in catalogue %}<option value="{{ c.species_id }}"
{% if c.species_id == s.species_id %}selected{% endif %}>{{ c.scientific_name }} ({{ c.species_id }})</option>
{% endfor %}</select></label></p>
<p><label><input type="radio" name="action" value="reject" id="action-reject"> Reject</label></p>
<p><label>Note <textarea name="note" id="note" rows="2" cols="60"></textarea></label></p>
<button type="submit" id="submit-decision">Save decision</button></form>
<h3>Decisions</h3><ul id="decisions">{% for d in s.decisions %}<li>{{ d.decided_utc }} {{ d.username }}:
{{ d.action }} {{ d.scientific_name or '' }} — {{ d.note }}</li>{% endfor %}</ul>""",
)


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


def create_app(store: StationStore) -> Flask:
    """The Flask app over ``store``."""
    app = Flask("sylvan.station")
    app.config["MAX_CONTENT_LENGTH"] = 64 * 1024

    def wants_json() -> bool:
        return request.path.startswith(("/api/", "/images/", "/export/"))

    @app.before_request
    def require_login():
        if request.path == "/login":
            return None
        found = auth.lookup_session(store, request.cookies.get(SESSION_COOKIE))
        if found is None:
            if wants_json():
                return jsonify(error="login required"), 401
            return redirect("/login", code=303)
        g.user, g.csrf = found
        if request.method not in ("GET", "HEAD", "OPTIONS"):
            sent = request.headers.get("X-CSRF-Token") or request.form.get("csrf_token") or ""
            if not hmac.compare_digest(sent.encode(), g.csrf.encode()):
                return jsonify(error="missing or wrong CSRF token"), 403
        return None

    @app.after_request
    def headers(response: Response) -> Response:
        response.headers["X-Frame-Options"] = "DENY"
        response.headers["X-Content-Type-Options"] = "nosniff"
        response.headers["Content-Security-Policy"] = "default-src 'self'; style-src 'self' 'unsafe-inline'"
        response.headers["Cache-Control"] = "no-store"
        return response

    def page(template: str, **context) -> str:
        return render_template_string(template, user=g.get("user"), csrf=g.get("csrf"), **context)

    @app.get("/login")
    def login_form():
        # Reuse the browser's token: a parallel GET (e.g. the favicon, redirected here) must not replace the
        # cookie behind an open form.
        token = request.cookies.get(LOGIN_CSRF_COOKIE, "")
        if not re.fullmatch(r"[A-Za-z0-9_-]{16,64}", token):
            token = secrets.token_urlsafe(16)
        response = Response(render_template_string(_LOGIN, user=None, login_csrf=token, error=None))
        response.set_cookie(LOGIN_CSRF_COOKIE, token, httponly=True, samesite="Strict")
        return response

    @app.post("/login")
    def login():
        username, password = request.form.get("username", ""), request.form.get("password", "")
        expected = request.cookies.get(LOGIN_CSRF_COOKIE, "")
        sent = request.form.get("csrf_token", "")
        if not expected or not hmac.compare_digest(sent.encode(), expected.encode()):
            return "missing or wrong CSRF token", 403
        if not auth.authenticate(store, username, password):
            log.warning("failed login for %r", username[:64])
            html = render_template_string(
                _LOGIN, user=None, login_csrf=expected, error="Wrong user or password"
            )
            return html, 401
        token, _ = auth.create_session(store, username)
        response = redirect("/", code=303)
        response.set_cookie(SESSION_COOKIE, token, httponly=True, samesite="Strict", max_age=12 * 3600)
        response.delete_cookie(LOGIN_CSRF_COOKIE)
        return response

    @app.post("/logout")
    def logout():
        auth.delete_session(store, request.cookies.get(SESSION_COOKIE, ""))
        response = redirect("/login", code=303)
        response.delete_cookie(SESSION_COOKIE)
        return response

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

    @app.get("/")
    def queue():
        sightings = store.list_sightings(
            status_arg(), int_arg("limit", 200, 1000), int_arg("offset", 0, 10**9)
        )
        svg = positions_svg([(s["lat_deg"], s["lon_deg"], s["uncertainty_m"]) for s in sightings])
        return page(_QUEUE, sightings=sightings, statuses=STATUSES, counts=store.counts(), svg=svg)

    @app.get("/sightings/<sighting_id>")
    def detail(sighting_id: str):
        s = sighting_or_404(sighting_id)
        others = [o for o in store.list_sightings(None, 200) if o["sighting_id"] != sighting_id]
        points = [(s["lat_deg"], s["lon_deg"], s["uncertainty_m"])]
        points += [(o["lat_deg"], o["lon_deg"], o["uncertainty_m"]) for o in others]
        return page(_DETAIL, s=s, catalogue=store.catalogue(), svg=positions_svg(points, highlight=0))

    def decide(sighting_id: str, form: dict) -> dict:
        sighting_or_404(sighting_id)
        fields = {k: form.get(k) for k in ("action", "species_id", "scientific_name", "note")}
        if any(v is not None and not isinstance(v, str) for v in fields.values()):
            raise ReviewError("decision fields must be strings")
        return store.decide(
            sighting_id, fields["action"] or "", g.user, note=fields["note"] or "",
            species_id=fields["species_id"], scientific_name=fields["scientific_name"],
        )  # fmt: skip

    @app.post("/sightings/<sighting_id>/decision")
    def decide_form(sighting_id: str):
        form = request.form.to_dict()
        if form.get("action") == "confirm_new":
            # The page's species list belongs to "assign": a new species gets a new id.
            form.pop("species_id", None)
        try:
            decide(sighting_id, form)
        except ReviewError as error:
            return page(
                _BASE.replace("{% block body %}{% endblock %}", "<p id='error'>{{ e }}</p>"), e=error
            ), 400
        return redirect("/", code=303)

    @app.get("/images/<sighting_id>/<int:part_index>")
    def image(sighting_id: str, part_index: int):
        data = store.get_image(sighting_id, part_index) if part_index < 64 else None
        if data is None:
            return jsonify(error="no such image"), 404
        return Response(data, mimetype="image/jpeg")

    @app.get("/api/sightings")
    def api_list():
        return jsonify(
            store.list_sightings(status_arg(), int_arg("limit", 100, 1000), int_arg("offset", 0, 10**9))
        )

    @app.get("/api/sightings/<sighting_id>")
    def api_get(sighting_id: str):
        return jsonify(sighting_or_404(sighting_id))

    @app.post("/api/sightings/<sighting_id>/decision")
    def api_decide(sighting_id: str):
        body = request.get_json(silent=True)
        if not isinstance(body, dict):
            return jsonify(error="body must be a JSON object"), 400
        try:
            return jsonify(decide(sighting_id, body))
        except ReviewError as error:
            return jsonify(error=str(error)), 400

    @app.get("/api/catalogue")
    def api_catalogue():
        return jsonify(store.catalogue())

    @app.get("/api/counts")
    def api_counts():
        return jsonify(store.counts())

    @app.get("/api/actions")
    def api_actions():
        return jsonify(list(ACTIONS))

    @app.get("/export/dwca.zip")
    def export_dwca():
        return Response(
            build_dwca(store), mimetype="application/zip",
            headers={"Content-Disposition": "attachment; filename=sylvan-dwca.zip"},
        )  # fmt: skip

    @app.get("/export/occurrences.csv")
    def export_csv():
        return Response(build_csv(store), mimetype="text/csv")

    return app
