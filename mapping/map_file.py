"""The survey map file: a :class:`~mapping.keyframe_map.KeyframeMap` saved after a flight, loaded on the next.

Format (version 1): a zip archive (stored, not compressed: descriptors do not compress) of

- ``header.json``: UTF-8 JSON object with ``format`` (``"sylvan-survey-map"``), ``format_version`` (1),
  ``sylvan_version``, ``created_utc`` (ISO 8601),
  ``vocabulary_sha256`` (:func:`vocabulary_fingerprint`), ``rig`` (the rectified cam0 matrix ``K_rectified``
  3x3 px, ``baseline_m``, ``T_body_cam0`` 4x4), ``area`` (the home the map's flight was flown from:
  ``{"lat_deg", "lon_deg", "alt_m"}``, or null when it had none), ``frame`` (what the map frame is: the
  odometry frame of the flight that made the map — origin at its start, z up, heading
  ``frame["heading"]``: ``"enu"`` when the flight knew its compass heading, ``"start"`` when the map's x axis
  is the start's heading), ``keyframe_count``, ``feature_count``, ``arrays`` (per array: ``dtype``, ``shape``,
  ``sha256`` of its ``.npy`` member), ``checksum`` (SHA-256 of the header's canonical JSON without
  ``checksum``: sorted keys, no spaces);
- one ``.npy`` member per array (never pickled objects; read with ``allow_pickle=False``):
  ``keyframe_id`` (K,) int64, ``t_ns`` (K,) int64, ``T_map_body`` (K, 4, 4) float64,
  ``feature_offsets`` (K + 1,) int64 (keyframe k's features are rows ``offsets[k]:offsets[k + 1]`` of):
  ``keypoints_px`` (N, 2) float64, ``descriptors`` (N, 32) uint8, ``octaves`` (N,) int64,
  ``points_cam_m`` (N, 3) float64 (NaN rows without stereo depth), ``disparity_px`` (N,) float64.

A map file is input from disk, so it is treated as untrusted: sizes are bounded before reading, every array's
dtype, shape and hash are checked against the header, and every pose must be a rigid transform. The file is
written atomically (a temporary file in the same folder, fsync, rename), so a crash leaves the old map or the
new one, never half of one.

Refusals (each a :class:`MapFileError`, a :class:`~mapping.errors.DataError`): :class:`CorruptMapError`
(not a map, truncated, altered, inconsistent), :class:`MapVersionError` (a format version this code does not
read), :class:`RigMismatchError` (another rig: the rectified intrinsics, baseline or cam0 pose in
the body differ beyond ``RIG_TOLERANCE``, the test :meth:`KeyframeMap.compatibility_error` the estimator
applies; a recalibrated rig is another rig, since the features are its pixels),
:class:`AreaMismatchError` (a home farther than ``AREA_RADIUS_M`` from the map's; unchecked, with a logged
note, when either side has no home), :class:`VocabularyMismatchError` (built with other visual words).
:func:`load_map_or_none` is the flight's way in: a refused map is logged and the flight goes on without it.
"""

from __future__ import annotations

import datetime
import hashlib
import io
import json
import logging
import os
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mapping.errors import DataError
from mapping.frames import LocalTangentPlane, is_rigid_transform
from mapping.keyframe_map import KeyframeMap, KeyframeMapError, MapKeyframe
from mapping.place_features import PlaceFeatures
from mapping.vocabulary import Vocabulary

logger = logging.getLogger(__name__)

FORMAT_NAME = "sylvan-survey-map"
FORMAT_VERSION = 1
AREA_RADIUS_M = 500.0  # a survey area is ~100 m across; farther homes fly over another place
RIG_TOLERANCE = 1e-6  # relative for K and the baseline, absolute for T_body_cam0: the estimator's own test
MAX_FILE_BYTES = 2 << 30  # bounds what a hostile file can make us read
_HEADER = "header.json"
_MAX_HEADER_BYTES = 1 << 20
_KEYFRAME_ARRAYS = {"keyframe_id": ("int64", 1), "t_ns": ("int64", 1), "T_map_body": ("float64", 3)}
_FEATURE_ARRAYS = {
    "keypoints_px": ("float64", (2,)),
    "descriptors": ("uint8", (32,)),
    "octaves": ("int64", ()),
    "points_cam_m": ("float64", (3,)),
    "disparity_px": ("float64", ()),
}


