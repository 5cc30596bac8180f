"""The records of one individual (one animal or plant) as it travels from the drone to the base station.

An individual is reported once, as a :class:`Sighting` (its first record, sent when its track is confirmed),
and then refined by :class:`SightingUpdate` deltas (a better position, a better photo, a later last-seen
time, a changed species guess), each naming the individual and a revision number; the station applies the
highest revision it has and never makes a second individual of an update.

A sighting has metadata (small, sent first) and images: one thumbnail and a burst of the best crops, all
JPEG. On the link a record travels as *parts*: part 0 is its metadata as JSON (it carries the SHA-256 of every
image, so the station can check the images end to end), then the images (a sighting: part 1 the thumbnail,
parts 2.. the burst; an update: part 1 its new photo, if any). A :class:`FlightRecord` (the flight that saw
them: its area and track) travels the same way, as part 0 alone. :func:`parse_record` tells them apart by the
JSON's ``record`` field.
"""

from __future__ import annotations

import hashlib
import json
import math
import uuid
from datetime import UTC, datetime
from typing import Annotated, ClassVar, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, field_validator, model_validator

from mapping.errors import DetectionError

JPEG_MAGIC = b"\xff\xd8\xff"
MAX_BURST_IMAGES = 30
MAX_EMBEDDING_DIM = 256
MAX_AREA_POINTS = 500
MAX_TRACK_POINTS = 2000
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


def canonical_uuid(value: str, name: str) -> str:
    """``value`` if it is a UUID in canonical lowercase form; else ValueError naming ``name``."""
    try:
        canonical = str(uuid.UUID(value))
    except (ValueError, AttributeError, TypeError) as error:
        raise ValueError(f"{name} {value!r} is not a UUID") from error
    if canonical != value:
        raise ValueError(f"{name} {value!r} is not in canonical lowercase form")
    return value


def compact_json(record: BaseModel) -> bytes:
    """A record's fields as compact UTF-8 JSON with sorted keys (what travels as part 0)."""
    return json.dumps(record.model_dump(), separators=(",", ":"), sort_keys=True).encode()


def iso_utc(value: str, name: str) -> str:
    """``value`` if it is an ISO 8601 time with a time zone; else ValueError naming ``name``."""
    try:
        parsed = datetime.fromisoformat(value.replace("Z", "+00:00"))
    except ValueError as error:
        raise ValueError(f"{name} {value!r} is not ISO 8601") from error
    if parsed.tzinfo is None:
        raise ValueError(f"{name} {value!r} has no time zone (must be UTC)")
    return value


def finite_floats(values: list[float], name: str) -> list[float]:
    """``values`` if every one is finite; else ValueError naming ``name``."""
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"{name} holds a value that is not finite")
    return values


def finite_scores(value: dict[str, float]) -> dict[str, float]:
    """Scores by name, each finite, each name at most 64 characters; else ValueError."""
    for name, score in value.items():
        if not math.isfinite(score) or len(name) > 64:
            raise ValueError(f"score {name[:64]!r} is not finite or its name is too long")
    return value


def valid_covariance(value: list[float] | None) -> list[float] | None:
    """A horizontal covariance ``[var_e, cov_en, var_n]`` (m^2) that is finite and positive semi-definite."""
    if value is None:
        return None
    var_e, cov_en, var_n = finite_floats(value, "covariance_en_m2")
    if var_e < 0 or var_n < 0 or cov_en * cov_en > var_e * var_n * (1 + 1e-6) + 1e-12:
        raise ValueError("covariance_en_m2 is not positive semi-definite")
    return value


def check_label_and_position(record) -> None:
    """The checks a sighting and an update share: a species unless novel, a finite position."""
    if not record.novel and record.species_id is None:
        raise ValueError("species_id is required when novel is False")
    for value, name in ((record.lat_deg, "lat_deg"), (record.lon_deg, "lon_deg"), (record.alt_m, "alt_m")):
        if not math.isfinite(value):
            raise ValueError(f"{name} is not finite")


