"""The catalogue pages and their JSON API: the species list with search, one species, admins' edits.

Every signed-in user may read and search the catalogue (``/api/species?q=`` is the reviewers' species
picker); adding a species, naming one (which makes a provisional name final) and adding reference photos
are an admin's (403 for anyone else). Reference photos are JPEG files of at most
:data:`~mission.station.catalogue_store.MAX_PHOTO_BYTES`, uploaded as ``multipart/form-data`` field
``photo`` (with ``licence``).
"""

from __future__ import annotations

from flask import Blueprint, Response, abort, g, jsonify, redirect, request, url_for

from mission.station import auth
from mission.station.catalogue_store import MAX_PHOTO_BYTES
from mission.station.review import ReviewError
from mission.station.store import StationStore
from mission.station.web_pages import page

SEARCH_LIMIT = 20
# The multipart form around the photo: its other fields and boundaries.
PHOTO_FORM_BYTES = MAX_PHOTO_BYTES + 64 * 1024


def catalogue_blueprint(store: StationStore) -> Blueprint:
    """The catalogue routes over ``store`` (behind the app's login wall)."""
    bp = Blueprint("catalogue", __name__)

    def upload_limit() -> None:
        if request.endpoint == "catalogue.add_photo":
            request.max_content_length = PHOTO_FORM_BYTES

    @bp.record_once
    def first_in_line(state) -> None:
        # The app caps bodies at 64 KiB and its login wall reads the form (for the CSRF token) before any
        # blueprint hook runs: the photo route's own cap must be set before that, so its hook goes first.
        state.app.before_request_funcs.setdefault(None, []).insert(0, upload_limit)

    def species_or_404(species_id: str) -> dict:
        found = store.species(species_id) if len(species_id) <= 128 else None
        if found is None or found["removed"]:
            abort(404)
        return found

    def text(source, name: str) -> str | None:
        value = source.get(name)
        if value is not None and not isinstance(value, str):
            raise ReviewError(f"{name} must be a string")
        return value

    def limit_arg() -> int:
        try:
            return min(max(int(request.args.get("limit", SEARCH_LIMIT)), 1), 1000)
        except ValueError:
            abort(400, "limit must be an integer")

    @bp.get("/catalogue")
    def listing():
        query = request.args.get("q", "")[:200]
        found = store.search_species(query, limit_arg() if "limit" in request.args else 1000)
        return page("catalogue.html", species=found, q=query, is_admin=g.role == auth.ADMIN)

    @bp.post("/catalogue")
    @auth.require_admin
    def add():
        try:
            added = store.create_species(
                text(request.form, "scientific_name") or "", text(request.form, "vernacular_name"), g.user,
                species_id=text(request.form, "species_id"),
            )  # fmt: skip
        except ReviewError as error:
            return page("error.html", e=error), 400
        return redirect(url_for("catalogue.species", species_id=added["species_id"]), code=303)

    @bp.get("/catalogue/<species_id>")
    def species(species_id: str):
        return page("catalogue_species.html", c=species_or_404(species_id), is_admin=g.role == auth.ADMIN)

    @bp.post("/catalogue/<species_id>")
    @auth.require_admin
    def edit(species_id: str):
        species_or_404(species_id)
        try:
            form = request.form
            store.edit_species(
                species_id, text(form, "scientific_name") or "", text(form, "vernacular_name"), g.user
            )
        except ReviewError as error:
            return page("error.html", e=error), 400
        return redirect(url_for("catalogue.species", species_id=species_id), code=303)

    @bp.post("/catalogue/<species_id>/photos")
    @auth.require_admin
    def add_photo(species_id: str):
        species_or_404(species_id)
        upload = request.files.get("photo")
        try:
            store.add_species_photo(
                species_id, upload.read(MAX_PHOTO_BYTES + 1) if upload else b"", g.user,
                licence=text(request.form, "licence"),
            )  # fmt: skip
        except ReviewError as error:
            return page("error.html", e=error), 400
        return redirect(url_for("catalogue.species", species_id=species_id), code=303)

    @bp.get("/catalogue/photos/<int:photo_id>")
    def photo(photo_id: int):
        data = store.species_photo(photo_id) if photo_id < 2**62 else None
        if data is None:
            abort(404)
        return Response(data, mimetype="image/jpeg")

    @bp.get("/api/species")
    def api_search():
        return jsonify(store.search_species(request.args.get("q", "")[:200], limit_arg()))

    @bp.get("/api/species/<species_id>")
    def api_species(species_id: str):
        return jsonify(species_or_404(species_id))

    def json_body() -> dict:
        body = request.get_json(silent=True)
        if not isinstance(body, dict):
            raise ReviewError("body must be a JSON object")
        return body

    @bp.post("/api/species")
    @auth.require_admin
    def api_add():
        try:
            body = json_body()
            added = store.create_species(
                text(body, "scientific_name") or "", text(body, "vernacular_name"), g.user,
                species_id=text(body, "species_id"),
            )  # fmt: skip
        except ReviewError as error:
            return jsonify(error=str(error)), 400
        return jsonify(added), 201

    @bp.post("/api/species/<species_id>")
    @auth.require_admin
    def api_edit(species_id: str):
        species_or_404(species_id)
        try:
            body = json_body()
            return jsonify(
                store.edit_species(
                    species_id, text(body, "scientific_name") or "", text(body, "vernacular_name"), g.user
                )
            )
        except ReviewError as error:
            return jsonify(error=str(error)), 400

    return bp
