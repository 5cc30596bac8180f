"""The survey map file: a saved map loads back as it was; every bad or mismatched file is refused."""

from __future__ import annotations

import io
import json
import logging
import zipfile

import numpy as np
import pytest

from mapping import map_file
from mapping.calibration_io import rectify_rig
from mapping.datasets import EurocDataset, KittiOdometry
from mapping.errors import DataError
from mapping.frames import LocalTangentPlane
from mapping.keyframe_map import KeyframeMap, MapKeyframe
from mapping.map_file import (
    AreaMismatchError,
    CorruptMapError,
    MapFileError,
    MapVersionError,
    RigFingerprint,
    RigMismatchError,
    VocabularyMismatchError,
    load_map,
    load_map_or_none,
    read_map_header,
    save_map,
)
from mapping.vocabulary import Vocabulary, train_vocabulary
from tests.mapping._place_data import euroc_sequence

pytestmark = pytest.mark.data

HOME = LocalTangentPlane(46.5, 7.9, 1200.0)


@pytest.fixture(scope="module")
def euroc(shared_data):
    """(a keyframe map of every 15th MH_01 frame at its true body pose, the raw rig)."""
    dataset = EurocDataset(shared_data / "euroc-mh01-7s")
    rectified = rectify_rig(dataset.rig).rig
    sequence = euroc_sequence(shared_data, step=15)
    vocabulary = Vocabulary.load()
    keyframe_map = KeyframeMap(vocabulary, rectified.cam0.T_body_cam, rectified.cam0.K, rectified.baseline_m)
    T_cam0_body = np.linalg.inv(rectified.cam0.T_body_cam)
    for k, (features, T_world_cam) in enumerate(zip(sequence.features, sequence.T_world_cam, strict=True)):
        keyframe_map.add(MapKeyframe(100 + k, 1_000_000 * k, T_world_cam @ T_cam0_body, features))
    return keyframe_map, dataset.rig


@pytest.fixture
def saved(euroc, tmp_path):
    keyframe_map, rig = euroc
    return save_map(tmp_path / "area.map", keyframe_map, home=HOME), rig


def _rewrite(path, change_header=None, change_member=None):
    """Rewrites a map file with its header and/or one member changed (the header's checksum made valid)."""
    with zipfile.ZipFile(path) as archive:
        members = {name: archive.read(name) for name in archive.namelist()}
    header = json.loads(members["header.json"])
    if change_member is not None:
        name, data = change_member(members)
        members[name] = data
    if change_header is not None:
        header.pop("checksum")
        change_header(header)
        header["checksum"] = map_file.hashlib.sha256(map_file._canonical(header)).hexdigest()
        members["header.json"] = json.dumps(header).encode()
    with zipfile.ZipFile(path, "w") as archive:
        for name, data in members.items():
            archive.writestr(name, data)


def test_a_saved_map_loads_back_as_the_same_fixed_keyframes(euroc, saved):
    keyframe_map, _ = euroc
    path, rig = saved
    loaded = load_map(path, rig=rig, home=HOME)
    assert len(loaded) == len(keyframe_map) == 10
    np.testing.assert_array_equal(loaded.K_rectified, keyframe_map.K_rectified)
    assert loaded.baseline_m == keyframe_map.baseline_m
    for original, back in zip(keyframe_map, loaded, strict=True):
        assert (back.keyframe_id, back.t_ns, back.fixed) == (original.keyframe_id, original.t_ns, True)
        # The file holds the pose bit for bit; the map re-orthonormalises what it is given (to 1e-15).
        np.testing.assert_allclose(back.T_map_body, original.T_map_body, rtol=0.0, atol=1e-12)
        for name in ("keypoints_px", "descriptors", "octaves", "points_cam_m", "disparity_px"):
            np.testing.assert_array_equal(getattr(back.features, name), getattr(original.features, name))
    # The index is rebuilt: a query finds the same keyframes with the same scores.
    query = keyframe_map.get(104).features
    assert loaded.candidates(query, 3) == keyframe_map.candidates(query, 3)
    assert loaded.candidates(query, 1)[0].keyframe_id == 104


def test_the_header_documents_the_map(saved, euroc):
    path, _ = saved
    header = read_map_header(path)
    assert header["format"] == "sylvan-survey-map" and header["format_version"] == 1
    assert header["keyframe_count"] == 10
    assert header["feature_count"] == sum(len(k.features.descriptors) for k in euroc[0])
    assert header["area"] == {"lat_deg": 46.5, "lon_deg": 7.9, "alt_m": 1200.0}
    assert header["frame"]["heading"] == "start"
    assert header["vocabulary_sha256"] == map_file.vocabulary_fingerprint(Vocabulary.load())
    # Written atomically: no temporary file is left beside it; saving again replaces it.
    save_map(path, euroc[0], home=None, heading="enu")
    assert [p.name for p in path.parent.iterdir()] == ["area.map"]
    assert path.stat().st_mode & 0o777 == 0o644  # not the temporary file's private mode
    assert read_map_header(path)["area"] is None and read_map_header(path)["frame"]["heading"] == "enu"


