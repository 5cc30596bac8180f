"""What the drone sends about an individual: its first record when it is confirmed, then updates.

:class:`IndividualReports` turns an individual's state (position and covariance from its triangulation, the
catalogue's label of its mean embedding, its best photos) into a :class:`~detection.runtime.sighting.Sighting`
once, and into a :class:`~detection.runtime.sighting.SightingUpdate` when enough has changed since the last
record: it moved by a fraction of its last sent 95 % radius, the radius shrank by 30 %, the label changed or
a photo 25 % better came; at most one per ``update_interval_s`` while the individual is in view, and one
with its last-seen time when it leaves the view. Values are rounded to what the station needs (four
significant digits of a score or variance, three decimals of the embedding), which halves a record on a
57.6 kbit/s radio.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

import numpy as np

from detection.runtime.individuals import Individual
from detection.runtime.novelty import CatalogueMatch
from detection.runtime.photos import Photo, thumbnail
from detection.runtime.sighting import Sighting, SightingUpdate
from detection.runtime.triangulation import radius_95_m
from mapping.frames import LocalTangentPlane

logger = logging.getLogger(__name__)

Record = Sighting | SightingUpdate


def _short(value: float) -> float:
    """``value`` to four significant digits: what the station needs of a score or a variance."""
    return float(f"{float(value):.4g}")


class IndividualReports:
    """Records of individuals; see the module docstring.

    Args:
        config: the Spotter's settings (``update_interval_s``, ``update_move_fraction``, ``thumbnail_px``,
            ``burst_size``, ``drone_id``).
        home: the tangent plane of the ENU frame the positions are in (records carry WGS84).
        model_version: the detector's, named in every first record.
        match: the catalogue check of an individual (its label now).
    """

    def __init__(
        self,
        config,
        home: LocalTangentPlane,
        model_version: str,
        match: Callable[[Individual], CatalogueMatch],
    ) -> None:
        self.config = config
        self.home = home
        self.model_version = model_version
        self.match = match

    def relabel(self, ind: Individual, t_ns: int, revision: int) -> SightingUpdate | None:
        """An update for a reported individual whose label a catalogue change changed (logged), else None."""
        if not ind.confirmed or ind.sent_revision < 0 or ind.estimate is None:
            return None
        state = self._state(ind)
        if (state["novel"], state["species_id"]) == (ind.sent["novel"], ind.sent["species_id"]):
            return None
        logger.info(
            "catalogue revision %d relabels individual %s: %s -> %s", revision, ind.individual_id[:8],
            "novel" if ind.sent["novel"] else ind.sent["species_id"],
            "novel" if state["novel"] else state["species_id"],
        )  # fmt: skip
        record = self._update(ind, state, t_ns)
        if record is not None:
            self._mark_sent(ind, state, t_ns)
        return record

    def records(self, ind: Individual, t_ns: int, final: bool) -> list[Record]:
        """The first record of a newly confirmed individual, or an update when enough has changed."""
        if ind.estimate is None:
            return []
        # While it is in view an update is due once per ``update_interval_s``; when it leaves the view, any
        # change goes (the last-seen time and the view count are news too).
        if ind.sent_revision >= 0 and not final and not self._update_due(ind, t_ns):
            return []
        state = self._state(ind)
        if ind.sent_revision < 0:
            record = self._sighting(ind, state)
        else:
            if not ind.dirty or not (final or self._changed(ind, state)):
                return []
            record = self._update(ind, state, t_ns)
        if record is None:
            return []
        self._mark_sent(ind, state, t_ns)
        return [record]

    @staticmethod
    def _mark_sent(ind: Individual, state: dict, t_ns: int) -> None:
        """Records what the station now has of ``ind``: the state, its time and its best photo."""
        ind.sent_revision += 1
        ind.sent = {**state, "t_ns": t_ns, "photo_quality": ind.photos[0].quality if ind.photos else 0.0}
        ind.dirty = False

    def _state(self, ind: Individual) -> dict:
        match = self.match(ind)
        estimate = ind.estimate
        lat, lon, alt = self.home.to_wgs84(estimate.position_world_m)
        cov = estimate.covariance_en_m2
        scores = {
            "detector": float(np.mean([v.score for v in ind.views])),
            "species_probability": match.probability,
            "frames": float(ind.hits),
        }
        scores.update({f"novelty_{k}": float(np.clip(v, -1e6, 1e6)) for k, v in match.scores.items()})
        return {
            "position_world_m": estimate.position_world_m.copy(),
            "lat_deg": lat,
            "lon_deg": lon,
            "alt_m": alt,
            "uncertainty_m": min(radius_95_m(cov), 1e5),
            "covariance_en_m2": [_short(cov[0, 0]), _short(cov[0, 1]), _short(cov[1, 1])],
            "species_id": match.species_id,
            "novel": match.novel,
            "scores": {name: _short(value) for name, value in scores.items()},
            # Three decimals move a cosine similarity by under 0.002 and halve the record on the radio.
            "embedding": [round(float(x), 3) for x in ind.embedding],
        }

    def _update_due(self, ind: Individual, t_ns: int) -> bool:
        """True once ``update_interval_s`` has passed since the individual's last record."""
        return ind.dirty and (t_ns - ind.sent["t_ns"]) * 1e-9 >= self.config.update_interval_s

    @staticmethod
    def _better_photo(ind: Individual) -> Photo | None:
        """Its best photo when it is 25 % better than the best the station has, else None."""
        if ind.photos and ind.photos[0].quality > 1.25 * ind.sent["photo_quality"]:
            return ind.photos[0]
        return None

    def _changed(self, ind: Individual, state: dict) -> bool:
        """True when the state differs enough from what was sent to be worth an update."""
        sent = ind.sent
        moved = float(np.linalg.norm((state["position_world_m"] - sent["position_world_m"])[:2]))
        changed = (
            moved > self.config.update_move_fraction * max(sent["uncertainty_m"], 0.4)
            or state["uncertainty_m"] < 0.7 * sent["uncertainty_m"]
            or state["novel"] != sent["novel"]
            or state["species_id"] != sent["species_id"]
            or self._better_photo(ind) is not None
        )
        return bool(changed)

    def _sighting(self, ind: Individual, state: dict) -> Sighting | None:
        best = ind.photos[0] if ind.photos else None
        if best is None:
            return None
        try:
            return Sighting.create(
                t_ns=best.t_ns,
                lat_deg=state["lat_deg"],
                lon_deg=state["lon_deg"],
                alt_m=state["alt_m"],
                uncertainty_m=state["uncertainty_m"],
                novel=state["novel"],
                species_id=state["species_id"],
                thumbnail_jpeg=thumbnail(best.jpeg, self.config.thumbnail_px),
                burst_jpeg=[p.jpeg for p in ind.photos[: self.config.burst_size]],
                # The thumbnail is the best photo shrunk: the same box.
                image_boxes=[list(best.box)] + [list(p.box) for p in ind.photos[: self.config.burst_size]],
                flight_id=self.config.flight_id,
                scores=state["scores"],
                model_version=self.model_version,
                drone_id=self.config.drone_id,
                sighting_id=ind.individual_id,
                first_seen_t_ns=ind.first_seen_t_ns,
                last_seen_t_ns=ind.last_seen_t_ns,
                covariance_en_m2=state["covariance_en_m2"],
                embedding=state["embedding"],
                observations=ind.hits,
            )
        except ValueError as error:
            logger.error("individual %s not reported: %s", ind.individual_id[:8], error)
            return None

    def _update(self, ind: Individual, state: dict, t_ns: int) -> SightingUpdate | None:
        photo = self._better_photo(ind)
        try:
            return SightingUpdate.create(
                photo_jpeg=photo.jpeg if photo else None,
                photo_box=list(photo.box) if photo else None,
                sighting_id=ind.individual_id,
                drone_id=self.config.drone_id,
                revision=ind.sent_revision + 1,
                t_ns=t_ns,
                last_seen_t_ns=ind.last_seen_t_ns,
                observations=ind.hits,
                **{k: state[k] for k in (
                    "lat_deg", "lon_deg", "alt_m", "uncertainty_m", "covariance_en_m2", "species_id", "novel",
                    "scores", "embedding",
                )},
            )  # fmt: skip
        except ValueError as error:
            logger.error("update of individual %s not sent: %s", ind.individual_id[:8], error)
            return None
