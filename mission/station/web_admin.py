"""The admin page (admins only): accounts and roles, login lockouts, the link's dropped-packet counters.

``GET /admin`` shows them; its forms post to ``/admin/users`` (add), ``/admin/users/<name>/role``,
``/admin/users/<name>/disable``, ``/admin/users/<name>/enable``, ``/admin/users/<name>/remove`` and
``/admin/unlock`` (forget one login counter), each answering with a redirect to ``/admin`` or, for a refused
change, the page with the reason and 400. The same facts as JSON: ``/api/admin/users``,
``/api/admin/login-failures`` and ``/api/admin/link-stats`` (the receiver's counters by reason).
"""

from __future__ import annotations

from collections.abc import Mapping

from flask import Blueprint, g, jsonify, redirect, request

from mission.station import auth
from mission.station.store import StationStore
from mission.station.throttle import LoginThrottle
from mission.station.web_pages import page

# The receiver's counters of packets it dropped (the others count work done); shown first.
DROPPED = ("malformed", "bad_auth", "replayed", "stale_session", "unexpected", "store_full")


def _link_counts(link_stats: Mapping[str, int] | None) -> dict[str, int] | None:
    if link_stats is None:
        return None
    counts = dict(link_stats)  # one copy: the receiver's thread goes on counting
    return {name: counts.get(name, 0) for name in DROPPED} | dict(sorted(counts.items()))


def admin_blueprint(
    store: StationStore, throttle: LoginThrottle, link_stats: Mapping[str, int] | None = None
) -> Blueprint:
    """The admin routes over ``store`` (behind the app's login wall, each also behind
    :func:`~mission.station.auth.require_admin`)."""
    bp = Blueprint("admin", __name__)

    def admin_page(error: str | None = None, status: int = 200):
        html = page(
            "admin.html", users=auth.list_users(store), roles=auth.ROLES, failures=throttle.entries(),
            link=_link_counts(link_stats), dropped=DROPPED, error=error,
        )  # fmt: skip
        return html, status

    def change(action, *args):
        try:
            action(store, *args)
        except auth.AccountError as error:
            return admin_page(str(error), 400)
        return redirect("/admin", code=303)

    @bp.get("/admin")
    @auth.require_admin
    def admin():
        return admin_page()

    @bp.post("/admin/users")
    @auth.require_admin
    def add_user():
        form = request.form
        role = form.get("role", auth.REVIEWER)
        return change(auth.add_user, form.get("username", ""), form.get("password", ""), role)

    @bp.post("/admin/users/<username>/role")
    @auth.require_admin
    def set_role(username: str):
        return change(auth.set_role, username, request.form.get("role", ""))

    @bp.post("/admin/users/<username>/disable")
    @auth.require_admin
    def disable(username: str):
        if username == g.user:
            return admin_page("you cannot disable your own account", 400)
        return change(auth.set_disabled, username, True)

    @bp.post("/admin/users/<username>/enable")
    @auth.require_admin
    def enable(username: str):
        return change(auth.set_disabled, username, False)

    @bp.post("/admin/users/<username>/remove")
    @auth.require_admin
    def remove(username: str):
        if username == g.user:
            return admin_page("you cannot remove your own account", 400)
        return change(auth.remove_user, username)

    @bp.post("/admin/unlock")
    @auth.require_admin
    def unlock():
        throttle.unlock(request.form.get("key", ""))
        return redirect("/admin", code=303)

    @bp.get("/api/admin/users")
    @auth.require_admin
    def users_json():
        return jsonify(auth.list_users(store))

    @bp.get("/api/admin/login-failures")
    @auth.require_admin
    def failures_json():
        return jsonify(throttle.entries())

    @bp.get("/api/admin/link-stats")
    @auth.require_admin
    def link_stats_json():
        counts = _link_counts(link_stats)
        return jsonify(counts if counts is not None else {})

    return bp