@pytest.mark.parametrize(
    "damage",
    ["garbage", "empty", "truncated", "flipped byte", "not a map", "object array", "bad pose", "bad header"],
)
def test_a_corrupt_file_is_refused_with_its_reason(saved, damage):
    path, rig = saved
    data = path.read_bytes()
    if damage == "garbage":
        path.write_bytes(np.random.default_rng(0).bytes(5000))
    elif damage == "empty":
        path.write_bytes(b"")
    elif damage == "truncated":
        path.write_bytes(data[: len(data) // 2])
    elif damage == "flipped byte":
        # Inside the descriptors' member: the zip's CRC or the header's SHA-256 catches it.
        with zipfile.ZipFile(path) as archive:
            info = archive.getinfo("descriptors.npy")
        position = info.header_offset + 30 + len(info.filename) + 500
        path.write_bytes(data[:position] + bytes([data[position] ^ 0x40]) + data[position + 1 :])
    elif damage == "not a map":
        with zipfile.ZipFile(path, "w") as archive:
            archive.writestr("header.json", json.dumps({"format": "something else"}))
    elif damage == "object array":  # a pickle in disguise: never unpickled

        def pickled(members):
            buffer = io.BytesIO()
            np.save(buffer, np.array([{"a": 1}], dtype=object), allow_pickle=True)
            return "octaves.npy", buffer.getvalue()

        def listed(header):
            digest = map_file.hashlib.sha256(pickled(None)[1]).hexdigest()
            header["arrays"]["octaves"]["sha256"] = digest

        _rewrite(path, change_header=listed, change_member=pickled)
    elif damage == "bad pose":

        def scaled(members):
            poses = np.load(io.BytesIO(members["T_map_body.npy"]))
            poses[3, :3, :3] *= 2.0
            return "T_map_body.npy", map_file._npy_bytes(poses)

        def listed(header):
            header["arrays"]["T_map_body"]["sha256"] = map_file.hashlib.sha256(scaled_bytes).hexdigest()

        scaled_bytes = None
        with zipfile.ZipFile(path) as archive:
            scaled_bytes = scaled({"T_map_body.npy": archive.read("T_map_body.npy")})[1]
        _rewrite(path, change_header=listed, change_member=scaled)
    elif damage == "bad header":
        _rewrite(path, change_header=lambda header: header.update(keyframe_count=11))
    with pytest.raises(CorruptMapError) as refused:
        load_map(path, rig=rig, home=HOME)
    assert str(path) in str(refused.value) and isinstance(refused.value, DataError)


def test_a_header_edited_without_its_checksum_is_refused(saved):
    path, rig = saved
    with zipfile.ZipFile(path) as archive:
        members = {name: archive.read(name) for name in archive.namelist()}
    header = json.loads(members["header.json"])
    header["area"] = None  # would skip the area check
    members["header.json"] = json.dumps(header).encode()
    with zipfile.ZipFile(path, "w") as archive:
        for name, data in members.items():
            archive.writestr(name, data)
    with pytest.raises(CorruptMapError, match="checksum"):
        load_map(path, rig=rig, home=LocalTangentPlane(0.0, 0.0, 0.0))


def test_another_format_version_is_refused(saved):
    path, rig = saved
    _rewrite(path, change_header=lambda header: header.update(format_version=2))
    with pytest.raises(MapVersionError, match="format version 2"):
        load_map(path, rig=rig, home=HOME)


def test_another_rig_is_refused(saved, shared_data):
    path, rig = saved
    with pytest.raises(RigMismatchError, match="another rig"):
        load_map(path, rig=KittiOdometry(shared_data / "kitti-seq1").rig, home=HOME)
    # The same cameras with a 1 % longer baseline: its stereo points would be 1 % off.
    mine = RigFingerprint.of_rig(rig)
    longer = RigFingerprint(mine.K_rectified, mine.baseline_m * 1.01, mine.T_body_cam0)
    with pytest.raises(RigMismatchError, match="baseline"):
        load_map(path, rig=longer, home=HOME)
    moved = mine.T_body_cam0.copy()
    moved[0, 3] += 0.01
    with pytest.raises(RigMismatchError, match="pose in the body"):
        load_map(path, rig=RigFingerprint(mine.K_rectified, mine.baseline_m, moved), home=HOME)
    assert len(load_map(path, rig=mine, home=HOME)) == 10


def test_another_area_is_refused_and_a_map_without_one_is_not_checked(euroc, saved, tmp_path):
    path, rig = saved
    east_600_m = LocalTangentPlane(*HOME.to_wgs84(np.array([600.0, 0.0, 0.0])))
    with pytest.raises(AreaMismatchError, match="600 m from the map's"):
        load_map(path, rig=rig, home=east_600_m)
    east_100_m = LocalTangentPlane(*HOME.to_wgs84(np.array([100.0, 0.0, 0.0])))
    assert len(load_map(path, rig=rig, home=east_100_m)) == 10  # the same area, another take-off spot
    assert len(load_map(path, rig=rig, home=None)) == 10  # a flight without GPS cannot check
    unplaced = save_map(tmp_path / "unplaced.map", euroc[0], home=None)
    assert len(load_map(unplaced, rig=rig, home=east_600_m)) == 10


def test_another_vocabulary_is_refused(saved):
    path, rig = saved
    rng = np.random.default_rng(1)
    other = train_vocabulary([rng.integers(0, 256, (200, 32), dtype=np.uint8)], branching=4, depth=2)
    with pytest.raises(VocabularyMismatchError):
        load_map(path, rig=rig, home=HOME, vocabulary=other)


def test_the_flight_goes_on_without_a_refused_map(saved, tmp_path, caplog):
    path, rig = saved
    path.write_bytes(b"PK\x03\x04 not really a zip")
    with caplog.at_level(logging.WARNING, logger="mapping.map_file"):
        keyframe_map, reason = load_map_or_none(path, rig=rig, home=HOME)
    assert keyframe_map is None and reason.startswith("CorruptMapError")
    assert "going on without it" in caplog.text
    keyframe_map, reason = load_map_or_none(tmp_path / "missing.map", rig=rig, home=HOME)
    assert keyframe_map is None and "no such map file" in reason
    with pytest.raises(MapFileError):
        load_map(tmp_path / "missing.map", rig=rig, home=HOME)