class MapFileError(DataError):
    """A survey map file was refused; ``origin`` is the file."""


class CorruptMapError(MapFileError):
    """The file is not a readable survey map: garbage, truncated, altered or inconsistent."""


class MapVersionError(MapFileError):
    """The file is a survey map of a format version this code does not read."""


class RigMismatchError(MapFileError):
    """The map was made with another stereo rig (intrinsics, baseline or extrinsics differ)."""


class AreaMismatchError(MapFileError):
    """The map was made over another area (its home is too far from this flight's)."""


class VocabularyMismatchError(MapFileError):
    """The map's keyframes were indexed with other visual words."""


@dataclass(frozen=True, slots=True)
class RigFingerprint:
    """What a map's features depend on of the rig: the rectified cam0 and the stereo baseline.

    Attributes:
        K_rectified: 3x3 camera matrix of the rectified cam0, pixels.
        baseline_m: stereo baseline, metres.
        T_body_cam0: 4x4 pose of the rectified cam0 in the body (FLU), metres.
    """

    K_rectified: np.ndarray
    baseline_m: float
    T_body_cam0: np.ndarray

    @classmethod
    def of_rig(cls, rig) -> RigFingerprint:
        """The fingerprint of a :class:`~mapping.calibration.StereoRig` (raw or rectified), rectified as the
        VO front end rectifies it."""
        from mapping.calibration_io import rectify_rig

        rectified = rectify_rig(rig).rig
        return cls(rectified.cam0.K, rectified.baseline_m, rectified.cam0.T_body_cam)

    @classmethod
    def of_map(cls, keyframe_map: KeyframeMap) -> RigFingerprint:
        return cls(keyframe_map.K_rectified, keyframe_map.baseline_m, keyframe_map.T_body_cam0)


def vocabulary_fingerprint(vocabulary: Vocabulary) -> str:
    """SHA-256 (hex) of a vocabulary's tree and weights: equal for the same words."""
    digest = hashlib.sha256(np.int64(vocabulary.branching).tobytes())
    for centres, valid in zip(vocabulary.centres, vocabulary.valid, strict=True):
        digest.update(np.ascontiguousarray(centres, np.uint8).tobytes())
        digest.update(np.packbits(np.asarray(valid, bool)).tobytes())
    digest.update(np.asarray(vocabulary.idf, np.float32).tobytes())  # stored as float32 in the shipped file
    return digest.hexdigest()


def _sylvan_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("sylvan")
    except PackageNotFoundError:
        return "unknown"


def _canonical(header: dict) -> bytes:
    return json.dumps(header, sort_keys=True, separators=(",", ":")).encode()