def check_image_digests(sha256: list[str], sizes: list[int]) -> None:
    """Image digests are hex SHA-256 and sizes positive, one of each per image."""
    if len(sha256) != len(sizes):
        raise ValueError("image_sha256 and image_sizes differ in length")
    for digest in sha256:
        if len(digest) != 64 or any(c not in "0123456789abcdef" for c in digest):
            raise ValueError(f"image_sha256 entry {digest[:70]!r} is not a hex SHA-256")
    if any(size <= 0 for size in sizes):
        raise ValueError("image_sizes must be positive")


# Fields a sighting and its updates share, validated the same way.
Scores = Annotated[dict[str, float], Field(max_length=32), AfterValidator(finite_scores)]
Embedding = Annotated[
    list[float], Field(max_length=MAX_EMBEDDING_DIM), AfterValidator(lambda v: finite_floats(v, "embedding"))
]
CovarianceEN = Annotated[
    list[float] | None, Field(min_length=3, max_length=3), AfterValidator(valid_covariance)
]


def valid_box(value: list[float]) -> list[float]:
    """A box ``[x0, y0, x1, y1]`` in fractions of a photo (0..1, x0 <= x1, y0 <= y1); else ValueError."""
    x0, y0, x1, y1 = finite_floats(value, "box")
    if not (0.0 <= x0 <= x1 <= 1.0 and 0.0 <= y0 <= y1 <= 1.0):
        raise ValueError(f"box {value} is not [x0, y0, x1, y1] within 0..1")
    return value


PhotoBox = Annotated[list[float], Field(min_length=4, max_length=4), AfterValidator(valid_box)]
LatLon = Annotated[
    list[float], Field(min_length=2, max_length=2), AfterValidator(lambda v: finite_floats(v, "point"))
]


