"""The drone's catalogue kept in step with the station's: :class:`OnboardCatalogue`.

The station's catalogue is the truth; it numbers its changes with revisions and the link brings the drone the
changes after the revision it has (``mission.link.catalogue_sync``, whose ``CatalogueSink`` protocol this
class implements). The link thread applies them while the Spotter reads the checker on the main thread: each
update builds a new :class:`~detection.runtime.novelty.NoveltyChecker` and swaps the reference (a reader holds
a consistent checker for as long as it keeps it), and the revision tells the Spotter when to re-check its
tracks::

    catalogue = OnboardCatalogue.from_catalogue(shipped, detector.version)
    ...
    spotter = Spotter(detector, catalogue, rig, home)   # reads catalogue() (the checker in force) per frame
    revision, checker = catalogue.snapshot()            # the revision and its checker, read together
    if revision != seen: recheck(catalogue.changes_since(seen)); seen = revision
"""

from __future__ import annotations

import logging
import threading
from collections import deque
from collections.abc import Iterable
from typing import Any

from detection.runtime.novelty import DEFAULT_METHOD, NoveltyChecker

log = logging.getLogger(__name__)


class OnboardCatalogue:
    """The onboard novelty check as the target of the station's catalogue changes (thread-safe).

    Args:
        checker: the starting checker (the shipped catalogue's, or the one a drone flew with last).
        model_version: the detector whose prototypes it holds; changes for another one are ignored.
        revision: the station revision ``checker`` is at (0: the shipped catalogue, before any change).
        history: how many applied changes :meth:`changes_since` remembers.
    """

    def __init__(
        self, checker: NoveltyChecker, model_version: str, revision: int = 0, history: int = 1024
    ) -> None:
        self._model_version = model_version
        self._lock = threading.Lock()
        self._state: tuple[int, NoveltyChecker] = (int(revision), checker)
        self._history: deque[Any] = deque()
        self._history_size = history
        self._history_floor = int(revision)

    @classmethod
    def from_catalogue(
        cls, catalogue: Any, model_version: str, method: str = DEFAULT_METHOD
    ) -> OnboardCatalogue:
        """At revision 0 with the prototypes, thresholds and names a (shipped) catalogue file holds."""
        return cls(NoveltyChecker.from_catalogue(catalogue, model_version, method), model_version)

    # -- what readers use ---------------------------------------------------------------------------------
    @property
    def checker(self) -> NoveltyChecker:
        """The current checker (replaced, never changed, by an update)."""
        return self._state[1]

    @property
    def revision(self) -> int:
        """The station revision applied; it changes with every update, so a reader can watch it."""
        return self._state[0]

    def __call__(self) -> NoveltyChecker:
        """The current checker, so a Spotter may be given the catalogue itself as its ``checker`` callable."""
        return self._state[1]

    def snapshot(self) -> tuple[int, NoveltyChecker]:
        """The revision and the checker that goes with it, read together."""
        return self._state

    def changes_since(self, revision: int) -> list[Any] | None:
        """The changes applied after ``revision``, oldest first; None when they are no longer all remembered
        (re-check everything)."""
        with self._lock:
            if revision < self._history_floor:
                return None
            return [c for c in self._history if c.revision > revision]

    # -- CatalogueSink ------------------------------------------------------------------------------------
    @property
    def catalogue_revision(self) -> int:
        """The station revision applied (0: none)."""
        return self._state[0]

    @property
    def model_version(self) -> str:
        """The detector whose prototypes this catalogue needs."""
        return self._model_version

    def apply_catalogue_changes(self, changes: Iterable[Any]) -> None:
        """Applies the station's changes in revision order, skipping those at or below the applied one.

        Args:
            changes: ``mission.link.catalogue_sync.CatalogueChange`` objects (duck-typed). A change for
                another ``model_version`` than this catalogue's is not applied (logged), but its revision
                counts as seen, so the link does not ask for it again.
        """
        with self._lock:
            revision, checker = self._state
            fresh: dict[int, Any] = {}
            for change in changes:
                if change.revision > revision:
                    fresh.setdefault(int(change.revision), change)
            if not fresh:
                return
            ordered = [fresh[r] for r in sorted(fresh)]
            mine = []
            for change in ordered:
                if change.model_version == self._model_version:
                    mine.append(change)
                else:
                    log.warning("catalogue revision %d (%s) is for detector %s, this drone runs %s: ignored",
                                change.revision, change.species_id, change.model_version,
                                self._model_version)  # fmt: skip
            updated = checker.with_changes(mine) if mine else checker
            for change in ordered:
                self._history.append(change)
                if len(self._history) > self._history_size:
                    self._history_floor = self._history.popleft().revision
            self._state = (ordered[-1].revision, updated)
        before, after = set(checker.species_ids), set(updated.species_ids)
        replaced = sum(1 for c in mine if c.prototype is not None and c.species_id in before & after)
        log.info(
            "catalogue at revision %d: %d species known (%d added, %d prototypes replaced, %d removed)",
            ordered[-1].revision, len(after), len(after - before), replaced, len(before - after),
        )  # fmt: skip