def _npy_bytes(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.lib.format.write_array(buffer, np.ascontiguousarray(array), allow_pickle=False)
    return buffer.getvalue()


def _pack(keyframe_map: KeyframeMap) -> dict[str, np.ndarray]:
    keyframes = list(keyframe_map)
    features = [k.features for k in keyframes]
    counts = [len(f.descriptors) for f in features]
    arrays = {
        "keyframe_id": np.array([k.keyframe_id for k in keyframes], dtype=np.int64),
        "t_ns": np.array([k.t_ns for k in keyframes], dtype=np.int64),
        "T_map_body": np.array([k.T_map_body for k in keyframes], dtype=np.float64).reshape(-1, 4, 4),
        "feature_offsets": np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
    }
    for name, (dtype, row) in _FEATURE_ARRAYS.items():
        parts = [np.asarray(getattr(f, name), dtype=dtype).reshape((-1, *row)) for f in features]
        arrays[name] = np.concatenate(parts) if parts else np.zeros((0, *row), dtype=dtype)
    return arrays


def save_map(
    path: Path | str,
    keyframe_map: KeyframeMap,
    *,
    home: LocalTangentPlane | None,
    heading: str = "start",
    created_utc: datetime.datetime | None = None,
) -> Path:
    """Writes ``keyframe_map`` to ``path`` atomically, in the format of this module.

    Args:
        path: the file to write (replaced if it exists).
        keyframe_map: the keyframes, poses in the map frame (the rig fingerprint is the map's own).
        home: where the flight was flown from (the map's area); None when unknown (no GPS).
        heading: what the map frame's x axis is: ``"enu"`` (east, the flight knew its heading) or ``"start"``.
        created_utc: the time stamped in the header (now by default).

    Returns:
        The path written.
    """
    if heading not in ("enu", "start"):
        raise ValueError(f"heading must be 'enu' or 'start', got {heading!r}")
    path = Path(path)
    arrays = _pack(keyframe_map)
    members = {f"{name}.npy": _npy_bytes(array) for name, array in arrays.items()}
    fingerprint = RigFingerprint.of_map(keyframe_map)
    header = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "sylvan_version": _sylvan_version(),
        "created_utc": (created_utc or datetime.datetime.now(datetime.UTC)).isoformat(),
        "vocabulary_sha256": vocabulary_fingerprint(keyframe_map.vocabulary),
        "rig": {
            "K_rectified": np.asarray(fingerprint.K_rectified, float).tolist(),
            "baseline_m": float(fingerprint.baseline_m),
            "T_body_cam0": np.asarray(fingerprint.T_body_cam0, float).tolist(),
        },
        "area": None
        if home is None
        else {"lat_deg": home.lat_deg, "lon_deg": home.lon_deg, "alt_m": home.alt_m},
        "frame": {
            "name": "map",
            "definition": "odometry frame of the mapping flight: origin at its start, z up",
            "heading": heading,
        },
        "keyframe_count": len(arrays["keyframe_id"]),
        "feature_count": len(arrays["descriptors"]),
        "arrays": {
            name: {
                "dtype": str(array.dtype),
                "shape": list(array.shape),
                "sha256": hashlib.sha256(members[f"{name}.npy"]).hexdigest(),
            }
            for name, array in arrays.items()
        },
    }
    header["checksum"] = hashlib.sha256(_canonical(header)).hexdigest()
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(handle, "wb") as stream:
            with zipfile.ZipFile(stream, "w", zipfile.ZIP_STORED) as archive:
                archive.writestr(_HEADER, json.dumps(header, indent=1))
                for name, data in members.items():
                    archive.writestr(name, data)
            stream.flush()
            os.fsync(stream.fileno())
        # mkstemp makes the file private; a map is a flight's ordinary output (a replaced one keeps its mode).
        os.chmod(temporary, path.stat().st_mode & 0o777 if path.exists() else 0o644)
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
    logger.info(
        "survey map saved: %d keyframes, %d features -> %s",
        header["keyframe_count"], header["feature_count"], path,
    )  # fmt: skip
    return path


def _read_header(archive: zipfile.ZipFile, origin: str) -> dict:
    try:
        info = archive.getinfo(_HEADER)
    except KeyError:
        raise CorruptMapError("not a survey map: no header.json", origin=origin) from None
    if info.file_size > _MAX_HEADER_BYTES:
        raise CorruptMapError(f"header of {info.file_size} bytes (> {_MAX_HEADER_BYTES})", origin=origin)
    try:
        header = json.loads(archive.read(info).decode())
    except (UnicodeDecodeError, json.JSONDecodeError, zipfile.BadZipFile, OSError) as error:
        raise CorruptMapError(f"unreadable header: {error}", origin=origin) from None
    if not isinstance(header, dict) or header.get("format") != FORMAT_NAME:
        raise CorruptMapError("not a survey map: the header does not name the format", origin=origin)
    version = header.get("format_version")
    if version != FORMAT_VERSION:
        raise MapVersionError(
            f"format version {version!r}; this Sylvan reads version {FORMAT_VERSION}", origin=origin
        )
    stated = header.pop("checksum", None)
    if stated != hashlib.sha256(_canonical(header)).hexdigest():
        raise CorruptMapError("the header's checksum does not match its contents", origin=origin)
    return header


def read_map_header(path: Path | str) -> dict:
    """The checked header of a map file (format, versions, rig, area, frame, counts), without its arrays.

    Raises:
        CorruptMapError, MapVersionError: as :func:`load_map`.
    """
    with _open_archive(Path(path)) as archive:
        return _read_header(archive, str(path))


def _open_archive(path: Path) -> zipfile.ZipFile:
    origin = str(path)
    try:
        size = path.stat().st_size
        if size > MAX_FILE_BYTES:
            raise CorruptMapError(f"{size} bytes (> {MAX_FILE_BYTES})", origin=origin)
        return zipfile.ZipFile(path, "r")
    except FileNotFoundError:
        raise MapFileError("no such map file", origin=origin) from None
    except (zipfile.BadZipFile, OSError, ValueError) as error:
        raise CorruptMapError(
            f"not a survey map (not a readable zip archive: {error})", origin=origin
        ) from None