class SightingMetadata(BaseModel):
    """Everything about a sighting but the image bytes; the JSON of link part 0.

    Attributes:
        sighting_id: UUID (canonical lowercase string); the idempotency key end to end.
        drone_id: which vehicle saw it.
        t_ns: mission time of the observation (ns, the message clock of the mission).
        time_utc: UTC ISO 8601 time of the observation as the drone's clock had it.
        lat_deg, lon_deg: WGS84 position of the observed organism (degrees).
        alt_m: altitude above the WGS84 ellipsoid (m).
        uncertainty_m: horizontal radius (m) of the circle around the position that holds the organism
            with 95 % probability (Darwin Core ``coordinateUncertaintyInMeters``).
        species_id: catalogue species the detector matched, or None.
        novel: True when the catalogue check found no match (a possible new species).
        scores: detector/novelty scores by name, each finite.
        model_version: detector model that produced it.
        image_sha256: hex SHA-256 of the thumbnail then each burst image, in part order.
        image_sizes: byte length of each image, same order.
        first_seen_t_ns, last_seen_t_ns: mission times (ns) of the track's first and latest detection.
        covariance_en_m2: horizontal position covariance ``[var_east, cov_east_north, var_north]`` (m^2,
            ENU at the position), or None when the position is only a wide guess.
        embedding: the track's mean appearance embedding (unit vector) under ``model_version``: what the
            station merges individuals and grows the catalogue by.
        observations: detections in the track.
        revision: 0 in the record the drone sends first; a state with updates applied carries the latest
            update's revision (:func:`apply_update`).
        image_boxes: the detector's box in each image (part order), ``[x0, y0, x1, y1]`` fractions of the
            image; empty when not known.
        flight_id: the UUID of the flight that saw it (its :class:`FlightRecord`), or None.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    record: Literal["sighting"] = "sighting"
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
    scores: Scores = Field(default_factory=dict)
    model_version: str = Field(max_length=128)
    image_sha256: list[str] = Field(min_length=1, max_length=1 + MAX_BURST_IMAGES)
    image_sizes: list[int] = Field(min_length=1, max_length=1 + MAX_BURST_IMAGES)
    first_seen_t_ns: int | None = Field(default=None, ge=0)
    last_seen_t_ns: int | None = Field(default=None, ge=0)
    covariance_en_m2: CovarianceEN = None
    embedding: Embedding = Field(default_factory=list)
    observations: int = Field(default=1, ge=1)
    revision: int = Field(default=0, ge=0)
    image_boxes: list[PhotoBox] = Field(default_factory=list, max_length=1 + MAX_BURST_IMAGES)
    flight_id: str | None = None

    @field_validator("sighting_id")
    @classmethod
    def _canonical_uuid(cls, value: str) -> str:
        return canonical_uuid(value, "sighting_id")

    @field_validator("flight_id")
    @classmethod
    def _flight_uuid(cls, value: str | None) -> str | None:
        return None if value is None else canonical_uuid(value, "flight_id")

    @field_validator("time_utc")
    @classmethod
    def _iso_time(cls, value: str) -> str:
        return iso_utc(value, "time_utc")

    @model_validator(mode="after")
    def _consistent(self) -> SightingMetadata:
        check_image_digests(self.image_sha256, self.image_sizes)
        check_label_and_position(self)
        if self.image_boxes and len(self.image_boxes) != len(self.image_sha256):
            raise ValueError("image_boxes and image_sha256 differ in length")
        if (
            self.first_seen_t_ns is not None
            and self.last_seen_t_ns is not None
            and self.last_seen_t_ns < self.first_seen_t_ns
        ):
            raise ValueError("last_seen_t_ns is before first_seen_t_ns")
        return self

    @property
    def part_count(self) -> int:
        """Number of link parts: metadata + thumbnail + burst."""
        return 1 + len(self.image_sha256)

    def to_json_bytes(self) -> bytes:
        """Compact UTF-8 JSON, the payload of part 0."""
        return compact_json(self)

    @classmethod
    def from_json_bytes(cls, data: bytes) -> SightingMetadata:
        """Parse and validate part 0 of a sighting. Raises SightingError naming the bad field."""
        record = parse_record(data)
        if not isinstance(record, cls):
            raise SightingError("sighting metadata invalid: the record is an update, not a sighting")
        return record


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
    def link_id(self) -> str:
        """The id the sighting travels under on the link: the individual's."""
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
        **individual,
    ) -> Sighting:
        """A new sighting with a fresh UUID (unless given) and its image digests.

        Args:
            t_ns: mission time (ns).
            lat_deg, lon_deg, alt_m: WGS84 position (deg, deg, m above the ellipsoid).
            uncertainty_m: horizontal 95 % radius (m).
            novel: no catalogue match.
            thumbnail_jpeg, burst_jpeg: JPEG bytes.
            utc_ns: wall-clock UTC time in ns since the epoch (defaults to now).
            **individual: the other :class:`SightingMetadata` fields (``first_seen_t_ns``, ``embedding``...).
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
            **individual,
        )
        return cls(metadata=metadata, thumbnail_jpeg=thumbnail_jpeg, burst_jpeg=tuple(burst_jpeg))


class SightingUpdate(BaseModel):
    """A delta to an individual already reported: the JSON of its part 0, and the new photo, if any.

    The fields are the individual's state as of ``revision`` (not differences): the station keeps, per
    individual, the update of the highest revision, so updates may arrive late, twice, or out of order, even
    before the sighting they update.

    Attributes:
        update_id: UUID of this update (its idempotency key on the link).
        sighting_id: the individual it updates.
        revision: 1, 2, ... in the order the drone made them.
        t_ns: mission time the update was made (ns).
        last_seen_t_ns, observations: the track as of this update.
        lat_deg, lon_deg, alt_m, uncertainty_m, covariance_en_m2: the refined position, as in a sighting.
        species_id, novel, scores, embedding: the label as of this update.
        photo_sha256, photo_size: SHA-256 (hex) and length of the new photo (part 1), or None without one.
        photo_box: the detector's box in the new photo (as a sighting's ``image_boxes``), or None.
        photo_jpeg: the new photo's bytes (not in the JSON).
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    record: Literal["update"] = "update"
    update_id: str
    sighting_id: str
    drone_id: str = Field(default="drone", min_length=1, max_length=64)
    revision: int = Field(ge=1, le=1_000_000)
    t_ns: int = Field(ge=0)
    last_seen_t_ns: int = Field(ge=0)
    observations: int = Field(ge=1)
    lat_deg: float = Field(ge=-90.0, le=90.0)
    lon_deg: float = Field(ge=-180.0, le=180.0)
    alt_m: float = Field(ge=-1000.0, le=20000.0)
    uncertainty_m: float = Field(ge=0.0, le=1.0e5)
    covariance_en_m2: CovarianceEN = None
    species_id: str | None = Field(default=None, max_length=128)
    novel: bool
    scores: Scores = Field(default_factory=dict)
    embedding: Embedding = Field(default_factory=list)
    photo_sha256: str | None = None
    photo_size: int | None = Field(default=None, gt=0)
    photo_box: PhotoBox | None = None
    photo_jpeg: bytes | None = Field(default=None, exclude=True)

    @field_validator("update_id", "sighting_id")
    @classmethod
    def _canonical_uuid(cls, value: str, info) -> str:
        return canonical_uuid(value, info.field_name)

    @model_validator(mode="after")
    def _consistent(self) -> SightingUpdate:
        check_label_and_position(self)
        if (self.photo_sha256 is None) != (self.photo_size is None):
            raise ValueError("photo_sha256 and photo_size come together")
        if self.photo_sha256 is not None:
            check_image_digests([self.photo_sha256], [self.photo_size])
        if self.photo_jpeg is not None:
            if not is_jpeg(self.photo_jpeg):
                raise ValueError("the update's photo is not a JPEG")
            if hashlib.sha256(self.photo_jpeg).hexdigest() != self.photo_sha256:
                raise ValueError("the update's photo does not match photo_sha256")
        return self

    @property
    def images(self) -> tuple[bytes, ...]:
        """The new photo (part 1), or nothing."""
        return (self.photo_jpeg,) if self.photo_jpeg is not None else ()

    @property
    def part_count(self) -> int:
        """Number of link parts: the update's JSON and its photo, if any."""
        return 1 + (self.photo_sha256 is not None)

    @property
    def link_id(self) -> str:
        """The id the update travels under on the link (its own, not the individual's)."""
        return self.update_id

    def to_json_bytes(self) -> bytes:
        """Compact UTF-8 JSON, the payload of part 0 (without the photo's bytes)."""
        return compact_json(self)

    def parts(self) -> list[bytes]:
        """The link parts: [update JSON, photo?]."""
        return [self.to_json_bytes(), *self.images]

    @classmethod
    def create(
        cls, *, photo_jpeg: bytes | None = None, update_id: str | None = None, **fields
    ) -> SightingUpdate:
        """A new update with a fresh UUID and, with a photo, its digest; ``fields`` as the attributes."""
        if photo_jpeg is not None:
            fields.update(photo_sha256=hashlib.sha256(photo_jpeg).hexdigest(), photo_size=len(photo_jpeg))
        return cls(update_id=update_id or str(uuid.uuid4()), photo_jpeg=photo_jpeg, **fields)


