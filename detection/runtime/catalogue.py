"""The species catalogue: an SQLite file of species, their reference images and those images' embeddings.

New species are added from reference images alone: each image is embedded by the detector
(:func:`detection.runtime.novelty.embed_reference`) and the species' prototype is the mean of its embeddings,
so no retraining is needed. Embeddings are stored per detector ``model_version``; :meth:`Catalogue.reembed`
refreshes them for a new detector from the stored images. Calibrated novelty thresholds live in the
``calibration`` table.

Schema (version 1)::

    meta(key PRIMARY KEY, value)            format = sylvan-catalogue, schema_version = 1
    species(species_id PRIMARY KEY, scientific_name, common_name, taxon_rank, added_utc)
    images(image_id PRIMARY KEY, species_id, data BLOB (JPEG/PNG), source)
    embeddings(image_id, model_version, vector BLOB (float32), PRIMARY KEY (image_id, model_version))
    calibration(model_version, method, threshold, PRIMARY KEY (model_version, method))
"""

from __future__ import annotations

import argparse
import csv
import logging
import sqlite3
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import cv2
import numpy as np

from mapping.errors import DetectionError

logger = logging.getLogger(__name__)

CATALOGUE_FORMAT = "sylvan-catalogue"
SCHEMA_VERSION = 1
TAXON_RANKS = ("kingdom", "phylum", "class", "order", "family", "genus", "species", "subspecies", "unranked")

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS species (
    species_id TEXT PRIMARY KEY, scientific_name TEXT NOT NULL, common_name TEXT NOT NULL DEFAULT '',
    taxon_rank TEXT NOT NULL DEFAULT 'species', added_utc TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS images (
    image_id INTEGER PRIMARY KEY AUTOINCREMENT,
    species_id TEXT NOT NULL REFERENCES species(species_id) ON DELETE CASCADE,
    data BLOB NOT NULL, source TEXT NOT NULL DEFAULT '');
CREATE TABLE IF NOT EXISTS embeddings (
    image_id INTEGER NOT NULL REFERENCES images(image_id) ON DELETE CASCADE,
    model_version TEXT NOT NULL, vector BLOB NOT NULL, PRIMARY KEY (image_id, model_version));
CREATE TABLE IF NOT EXISTS calibration (
    model_version TEXT NOT NULL, method TEXT NOT NULL, threshold REAL NOT NULL,
    PRIMARY KEY (model_version, method));
"""


class CatalogueError(DetectionError):
    """The file is not a Sylvan catalogue, or a catalogue operation got bad input (message says which)."""


@dataclass(frozen=True, slots=True)
class SpeciesEntry:
    species_id: str
    scientific_name: str
    common_name: str
    taxon_rank: str
    num_images: int


def decode_image(data: bytes, what: str = "image") -> np.ndarray:
    """JPEG/PNG bytes -> RGB uint8; raises CatalogueError for corrupt or truncated data."""
    array = np.frombuffer(data, np.uint8)
    image = cv2.imdecode(array, cv2.IMREAD_COLOR) if len(array) else None
    if image is None or image.size == 0:
        raise CatalogueError(f"{what} is not a readable JPEG/PNG image")
    if data[:3] == b"\xff\xd8\xff" and data[-2:] != b"\xff\xd9":
        raise CatalogueError(f"{what} is a truncated JPEG (no end marker)")
    return image[:, :, ::-1].copy()


class Catalogue:
    """An open catalogue file. Use :meth:`open`; close it (or use ``with``).

    Args:
        connection: an SQLite connection whose schema has been checked.
        path: the file.
    """

    def __init__(self, connection: sqlite3.Connection, path: Path) -> None:
        self._db = connection
        self.path = path

    @classmethod
    def open(cls, path: Path | str, create: bool = True) -> Catalogue:
        """Opens (or creates) a catalogue file.

        Raises:
            CatalogueError: the file exists but is not a Sylvan catalogue (or of another schema version).
            FileNotFoundError: it does not exist and ``create`` is False.
        """
        path = Path(path)
        exists = path.is_file() and path.stat().st_size > 0
        if not exists and not create:
            raise FileNotFoundError(f"catalogue {path} not found")
        if exists:
            with path.open("rb") as f:
                if f.read(16) != b"SQLite format 3\x00":
                    raise CatalogueError(f"{path} is not a Sylvan catalogue (not an SQLite file)")
        try:
            db = sqlite3.connect(str(path))
            db.execute("PRAGMA foreign_keys = ON")
            if exists:
                row = db.execute("SELECT value FROM meta WHERE key = 'format'").fetchone()
                if row is None or row[0] != CATALOGUE_FORMAT:
                    raise CatalogueError(f"{path} is an SQLite file but not a Sylvan catalogue")
                version = db.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()
                if version is None or int(version[0]) != SCHEMA_VERSION:
                    raise CatalogueError(
                        f"{path}: catalogue schema version {version and version[0]}, "
                        f"this code reads {SCHEMA_VERSION}"
                    )
            else:
                db.executescript(_SCHEMA)
                db.executemany(
                    "INSERT INTO meta VALUES (?, ?)",
                    [("format", CATALOGUE_FORMAT), ("schema_version", str(SCHEMA_VERSION))],
                )
                db.commit()
        except sqlite3.DatabaseError as error:
            raise CatalogueError(f"{path} is not a Sylvan catalogue: {error}") from error
        return cls(db, path)

    def close(self) -> None:
        self._db.close()

    def __enter__(self) -> Catalogue:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------------------------------ species
    def add_species(
        self, species_id: str, scientific_name: str, common_name: str = "", taxon_rank: str = "species"
    ) -> None:
        """Adds (or updates the names of) a species. Raises CatalogueError on an empty id/name or bad rank."""
        if not species_id.strip() or not scientific_name.strip():
            raise CatalogueError("species_id and scientific_name must not be empty")
        if taxon_rank not in TAXON_RANKS:
            raise CatalogueError(f"taxon_rank {taxon_rank!r} is not one of {TAXON_RANKS}")
        now = datetime.now(tz=UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
        self._db.execute(
            "INSERT INTO species VALUES (?, ?, ?, ?, ?) ON CONFLICT(species_id) DO UPDATE SET "
            "scientific_name = excluded.scientific_name, common_name = excluded.common_name, "
            "taxon_rank = excluded.taxon_rank",
            (species_id, scientific_name, common_name, taxon_rank, now),
        )
        self._db.commit()

    def remove_species(self, species_id: str) -> None:
        """Removes a species with its images and embeddings. Raises CatalogueError if it is not there."""
        cursor = self._db.execute("DELETE FROM species WHERE species_id = ?", (species_id,))
        self._db.commit()
        if cursor.rowcount == 0:
            raise CatalogueError(f"species {species_id!r} is not in the catalogue")

    def list_species(self) -> list[SpeciesEntry]:
        rows = self._db.execute(
            "SELECT s.species_id, s.scientific_name, s.common_name, s.taxon_rank, COUNT(i.image_id) "
            "FROM species s LEFT JOIN images i ON i.species_id = s.species_id GROUP BY s.species_id "
            "ORDER BY s.species_id"
        ).fetchall()
        return [SpeciesEntry(*row) for row in rows]

    def has_species(self, species_id: str) -> bool:
        return (
            self._db.execute("SELECT 1 FROM species WHERE species_id = ?", (species_id,)).fetchone()
            is not None
        )

    # ------------------------------------------------------------------------------------------- images
    def add_image(
        self,
        species_id: str,
        data: bytes,
        embedding: np.ndarray | None = None,
        model_version: str | None = None,
        source: str = "",
    ) -> int:
        """Stores a reference image (checked to decode) and optionally its embedding; returns its id."""
        if not self.has_species(species_id):
            raise CatalogueError(f"species {species_id!r} is not in the catalogue: add it first")
        decode_image(data, f"reference image {source or ''}".strip())
        cursor = self._db.execute(
            "INSERT INTO images (species_id, data, source) VALUES (?, ?, ?)", (species_id, data, source)
        )
        image_id = int(cursor.lastrowid)
        if embedding is not None:
            self.set_embedding(image_id, embedding, model_version or "unknown", commit=False)
        self._db.commit()
        return image_id

    def set_embedding(
        self, image_id: int, embedding: np.ndarray, model_version: str, commit: bool = True
    ) -> None:
        vector = np.asarray(embedding, np.float32).reshape(-1)
        if not np.all(np.isfinite(vector)) or len(vector) == 0:
            raise CatalogueError("embedding must be a finite, non-empty vector")
        self._db.execute(
            "INSERT OR REPLACE INTO embeddings VALUES (?, ?, ?)", (image_id, model_version, vector.tobytes())
        )
        if commit:
            self._db.commit()

    def images(self, species_id: str | None = None) -> list[tuple[int, str, bytes]]:
        """(image_id, species_id, bytes) of the reference images (of one species, or all)."""
        if species_id is None:
            return self._db.execute(
                "SELECT image_id, species_id, data FROM images ORDER BY image_id"
            ).fetchall()
        return self._db.execute(
            "SELECT image_id, species_id, data FROM images WHERE species_id = ? ORDER BY image_id",
            (species_id,),
        ).fetchall()

    def embeddings(self, model_version: str) -> tuple[list[str], np.ndarray]:
        """Species id per row and the (N, D) embeddings stored for a model version."""
        rows = self._db.execute(
            "SELECT i.species_id, e.vector FROM embeddings e JOIN images i ON i.image_id = e.image_id "
            "WHERE e.model_version = ? ORDER BY i.image_id",
            (model_version,),
        ).fetchall()
        if not rows:
            return [], np.zeros((0, 0), np.float32)
        return [r[0] for r in rows], np.stack([np.frombuffer(r[1], np.float32) for r in rows])

    def prototypes(self, model_version: str) -> tuple[list[str], np.ndarray]:
        """Species ids and their (K, D) unit prototypes: the normalised mean embedding of each species."""
        ids, vectors = self.embeddings(model_version)
        species = sorted(set(ids))
        if not species:
            return [], vectors
        labels = np.array(ids)
        protos = np.stack([vectors[labels == s].mean(0) for s in species])
        return species, protos / np.linalg.norm(protos, axis=1, keepdims=True).clip(1e-9)

    def reembed(self, embed, model_version: str) -> int:
        """Computes missing embeddings for ``model_version`` with ``embed(image_rgb) -> vector``; count."""
        missing = self._db.execute(
            "SELECT image_id, data FROM images WHERE image_id NOT IN "
            "(SELECT image_id FROM embeddings WHERE model_version = ?)",
            (model_version,),
        ).fetchall()
        for image_id, data in missing:
            self.set_embedding(image_id, embed(decode_image(data)), model_version, commit=False)
        self._db.commit()
        return len(missing)

    # -------------------------------------------------------------------------------------- calibration
    def set_threshold(self, model_version: str, method: str, threshold: float) -> None:
        self._db.execute(
            "INSERT OR REPLACE INTO calibration VALUES (?, ?, ?)", (model_version, method, float(threshold))
        )
        self._db.commit()

    def threshold(self, model_version: str, method: str) -> float | None:
        row = self._db.execute(
            "SELECT threshold FROM calibration WHERE model_version = ? AND method = ?",
            (model_version, method),
        ).fetchone()
        return None if row is None else float(row[0])


# ------------------------------------------------------------------------------------------------- CLI
def add_species_from_images(
    catalogue: Catalogue,
    detector,
    species_id: str,
    scientific_name: str,
    common_name: str,
    taxon_rank: str,
    image_paths: list[Path],
) -> int:
    """Adds a species and its reference images, each embedded with ``detector``; returns images added."""
    from detection.runtime.novelty import embed_reference

    catalogue.add_species(species_id, scientific_name, common_name, taxon_rank)
    added = 0
    for path in image_paths:
        data = Path(path).read_bytes()
        image = decode_image(data, str(path))
        embedding = embed_reference(detector, image) if detector is not None else None
        catalogue.add_image(species_id, data, embedding, detector.version if detector else None, str(path))
        added += 1
    return added


def import_csv(catalogue: Catalogue, csv_path: Path, detector) -> int:
    """Imports species from a CSV (columns species_id, scientific_name, common_name, taxon_rank, images with
    ``;``-separated paths relative to the CSV). Errors name the line."""
    csv_path = Path(csv_path)
    count = 0
    with csv_path.open(newline="") as f:
        reader = csv.DictReader(f)
        required = {"species_id", "scientific_name"}
        if reader.fieldnames is None or not required <= set(reader.fieldnames):
            raise CatalogueError(
                f"{csv_path}: needs columns {sorted(required)} (+ common_name, taxon_rank, images)"
            )
        for line, row in enumerate(reader, 2):
            try:
                paths = [csv_path.parent / p for p in (row.get("images") or "").split(";") if p.strip()]
                add_species_from_images(
                    catalogue,
                    detector,
                    row["species_id"],
                    row["scientific_name"],
                    row.get("common_name") or "",
                    row.get("taxon_rank") or "species",
                    paths,
                )
            except (CatalogueError, OSError, ValueError) as error:
                raise CatalogueError(f"{csv_path}:{line}: {error}") from error
            count += 1
    return count


def run(
    db: Path,
    action: str,
    species_id: str | None = None,
    scientific_name: str | None = None,
    common_name: str = "",
    taxon_rank: str = "species",
    images: list[Path] | None = None,
    csv_path: Path | None = None,
    weights: Path | None = None,
) -> list[SpeciesEntry]:
    """Headless ``sylvan catalogue add|list|remove|import``; returns the species list afterwards."""
    from detection.runtime.detector import SpeciesDetector

    with Catalogue.open(db, create=action != "list") as catalogue:
        if action == "add":
            if not species_id or not scientific_name:
                raise CatalogueError("add needs --id and --scientific-name")
            detector = SpeciesDetector.load(weights) if images else None
            add_species_from_images(
                catalogue, detector, species_id, scientific_name, common_name, taxon_rank, images or []
            )
        elif action == "remove":
            if not species_id:
                raise CatalogueError("remove needs --id")
            catalogue.remove_species(species_id)
        elif action == "import":
            if csv_path is None:
                raise CatalogueError("import needs a CSV file")
            import_csv(catalogue, csv_path, SpeciesDetector.load(weights))
        elif action != "list":
            raise CatalogueError(f"unknown action {action!r}")
        return catalogue.list_species()


def add_subcommand(subparsers) -> None:
    """Registers ``sylvan catalogue {add,list,remove,import}``."""
    parser = subparsers.add_parser("catalogue", help="manage the species catalogue (SQLite)")
    parser.add_argument("action", choices=["add", "list", "remove", "import"])
    parser.add_argument("--db", type=Path, default=Path("catalogue.sqlite"))
    parser.add_argument("--id", dest="species_id")
    parser.add_argument("--scientific-name")
    parser.add_argument("--common-name", default="")
    parser.add_argument("--rank", default="species", choices=TAXON_RANKS)
    parser.add_argument("--weights", type=Path, default=None, help="detector checkpoint (default: shipped)")
    parser.add_argument("paths", nargs="*", type=Path, help="reference images (add) or one CSV (import)")
    parser.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    csv_path = args.paths[0] if args.action == "import" and args.paths else None
    entries = run(
        args.db,
        args.action,
        args.species_id,
        args.scientific_name,
        args.common_name,
        args.rank,
        args.paths if args.action == "add" else None,
        csv_path,
        args.weights,
    )
    for e in entries:
        print(f"{e.species_id}\t{e.scientific_name}\t{e.common_name}\t{e.taxon_rank}\t{e.num_images} images")
    return 0