def _read_arrays(archive: zipfile.ZipFile, header: dict, origin: str) -> dict[str, np.ndarray]:
    described = header.get("arrays")
    expected = set(_KEYFRAME_ARRAYS) | {"feature_offsets"} | set(_FEATURE_ARRAYS)
    if not isinstance(described, dict) or set(described) != expected:
        raise CorruptMapError("the header does not list the map's arrays", origin=origin)
    total = 0
    arrays = {}
    for name in sorted(expected):
        try:
            info = archive.getinfo(f"{name}.npy")
        except KeyError:
            raise CorruptMapError(f"array {name} is missing", origin=origin) from None
        total += info.file_size
        if total > MAX_FILE_BYTES:
            raise CorruptMapError(f"arrays of more than {MAX_FILE_BYTES} bytes", origin=origin)
        try:
            data = archive.read(info)
        except (zipfile.BadZipFile, OSError, EOFError) as error:  # CRC error, truncated member
            raise CorruptMapError(f"array {name} is unreadable: {error}", origin=origin) from None
        if hashlib.sha256(data).hexdigest() != described[name].get("sha256"):
            raise CorruptMapError(f"array {name} does not match its checksum", origin=origin)
        try:
            array = np.lib.format.read_array(io.BytesIO(data), allow_pickle=False)
        except (ValueError, OSError, EOFError) as error:
            raise CorruptMapError(f"array {name} is not a plain array: {error}", origin=origin) from None
        if str(array.dtype) != described[name].get("dtype") or list(array.shape) != described[name].get(
            "shape"
        ):
            raise CorruptMapError(f"array {name} is not the {described[name]} the header says", origin=origin)
        arrays[name] = array
    return arrays


def _check_arrays(arrays: dict[str, np.ndarray], header: dict, origin: str) -> None:
    """Raises CorruptMapError unless the arrays are one consistent set of keyframes."""
    count = header.get("keyframe_count")
    for name, (dtype, ndim) in _KEYFRAME_ARRAYS.items():
        array = arrays[name]
        if str(array.dtype) != dtype or array.ndim != ndim or len(array) != count:
            raise CorruptMapError(f"{name} is not {count} rows of {dtype}", origin=origin)
    if arrays["T_map_body"].shape[1:] != (4, 4):
        raise CorruptMapError("T_map_body is not (K, 4, 4)", origin=origin)
    if len(np.unique(arrays["keyframe_id"])) != count:
        raise CorruptMapError("keyframe ids repeat", origin=origin)
    offsets = arrays["feature_offsets"]
    num_features = header.get("feature_count")
    if (
        str(offsets.dtype) != "int64" or offsets.shape != (count + 1,) or offsets[0] != 0
        or offsets[-1] != num_features or np.any(np.diff(offsets) < 0)
    ):  # fmt: skip
        raise CorruptMapError("feature offsets do not partition the features", origin=origin)
    for name, (dtype, row) in _FEATURE_ARRAYS.items():
        array = arrays[name]
        if str(array.dtype) != dtype or array.shape != (num_features, *row):
            raise CorruptMapError(f"{name} is not ({num_features}, {row}) {dtype}", origin=origin)
    if not np.isfinite(arrays["keypoints_px"]).all():
        raise CorruptMapError("keypoints are not finite", origin=origin)
    bad = [
        int(i)
        for i, T in zip(arrays["keyframe_id"], arrays["T_map_body"], strict=True)
        if not is_rigid_transform(T)
    ]
    if bad:
        raise CorruptMapError(f"keyframe {bad[0]}'s pose is not a rigid transform", origin=origin)


