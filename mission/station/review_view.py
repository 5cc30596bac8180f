"""What the review pages show of an individual, in words: its species by name, how sure the drone was, when.

Pure functions over the store's dicts, so the templates only lay them out (and escape them).
"""

from __future__ import annotations

import datetime as dt

# Bands of the species probability, highest first (Wildlife Insights and Agouti also show words, not floats).
PROBABILITY_WORDS = ((0.9, "very likely"), (0.7, "likely"), (0.5, "possible"))
SCORE_LABELS = {
    "species_probability": "species probability",
    "detector": "detector score",
    "frames": "frames seen",
}


def probability_words(probability: float | None) -> str:
    """ "very likely" (≥ 0.9), "likely" (≥ 0.7), "possible" (≥ 0.5), else "unsure" (or no score)."""
    if probability is not None:
        for low, words in PROBABILITY_WORDS:
            if probability >= low:
                return words
    return "unsure"


def shown_time(time_utc: str | None) -> str:
    """An ISO 8601 UTC time as ``YYYY-MM-DD HH:MM:SS UTC`` (no fraction of a second)."""
    if not time_utc:
        return ""
    try:
        moment = dt.datetime.fromisoformat(time_utc.replace("Z", "+00:00"))
    except ValueError:
        return time_utc
    return moment.astimezone(dt.UTC).strftime("%Y-%m-%d %H:%M:%S UTC")


def score_rows(scores: dict[str, float]) -> list[tuple[str, str]]:
    """The scores as (label, value) rows, the known ones first and labelled."""
    known = [key for key in SCORE_LABELS if key in scores]
    rest = sorted(key for key in scores if key not in SCORE_LABELS)
    return [
        (
            SCORE_LABELS.get(key, key.replace("_", " ")),
            f"{scores[key]:.0f}" if key == "frames" else f"{scores[key]:.3f}",
        )
        for key in known + rest
    ]


def best_photo(photos: list[dict]) -> dict | None:
    """The photo a card shows: the latest update's (the drone sends one only when it has a better view),
    else the sighting's thumbnail (part 1), else its first."""
    updates = [p for p in photos if p["source"] == "update"]
    if updates:
        return updates[-1]
    own = [p for p in photos if p["source"] == "sighting"]
    return next((p for p in own if p["part_index"] == 1), own[0] if own else None)


def box_style(photo: dict | None) -> str | None:
    """The CSS placing a photo's detector box (``box``: [x0, y0, x1, y1] in 0..1), or None without one."""
    box = (photo or {}).get("box")
    if not box or len(box) != 4:
        return None
    x0, y0, x1, y1 = (min(max(float(v), 0.0), 1.0) for v in box)
    if x1 <= x0 or y1 <= y0:
        return None
    return (
        f"left:{100 * x0:.2f}%;top:{100 * y0:.2f}%;width:{100 * (x1 - x0):.2f}%;height:{100 * (y1 - y0):.2f}%"
    )


def species_label(scientific_name: str | None, vernacular_name: str | None, species_id: str | None) -> str:
    """A species as a reviewer reads it: "Sciurus vulgaris (red squirrel)"; the id only when the catalogue
    does not know it (a species removed since)."""
    if scientific_name:
        return f"{scientific_name} ({vernacular_name})" if vernacular_name else scientific_name
    return f"unknown species {species_id}" if species_id else "no species"


def card(row: dict) -> dict:
    """A grid card of a :func:`~mission.station.review_queries.grid_page` row: the row with ``guess``
    (the detector's species by name), ``decided`` (the reviewer's, or None), ``words``, ``time_shown``,
    ``photo`` and ``box_style``."""
    photo = best_photo(row["photos"])
    decided = None
    if row["status"] in ("assigned", "confirmed_new") and row.get("scientific_name"):
        decided = species_label(
            row["scientific_name"], row.get("decided_vernacular"), row["decided_species_id"]
        )
    return {
        **row,
        "guess": species_label(row.get("guess_name"), row.get("guess_vernacular"), row["species_id"]),
        "decided": decided,
        "words": probability_words(row.get("probability")),
        "time_shown": shown_time(row["time_utc"]),
        "photo": photo,
        "box_style": box_style(photo),
    }
