"""The reviewers' web app (Flask) on localhost behind a login: the app, its login wall and its headers.

Every route but ``/login`` needs a valid session cookie: pages redirect to the login, ``/api/``, ``/images/``
and ``/export/`` answer 401. Every POST must carry the session's CSRF token (form field ``csrf_token`` or
header ``X-CSRF-Token``); the login form uses a double-submit cookie. Cookies are HttpOnly and
SameSite=Strict. Templates (``templates/``) are Jinja2 with autoescaping, so sighting text cannot inject
markup. The pages themselves are blueprints: review (:mod:`mission.station.web_review`) and exports
(:mod:`mission.station.web_exports`).
"""

from __future__ import annotations

import hmac
import logging
import re
import secrets

from flask import Flask, Response, g, jsonify, redirect, render_template, request

from mission.station import auth
from mission.station.store import StationStore
from mission.station.web_catalogue import catalogue_blueprint
from mission.station.web_exports import exports_blueprint
from mission.station.web_review import review_blueprint

log = logging.getLogger(__name__)
SESSION_COOKIE = "sylvan_session"
LOGIN_CSRF_COOKIE = "sylvan_login_csrf"


def create_app(store: StationStore) -> Flask:
    """The Flask app over ``store``."""
    app = Flask("sylvan.station", root_path=__file__.rsplit("/", 1)[0])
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

    @app.get("/login")
    def login_form():
        # Reuse the browser's token: a parallel GET (e.g. the favicon, redirected here) must not replace the
        # cookie behind an open form.
        token = request.cookies.get(LOGIN_CSRF_COOKIE, "")
        if not re.fullmatch(r"[A-Za-z0-9_-]{16,64}", token):
            token = secrets.token_urlsafe(16)
        response = Response(render_template("login.html", user=None, login_csrf=token, error=None))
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
            html = render_template(
                "login.html", user=None, login_csrf=expected, error="Wrong user or password"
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

    app.register_blueprint(review_blueprint(store))
    app.register_blueprint(exports_blueprint(store))
    app.register_blueprint(catalogue_blueprint(store))
    return app