class FlightRecord(BaseModel):
    """A survey flight as the station shows it: its area, its estimated track and its times.

    The drone sends one at take-off (revision 0: the area), then again as the flight goes and at its end,
    each a new revision under its own ``record_id`` with the whole track so far; the station keeps the
    highest revision of each ``flight_id``. The individuals it saw name it by ``flight_id``.

    Attributes:
        record_id: UUID of this revision (its idempotency key on the link).
        flight_id: UUID of the flight.
        drone_id: which vehicle flew it.
        revision: 0, 1, ... in the order the drone made them.
        started_utc, ended_utc: UTC ISO 8601 times of take-off and of landing (None while flying).
        area_latlon_deg: the survey area's polygon, WGS84 ``[lat, lon]`` (degrees).
        track_latlon_deg: the estimated track, WGS84 ``[lat, lon]`` (degrees), decimated.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    record: Literal["flight"] = "flight"
    record_id: str
    flight_id: str
    drone_id: str = Field(default="drone", min_length=1, max_length=64)
    revision: int = Field(ge=0, le=1_000_000)
    started_utc: str = Field(max_length=40)
    ended_utc: str | None = Field(default=None, max_length=40)
    area_latlon_deg: list[LatLon] = Field(default_factory=list, max_length=MAX_AREA_POINTS)
    track_latlon_deg: list[LatLon] = Field(default_factory=list, max_length=MAX_TRACK_POINTS)

    @field_validator("record_id", "flight_id")
    @classmethod
    def _canonical_uuid(cls, value: str, info) -> str:
        return canonical_uuid(value, info.field_name)

    @field_validator("started_utc", "ended_utc")
    @classmethod
    def _iso_time(cls, value: str | None) -> str | None:
        return None if value is None else iso_utc(value, "flight time")

    @property
    def link_id(self) -> str:
        """The id this revision travels under on the link."""
        return self.record_id

    # What the outbox asks of a record: a flight is no possible new species and has no images.
    novel: ClassVar[bool] = False
    images: ClassVar[tuple[bytes, ...]] = ()

    def to_json_bytes(self) -> bytes:
        """Compact UTF-8 JSON, the payload of part 0."""
        return compact_json(self)

    def parts(self) -> list[bytes]:
        """The link parts: [the record's JSON]."""
        return [self.to_json_bytes()]


def apply_update(metadata: SightingMetadata, update: SightingUpdate) -> SightingMetadata:
    """The individual's state with ``update`` applied, or ``metadata`` when the update is not newer.

    Raises:
        SightingError: the update is of another individual.
    """
    if update.sighting_id != metadata.sighting_id:
        raise SightingError(
            f"update {update.update_id} is of {update.sighting_id}, not {metadata.sighting_id}"
        )
    if update.revision <= metadata.revision:
        return metadata
    fields = update.model_dump(
        include={
            "lat_deg", "lon_deg", "alt_m", "uncertainty_m", "covariance_en_m2", "species_id", "novel",
            "scores", "embedding", "last_seen_t_ns", "observations", "revision",
        }
    )  # fmt: skip
    return SightingMetadata.model_validate({**metadata.model_dump(), **fields})


def parse_record(data: bytes) -> SightingMetadata | SightingUpdate | FlightRecord:
    """Parse and validate a record's part 0: a sighting's metadata, an update or a flight (by its ``record``
    field).

    Raises:
        SightingError: not UTF-8 JSON, not an object, an unknown record kind, or a bad field (named).
    """
    try:
        raw = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise SightingError(f"sighting metadata is not UTF-8 JSON: {error}") from error
    if not isinstance(raw, dict):
        raise SightingError("sighting metadata is not a JSON object")
    kind = raw.get("record", "sighting")
    model = (
        {"sighting": SightingMetadata, "update": SightingUpdate, "flight": FlightRecord}.get(kind)
        if isinstance(kind, str)
        else None
    )
    if model is None:
        raise SightingError(f"sighting metadata invalid: unknown record kind {str(kind)[:40]!r}")
    try:
        return model.model_validate(raw)
    except ValueError as error:
        raise SightingError(f"{kind} metadata invalid: {error}") from error
