"""The station's web app (Flask) behind a login: the app, its login wall, its throttle and its headers.

Every route but ``/login`` and the static files (style sheet, scripts, icon: no data) needs a valid session
cookie: pages redirect to the login, ``/api/``, ``/images/``
and ``/export/`` answer 401. Every POST must carry the session's CSRF token (form field ``csrf_token`` or
header ``X-CSRF-Token``); the login form uses a double-submit cookie. Cookies are HttpOnly and
SameSite=Strict, and Secure when the request came over HTTPS (TLS, or a trusted proxy's
``X-Forwarded-Proto``). A request whose ``Host`` is not an allowed host is answered 400 (no DNS
rebinding). Templates (``templates/``) are Jinja2 with autoescaping, so sighting text cannot inject markup.

Logins are throttled twice: flask-limiter caps ``POST /login`` per client address (``login_rate``, in this
process's memory), and :class:`~mission.station.throttle.LoginThrottle` locks user names and addresses
after repeated failures (in the database, so across restarts and processes). Either answers HTTP 429 with
``Retry-After`` (seconds). The signed-in user's name is ``g.user``, its role ``g.role``.

The pages themselves are blueprints: review (:mod:`mission.station.web_review`), exports
(:mod:`mission.station.web_exports`), the catalogue (:mod:`mission.station.web_catalogue`) and the admin
page (:mod:`mission.station.web_admin`).
"""

from __future__ import annotations

import hmac
import logging
import math
import re
import secrets
import time
from collections.abc import Iterable, Mapping

from flask import Flask, Response, g, jsonify, redirect, render_template, request
from flask_limiter import Limiter, RequestLimit
from flask_limiter.util import get_remote_address

from mission.station import auth
from mission.station.store import StationStore
from mission.station.throttle import LoginThrottle
from mission.station.web_admin import admin_blueprint
from mission.station.web_catalogue import catalogue_blueprint
from mission.station.web_exports import exports_blueprint
from mission.station.web_review import review_blueprint

log = logging.getLogger(__name__)
SESSION_COOKIE = "sylvan_session"
LOGIN_CSRF_COOKIE = "sylvan_login_csrf"
LOCAL_HOSTS = ("localhost", "127.0.0.1")
LOGIN_RATE = "10 per minute"


def create_app(
    store: StationStore, link_stats: Mapping[str, int] | None = None, *, allowed_hosts: Iterable[str] = (),
    throttle: LoginThrottle | None = None, login_rate: str = LOGIN_RATE,
) -> Flask:  # fmt: skip
    """The Flask app over ``store``.

    Args:
        store: the station's store.
        link_stats: the link receiver's counters by reason (dropped packets: ``malformed``, ``bad_auth``,
            ``replayed``, ``stale_session``...), read live by the admin page; None: no link here.
        allowed_hosts: host names the ``Host`` header may carry besides ``localhost`` and ``127.0.0.1``
            (ports are not compared); others get 400.
        throttle: the login lockout (default: :class:`~mission.station.throttle.LoginThrottle` over
            ``store`` with its default policy).
        login_rate: flask-limiter's cap on ``POST /login`` per client address, e.g. ``"10 per minute"``.
    """
    app = Flask("sylvan.station", root_path=__file__.rsplit("/", 1)[0])
    app.config["MAX_CONTENT_LENGTH"] = 64 * 1024
    app.config["TRUSTED_HOSTS"] = [*LOCAL_HOSTS, *allowed_hosts]
    throttle = throttle or LoginThrottle(store)
    auth.dummy_hash()  # made now, so that no refusal pays for making it

    def login_page(error: str | None, status: int, token: str, retry_after_s: int = 0) -> Response:
        html = render_template("login.html", user=None, login_csrf=token, error=error)
        response = Response(html, status=status)
        if retry_after_s:
            response.headers["Retry-After"] = str(retry_after_s)
        return response

    def too_many(retry_after_s: int) -> Response:
        error = f"Too many failed logins: try again in {retry_after_s} s"
        return login_page(error, 429, request.cookies.get(LOGIN_CSRF_COOKIE, ""), retry_after_s)

    def rate_breached(limit: RequestLimit) -> Response:
        log.warning("login rate %s exceeded from %s", limit.limit, request.remote_addr)
        return too_many(max(1, math.ceil(limit.window.reset_time - time.time())))

    limiter = Limiter(
        get_remote_address, app=app, storage_uri="memory://", headers_enabled=False, on_breach=rate_breached
    )

    def wants_json() -> bool:
        return request.path.startswith(("/api/", "/images/", "/export/"))

    @app.before_request
    def require_login():
        # The login page's own style sheet and icon are the station's static files, which hold no data.
        if request.path == "/login" or request.endpoint == "static":
            return None
        found = auth.lookup_session(store, request.cookies.get(SESSION_COOKIE))
        if found is None:
            if wants_json():
                return jsonify(error="login required"), 401
            return redirect("/login", code=303)
        g.user, g.csrf, g.role = found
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
        if request.is_secure:
            response.headers["Strict-Transport-Security"] = "max-age=31536000"
        return response

    @app.get("/login")
    def login_form():
        # Reuse the browser's token: a parallel GET (e.g. the favicon, redirected here) must not replace the
        # cookie behind an open form.
        token = request.cookies.get(LOGIN_CSRF_COOKIE, "")
        if not re.fullmatch(r"[A-Za-z0-9_-]{16,64}", token):
            token = secrets.token_urlsafe(16)
        response = login_page(None, 200, token)
        response.set_cookie(
            LOGIN_CSRF_COOKIE, token, httponly=True, samesite="Strict", secure=request.is_secure
        )
        return response

    @app.post("/login")
    @limiter.limit(login_rate)
    def login():
        username, password = request.form.get("username", ""), request.form.get("password", "")
        expected = request.cookies.get(LOGIN_CSRF_COOKIE, "")
        sent = request.form.get("csrf_token", "")
        if not expected or not hmac.compare_digest(sent.encode(), expected.encode()):
            return "missing or wrong CSRF token", 403
        address = request.remote_addr or "unknown"
        # A locked login is refused before its password is checked, and not counted again.
        wait_s = throttle.retry_after_s(username, address)
        if wait_s:
            return too_many(wait_s)
        if not auth.authenticate(store, username, password):
            locked_s = throttle.record_failure(username, address)
            log.warning("failed login for %r from %s%s", username[:64], address,
                        f", locked for {locked_s} s" if locked_s else "")  # fmt: skip
            return login_page("Wrong user or password", 401, expected)
        throttle.record_success(username, address)
        token, _ = auth.create_session(store, username)
        response = redirect("/", code=303)
        response.set_cookie(
            SESSION_COOKIE,
            token,
            httponly=True,
            samesite="Strict",
            max_age=12 * 3600,
            secure=request.is_secure,
        )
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
    app.register_blueprint(admin_blueprint(store, throttle, link_stats))
    app.register_blueprint(catalogue_blueprint(store))
    return app
