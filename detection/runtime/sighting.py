"""The Sighting record: one georeferenced observation the drone sends to the base station.

A sighting has metadata (small, sent first) and images: one thumbnail and a burst of full frames, all JPEG.
On the link a sighting travels as *parts*: part 0 is the metadata as JSON (it carries the SHA-256 of every
image, so the station can check the images end to end), part 1 the thumbnail, parts 2.. the burst.
"""

from __future__ import annotations

import hashlib
import json
import math
import uuid
from datetime import UTC, datetime

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from mapping.errors import DetectionError

JPEG_MAGIC = b"\xff\xd8\xff"
MAX_BURST_IMAGES = 30
PART_METADATA = 0
PART_THUMBNAIL = 1


class SightingError(DetectionError):
    """A sighting (or one of its parts) is malformed; the message names the bad field."""


def is_jpeg(data: bytes) -> bool:
    """True when ``data`` starts with the JPEG SOI marker and ends with EOI (FF D9)."""
    return len(data) >= 4 and data[:3] == JPEG_MAGIC and data[-2:] == b"\xff\xd9"


def utc_iso_from_ns(utc_ns: int) -> str:
    """UTC ISO 8601 time (``2026-05-01T10:00:00.123456Z``) from nanoseconds since the Unix epoch."""
    return datetime.fromtimestamp(utc_ns / 1e9, tz=UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


class SightingMetadata(BaseModel):
    """Everything about a sighting but the image bytes; the JSON of link part 0.

    Attributes:
        sighting_id: UUID (canonical lowercase string); the idempotency key end to end.
        drone_id: which vehicle saw it.
        t_ns: mission time of the observation (ns, the message clock of the mission).
        time_utc: UTC ISO 8601 time of the observation as the drone's clock had it.
        lat_deg, lon_deg: WGS84 position of the observed organism (degrees).
        alt_m: altitude above the WGS84 ellipsoid (m).
        uncertainty_m: horizontal 1-sigma-ish position uncertainty (m), Darwin Core
            ``coordinateUncertaintyInMeters``.
        species_id: catalogue species the detector matched, or None.
        novel: True when the catalogue check found no match (a possible new species).
        scores: detector/novelty scores by name, each finite.
        model_version: detector model that produced it.
        image_sha256: hex SHA-256 of the thumbnail then each burst image, in part order.
        image_sizes: byte length of each image, same order.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    sighting_id: str
    drone_id: str = Field(default="drone", min_length=1, max_length=64)
    t_ns: int = Field(ge=0)
    time_utc: str = Field(max_length=40)
    lat_deg: float = Field(ge=-90.0, le=90.0)
    lon_deg: float = Field(ge=-180.0, le=180.0)
    alt_m: float = Field(ge=-1000.0, le=20000.0)
    uncertainty_m: float = Field(ge=0.0, le=1.0e5)
    species_id: str | None = Field(default=None, max_length=128)
    novel: bool
    scores: dict[str, float] = Field(default_factory=dict, max_length=32)
    model_version: str = Field(max_length=128)
    image_sha256: list[str] = Field(min_length=1, max_length=1 + MAX_BURST_IMAGES)
    image_sizes: list[int] = Field(min_length=1, max_length=1 + MAX_BURST_IMAGES)

    @field_validator("sighting_id")
    @classmethod
    def _canonical_uuid(cls, value: str) -> str:
        try:
            canonical = str(uuid.UUID(value))
        except (ValueError, AttributeError, TypeError) as error:
            raise ValueError(f"sighting_id {value!r} is not a UUID") from error
        if canonical != value:
            raise ValueError(f"sighting_id {value!r} is not in canonical lowercase form")
        return value

    @field_validator("time_utc")
    @classmethod
    def _iso_time(cls, value: str) -> str:
        try:
            parsed = datetime.fromisoformat(value.replace("Z", "+00:00"))
        except ValueError as error:
            raise ValueError(f"time_utc {value!r} is not ISO 8601") from error
        if parsed.tzinfo is None:
            raise ValueError(f"time_utc {value!r} has no time zone (must be UTC)")
        return value

    @field_validator("scores")
    @classmethod
    def _finite_scores(cls, value: dict[str, float]) -> dict[str, float]:
        for name, score in value.items():
            if not math.isfinite(score) or len(name) > 64:
                raise ValueError(f"score {name[:64]!r} is not finite or its name is too long")
        return value

    @model_validator(mode="after")
    def _consistent(self) -> SightingMetadata:
        if len(self.image_sha256) != len(self.image_sizes):
            raise ValueError("image_sha256 and image_sizes differ in length")
        for digest in self.image_sha256:
            if len(digest) != 64 or any(c not in "0123456789abcdef" for c in digest):
                raise ValueError(f"image_sha256 entry {digest[:70]!r} is not a hex SHA-256")
        if any(size <= 0 for size in self.image_sizes):
            raise ValueError("image_sizes must be positive")
        if not self.novel and self.species_id is None:
            raise ValueError("species_id is required when novel is False")
        for value, name in ((self.lat_deg, "lat_deg"), (self.lon_deg, "lon_deg"), (self.alt_m, "alt_m")):
            if not math.isfinite(value):
                raise ValueError(f"{name} is not finite")
        return self

    @property
    def part_count(self) -> int:
        """Number of link parts: metadata + thumbnail + burst."""
        return 1 + len(self.image_sha256)

    def to_json_bytes(self) -> bytes:
        """Compact UTF-8 JSON, the payload of part 0."""
        return json.dumps(self.model_dump(), separators=(",", ":"), sort_keys=True).encode()

    @classmethod
    def from_json_bytes(cls, data: bytes) -> SightingMetadata:
        """Parse and validate part 0. Raises SightingError naming the bad field."""
        try:
            raw = json.loads(data.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as error:
            raise SightingError(f"sighting metadata is not UTF-8 JSON: {error}") from error
        if not isinstance(raw, dict):
            raise SightingError("sighting metadata is not a JSON object")
        try:
            return cls.model_validate(raw)
        except ValueError as error:
            raise SightingError(f"sighting metadata invalid: {error}") from error


class Sighting(BaseModel):
    """A complete sighting: metadata plus the JPEG bytes of the thumbnail and the burst.

    Build one with :meth:`create`, which fills the id, UTC time and image digests.
    """

    model_config = ConfigDict(frozen=True)

    metadata: SightingMetadata
    thumbnail_jpeg: bytes
    burst_jpeg: tuple[bytes, ...] = ()

    @model_validator(mode="after")
    def _images_match(self) -> Sighting:
        images = self.images
        if len(images) != len(self.metadata.image_sha256):
            raise ValueError("number of images differs from metadata.image_sha256")
        for index, (image, digest) in enumerate(zip(images, self.metadata.image_sha256, strict=True)):
            if not is_jpeg(image):
                raise ValueError(f"image {index} (part {index + 1}) is not a JPEG")
            if hashlib.sha256(image).hexdigest() != digest:
                raise ValueError(f"image {index} (part {index + 1}) does not match its SHA-256")
        return self

    @property
    def sighting_id(self) -> str:
        return self.metadata.sighting_id

    @property
    def novel(self) -> bool:
        return self.metadata.novel

    @property
    def images(self) -> tuple[bytes, ...]:
        """Thumbnail then burst, in link part order (part index = position + 1)."""
        return (self.thumbnail_jpeg, *self.burst_jpeg)

    def parts(self) -> list[bytes]:
        """The link parts: [metadata JSON, thumbnail, burst...]."""
        return [self.metadata.to_json_bytes(), *self.images]

    @classmethod
    def create(
        cls,
        *,
        t_ns: int,
        lat_deg: float,
        lon_deg: float,
        alt_m: float,
        uncertainty_m: float,
        novel: bool,
        thumbnail_jpeg: bytes,
        burst_jpeg: tuple[bytes, ...] | list[bytes] = (),
        species_id: str | None = None,
        scores: dict[str, float] | None = None,
        model_version: str = "unknown",
        drone_id: str = "drone",
        utc_ns: int | None = None,
        sighting_id: str | None = None,
    ) -> Sighting:
        """A new sighting with a fresh UUID and its image digests.

        Args:
            t_ns: mission time (ns).
            lat_deg, lon_deg, alt_m: WGS84 position (deg, deg, m above the ellipsoid).
            uncertainty_m: horizontal position uncertainty (m).
            novel: no catalogue match.
            thumbnail_jpeg, burst_jpeg: JPEG bytes.
            utc_ns: wall-clock UTC time in ns since the epoch (defaults to now).
        """
        images = (thumbnail_jpeg, *burst_jpeg)
        utc = utc_ns if utc_ns is not None else int(datetime.now(tz=UTC).timestamp() * 1e9)
        metadata = SightingMetadata(
            sighting_id=sighting_id or str(uuid.uuid4()),
            drone_id=drone_id,
            t_ns=t_ns,
            time_utc=utc_iso_from_ns(utc),
            lat_deg=lat_deg,
            lon_deg=lon_deg,
            alt_m=alt_m,
            uncertainty_m=uncertainty_m,
            species_id=species_id,
            novel=novel,
            scores=scores or {},
            model_version=model_version,
            image_sha256=[hashlib.sha256(image).hexdigest() for image in images],
            image_sizes=[len(image) for image in images],
        )
        return cls(metadata=metadata, thumbnail_jpeg=thumbnail_jpeg, burst_jpeg=tuple(burst_jpeg))