def _check_compatible(
    header: dict, rig: RigFingerprint, home: LocalTangentPlane | None, vocabulary: Vocabulary, origin: str
) -> None:
    if header.get("vocabulary_sha256") != vocabulary_fingerprint(vocabulary):
        raise VocabularyMismatchError("the map was indexed with another vocabulary", origin=origin)
    try:
        stored = header["rig"]
        mine = RigFingerprint(
            np.array(stored["K_rectified"], float).reshape(3, 3),
            float(stored["baseline_m"]),
            np.array(stored["T_body_cam0"], float).reshape(4, 4),
        )
        area = header["area"]
        map_home = (
            None if area is None else LocalTangentPlane(area["lat_deg"], area["lon_deg"], area["alt_m"])
        )
    except (KeyError, TypeError, ValueError) as error:
        raise CorruptMapError(f"the header's rig or area is malformed: {error!r}", origin=origin) from None
    if not (
        np.isfinite(mine.K_rectified).all() and mine.baseline_m > 0 and is_rigid_transform(mine.T_body_cam0)
    ):
        raise CorruptMapError("the header's rig is not a valid calibration", origin=origin)
    empty = KeyframeMap(vocabulary, mine.T_body_cam0, mine.K_rectified, mine.baseline_m)
    reason = empty.compatibility_error(rig.T_body_cam0, rig.K_rectified, rig.baseline_m, RIG_TOLERANCE)
    if reason is not None:
        raise RigMismatchError(f"another rig: {reason}", origin=origin)
    if map_home is None or home is None:
        logger.info(
            "survey map %s: area not checked (%s has no home)",
            origin,
            "the map" if map_home is None else "this flight",
        )
        return
    distance_m = float(np.linalg.norm(map_home.to_enu(home.lat_deg, home.lon_deg, home.alt_m)[:2]))
    if distance_m > AREA_RADIUS_M:
        raise AreaMismatchError(
            f"another area: this flight's home is {distance_m:.0f} m from the map's"
            f" (> {AREA_RADIUS_M:.0f} m)",
            origin=origin,
        )


def load_map(
    path: Path | str,
    *,
    rig,
    home: LocalTangentPlane | None,
    vocabulary: Vocabulary | None = None,
) -> KeyframeMap:
    """Reads a map file for a flight with ``rig`` from ``home``; its keyframes come back ``fixed``.

    Args:
        path: the map file.
        rig: this flight's :class:`~mapping.calibration.StereoRig` (raw or rectified) or its
            :class:`RigFingerprint`.
        home: this flight's home (None when it has none: the area is then not checked).
        vocabulary: the words this flight indexes with (the shipped vocabulary by default).

    Raises:
        MapFileError: the file is missing; :class:`CorruptMapError`, :class:`MapVersionError`,
            :class:`RigMismatchError`, :class:`AreaMismatchError`, :class:`VocabularyMismatchError`: refused,
            with the reason.
    """
    path = Path(path)
    origin = str(path)
    fingerprint = rig if isinstance(rig, RigFingerprint) else RigFingerprint.of_rig(rig)
    vocabulary = vocabulary if vocabulary is not None else Vocabulary.load()
    with _open_archive(path) as archive:
        header = _read_header(archive, origin)
        _check_compatible(header, fingerprint, home, vocabulary, origin)
        arrays = _read_arrays(archive, header, origin)
    _check_arrays(arrays, header, origin)
    stored = header["rig"]
    keyframe_map = KeyframeMap(
        vocabulary, np.array(stored["T_body_cam0"]), np.array(stored["K_rectified"]), stored["baseline_m"]
    )
    offsets = arrays["feature_offsets"]
    try:
        for k, keyframe_id in enumerate(arrays["keyframe_id"]):
            rows = slice(offsets[k], offsets[k + 1])
            features = PlaceFeatures(*(arrays[name][rows] for name in _FEATURE_ARRAYS))
            keyframe_map.add(
                MapKeyframe(
                    int(keyframe_id), int(arrays["t_ns"][k]), arrays["T_map_body"][k], features, fixed=True
                )
            )
    except (KeyframeMapError, ValueError) as error:
        raise CorruptMapError(f"keyframes refused: {error}", origin=origin) from None
    logger.info(
        "survey map loaded: %d keyframes from %s (made %s)", len(keyframe_map), path, header["created_utc"]
    )
    return keyframe_map


def load_map_or_none(
    path: Path | str, *, rig, home: LocalTangentPlane | None, vocabulary: Vocabulary | None = None
) -> tuple[KeyframeMap | None, str | None]:
    """:func:`load_map` for a flight that goes on without a refused map.

    Returns:
        (the map, None), or (None, the reason it was refused), the reason logged as a warning.
    """
    try:
        return load_map(path, rig=rig, home=home, vocabulary=vocabulary), None
    except MapFileError as error:
        logger.warning("survey map refused, going on without it: %s", error)
        return None, f"{type(error).__name__}: {error}"
