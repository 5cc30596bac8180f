"""What both ends share to keep the fleet's species catalogue in step: the station's catalogue is the truth.

The station numbers every change of its catalogue (a species added, renamed, given a reference embedding,
removed) with a catalogue *revision*, 1, 2, ... A drone holds the revision it has applied. At every contact
the drone says which revision it has and the station sends the changes after it, for the drone's detector
``model_version``; the drone applies them in revision order, so no drone flags a species the station knows
as novel again.

:class:`CatalogueSource` is what the station offers (its store implements it), :class:`CatalogueSink`
what the drone applies the changes to (the onboard novelty check). Both are protocols, so each end is tested
against the other's real implementation or a small one of a test's own.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from mapping.errors import LinkError

CATALOGUE_SCHEMA_VERSION = 1


class CatalogueSyncError(LinkError):
    """A catalogue change is malformed or from a newer schema; the message says which and why."""


@dataclass(frozen=True)
class CatalogueChange:
    """One change of the station's catalogue.

    Attributes:
        revision: the station catalogue revision this change made (>= 1).
        species_id: the species it is about.
        scientific_name, vernacular_name: its names (vernacular may be empty).
        model_version: the detector the prototype belongs to.
        prototype: the species' reference embedding under ``model_version``, a unit float32 vector, or None
            when the station has no embedding of it for that detector (names only).
        removed: the species left the catalogue.
    """

    revision: int
    species_id: str
    scientific_name: str
    vernacular_name: str
    model_version: str
    prototype: np.ndarray | None = None
    removed: bool = False


class CatalogueSource(Protocol):
    """The station's catalogue as the link serves it."""

    def catalogue_revision(self) -> int:
        """The latest revision (0 for an empty catalogue)."""
        ...

    def catalogue_changes(
        self, since_revision: int, model_version: str, limit: int = 64
    ) -> list[CatalogueChange]:
        """Changes with ``revision > since_revision``, oldest first, at most ``limit``; the latest change of
        each species only, with its prototype for ``model_version``."""
        ...


class CatalogueSink(Protocol):
    """The drone's end: what the changes are applied to."""

    @property
    def catalogue_revision(self) -> int:
        """The revision applied so far (0: none)."""
        ...

    @property
    def model_version(self) -> str:
        """The detector whose prototypes this drone needs."""
        ...

    def apply_catalogue_changes(self, changes: list[CatalogueChange]) -> None:
        """Apply changes (revision order); a change at or below the applied revision is ignored."""
        ...
