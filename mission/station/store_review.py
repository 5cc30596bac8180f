"""The station store's catalogue and review methods (a part of
:class:`~mission.station.store.StationStore`): species, reference embeddings and photos, searching and
editing the catalogue, and reviewers' decisions.

Each opens its own transaction, with the lock keys its job needs, and calls :mod:`mission.station.review` or
:mod:`mission.station.catalogue_store`, whose input errors it raises as
:class:`~mission.station.review.ReviewError`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

from mission.link.catalogue_sync import CatalogueChange
from mission.station import catalogue_store, review, review_queries
from mission.station.catalogue_store import CatalogueInputError
from mission.station.ingest import utc_now_iso
from mission.station.review import ReviewError


class CatalogueAndReview:
    """The catalogue and review methods of the station store (it provides ``lock``, ``db``,
    ``transaction`` and ``get_sighting``)."""

    # -- catalogue ------------------------------------------------------------------------------------
    def add_species(
        self, species_id: str, scientific_name: str, vernacular_name: str | None = None,
        source: str = "catalogue", added_by: str | None = None,
    ) -> int:  # fmt: skip
        """Add (or rename) a catalogue species; its catalogue revision (unchanged when nothing changed).

        Raises:
            ReviewError: an empty id or name.
        """
        try:
            with self.transaction([catalogue_store.CATALOGUE_LOCK]) as db:
                return catalogue_store.add_species(
                    db, species_id, scientific_name, vernacular_name, source, added_by, utc_now_iso()
                )
        except CatalogueInputError as error:
            raise ReviewError(str(error)) from None

    def create_species(
        self, scientific_name: str, vernacular_name: str | None, added_by: str, species_id: str | None = None
    ) -> dict:
        """Add a new species by hand (an admin's); the species as :meth:`species` gives it.

        Args:
            species_id: its id (letters, digits, ``_.:-``); default: ``station:`` and the name.

        Raises:
            ReviewError: a bad or taken id, an empty, over-long or taken name.
        """
        try:
            with self.transaction([catalogue_store.CATALOGUE_LOCK]) as db:
                species_id = catalogue_store.create_species(
                    db, species_id, scientific_name, vernacular_name, added_by, utc_now_iso()
                )
        except CatalogueInputError as error:
            raise ReviewError(str(error)) from None
        return self.species(species_id)

    def edit_species(
        self, species_id: str, scientific_name: str, vernacular_name: str | None, edited_by: str
    ) -> dict:
        """Name a species (no longer provisional; ``edited_by``/``edited_utc`` recorded, a new catalogue
        revision when a name changed, so the drones get it); the species as :meth:`species` gives it.

        Raises:
            ReviewError: an unknown species, an empty, over-long or taken name.
        """
        try:
            with self.transaction([catalogue_store.CATALOGUE_LOCK]) as db:
                catalogue_store.edit_species(
                    db, species_id, scientific_name, vernacular_name, edited_by, utc_now_iso()
                )
        except CatalogueInputError as error:
            raise ReviewError(str(error)) from None
        return self.species(species_id)

    def remove_species(self, species_id: str) -> int:
        """Remove a catalogue species (drones drop it at their next sync); its revision.

        Raises:
            ReviewError: no such species.
        """
        try:
            with self.transaction([catalogue_store.CATALOGUE_LOCK]) as db:
                return catalogue_store.remove_species(db, species_id)
        except CatalogueInputError as error:
            raise ReviewError(str(error)) from None

    def add_reference_embedding(
        self, species_id: str, model_version: str, vector, source: str = "reference"
    ) -> int | None:
        """Add a reference embedding (a vector under ``model_version``) to a species; its new revision, or
        None for an unusable vector. Raises ReviewError for an unknown species."""
        with self.transaction([catalogue_store.CATALOGUE_LOCK]) as db:
            if not db.one("SELECT 1 FROM catalogue WHERE species_id=? AND removed=0", (species_id,)):
                raise ReviewError(f"no catalogue species {species_id!r}")
            return catalogue_store.add_embedding(db, species_id, model_version, vector, source, utc_now_iso())

    def add_species_photo(
        self, species_id: str, data: bytes, added_by: str, licence: str | None = None
    ) -> int:
        """Keep a reference photo of a species (a JPEG of at most
        :data:`~mission.station.catalogue_store.MAX_PHOTO_BYTES`); its id.

        Raises:
            ReviewError: an unknown species, not a readable JPEG, too big.
        """
        try:
            with self.transaction([catalogue_store.CATALOGUE_LOCK]) as db:
                return catalogue_store.add_photo(db, species_id, data, licence, added_by, utc_now_iso())
        except CatalogueInputError as error:
            raise ReviewError(str(error)) from None

    def species_photo(self, photo_id: int) -> bytes | None:
        """A reference photo's JPEG bytes, or None."""
        with self.lock:
            return catalogue_store.photo(self.db, photo_id)

    def species(self, species_id: str) -> dict | None:
        """One species: the :meth:`catalogue` fields, ``removed``, and ``photos`` (``id``, ``licence``,
        ``added_by``, ``added_utc`` of each reference photo); None if the catalogue never had it."""
        with self.lock:
            return catalogue_store.species(self.db, species_id)

    def search_species(self, query: str = "", limit: int = 20) -> list[dict]:
        """Species whose scientific or vernacular name or id holds ``query``, case-insensitively, best
        matches first (whole name, name start, word start, anywhere), each with the :meth:`catalogue`
        fields; an empty query lists the first ``limit`` by scientific name."""
        with self.lock:
            return catalogue_store.search_species(self.db, query, limit)

    def seed_catalogue(self, path: str | Path | None = None) -> int:
        """Seed an empty station catalogue, once, from a catalogue file (default: the shipped one).

        Returns:
            The species added (0 when the catalogue had changes or was seeded before, or the file is
            missing).
        """
        with self.lock:
            if self.catalogue_revision() or self.setting(catalogue_store.SEEDED_SETTING) is not None:
                return 0  # the usual restart: no need to look for the file
        if path is None:
            from detection.runtime.checkpoints import default_catalogue_path  # torch: first start only

            path = default_catalogue_path()
        with self.transaction([catalogue_store.CATALOGUE_LOCK]) as db:
            return catalogue_store.seed_from_file(db, Path(path), utc_now_iso())

    def catalogue(self) -> list[dict]:
        """The species catalogue (what the next flight should know), sorted by id; removed ones left out.

        Each: ``species_id``, ``scientific_name``, ``vernacular_name``, ``source``, ``added_by``,
        ``added_utc``, ``revision``, ``provisional`` (a name still to be given by a taxonomist),
        ``edited_by``, ``edited_utc``.
        """
        with self.lock:
            rows = self.db.dicts(
                f"SELECT {catalogue_store.SPECIES_FIELDS} FROM catalogue WHERE removed=0 ORDER BY species_id"
            )
        for row in rows:
            row["provisional"] = bool(row["provisional"])
        return rows

    def catalogue_revision(self) -> int:
        """The latest catalogue revision (0 for an empty catalogue)."""
        with self.lock:
            return catalogue_store.catalogue_revision(self.db)

    def catalogue_changes(
        self, since_revision: int, model_version: str, limit: int = 64
    ) -> list[CatalogueChange]:
        """Changes with ``revision > since_revision``, oldest first, at most ``limit``: the latest change of
        each species, with its unit float32 prototype for ``model_version`` (None without embeddings)."""
        with self.lock:
            return catalogue_store.catalogue_changes(self.db, since_revision, model_version, limit)

    # -- review -----------------------------------------------------------------------------------------
    def decide(
        self, sighting_id: str, action: str, username: str, note: str = "",
        species_id: str | None = None, scientific_name: str | None = None,
        expected_decision_id: int | None = None, reason: str | None = None,
    ) -> dict:  # fmt: skip
        """Record a reviewer's decision and update the individual and the catalogue (see
        :mod:`mission.station.review`).

        Args:
            action: 'confirm_new' (a new provisional catalogue species, id ``species_id`` or generated,
                named ``scientific_name`` or "Unnamed sp. N (Sylvan)"), 'assign' (needs a catalogue
                ``species_id``), 'reject', or 'validate' (another reviewer agrees with the decision).
            username: who decided (stored with the decision).
            expected_decision_id: the decision the reviewer saw (the sighting's ``decision_id``; None for
                an undecided individual).
            reason: why the decision is changed (needed when the individual has one).

        Returns:
            The updated sighting, as :meth:`get_sighting` gives it.

        Raises:
            DecisionConflictError: the individual's decision is not ``expected_decision_id`` (its
                ``current`` is the decision now); nothing was written.
            ReviewError: invalid input (or a merged individual).
        """
        (decided,) = self.decide_many(
            [sighting_id], action, username, note, species_id, scientific_name,
            {sighting_id: expected_decision_id}, reason,
        )  # fmt: skip
        return decided

    def decide_many(
        self, sighting_ids: Sequence[str], action: str, username: str, note: str = "",
        species_id: str | None = None, scientific_name: str | None = None,
        expected: Mapping[str, int | None] | None = None, reason: str | None = None, fetch: bool = True,
    ) -> list[dict]:  # fmt: skip
        """One decision on several individuals in one transaction: all are decided, or none.

        A 'confirm_new' makes them one new species. ``expected`` maps each sighting id to the decision id
        the reviewer saw (missing: undecided); ``reason`` is needed when any of them has a decision.

        Returns:
            The updated sightings, in the order given (none with ``fetch=False``: a page that redirects
            after a bulk decision reads them again anyway).

        Raises:
            DecisionConflictError: its ``conflicts`` list every individual whose decision is not the one
                expected, with the current one; nothing was written.
            ReviewError: invalid input for any of them; nothing was written.
        """
        # Two reviewers deciding at once (or two stations on one PostgreSQL) serialise on the individuals,
        # the catalogue (a species id is taken once, revisions are numbered once) and the merging.
        sighting_ids = list(dict.fromkeys(sighting_ids))
        with self.transaction(review.lock_keys(sighting_ids)) as db:
            review.decide(
                db, sighting_ids, action, username, note, species_id, scientific_name, expected or {}, reason,
                utc_now_iso(),
            )  # fmt: skip
        return [self.get_sighting(s) or {} for s in sighting_ids] if fetch else []

    def assign_to_guesses(
        self, sighting_ids: Sequence[str], username: str, note: str = "",
        expected: Mapping[str, int | None] | None = None, reason: str | None = None,
    ) -> None:  # fmt: skip
        """Assigns each individual to its own detector guess, in one transaction: all are decided, or none.

        Raises:
            DecisionConflictError, ReviewError: as :meth:`decide_many` (an unknown individual, one without a
                guess, a guess not in the catalogue); nothing was written.
        """
        sighting_ids = list(dict.fromkeys(sighting_ids))
        with self.transaction(review.lock_keys(sighting_ids)) as db:
            guesses = review_queries.species_guesses(db, sighting_ids)
            by_guess: dict[str, list[str]] = {}
            for sighting_id in sighting_ids:
                if sighting_id not in guesses:
                    raise ReviewError(f"no sighting {sighting_id!r}")
                if not guesses[sighting_id]:
                    raise ReviewError(f"individual {sighting_id} has no species guess to assign it to")
                by_guess.setdefault(guesses[sighting_id], []).append(sighting_id)
            now = utc_now_iso()
            for guess, group in by_guess.items():
                review.decide(db, group, "assign", username, note, guess, None, expected or {}, reason, now)
