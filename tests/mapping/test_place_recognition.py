"""Place recognition and loop verification on real frames: KITTI seq1 places, EuRoC MH_01 revisits."""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import pytest

from mapping.frames import invert_transform, so3_log
from mapping.loop_verification import VerificationConfig, verify_loop
from mapping.place_features import PlaceFeatures
from mapping.place_recognition import KeyframeIndex, bag_of_words
from mapping.vocabulary import Vocabulary, train_vocabulary
from tests.mapping._place_data import euroc_sequence, jittered, kitti_sequence


@pytest.fixture(scope="module")
def vocabulary() -> Vocabulary:
    return Vocabulary.load()


@pytest.fixture(scope="module")
def kitti(shared_data):
    return kitti_sequence(shared_data, step=2)


@pytest.fixture(scope="module")
def euroc(shared_data):
    return euroc_sequence(shared_data, step=3)


def _pose_error(T_estimate: np.ndarray, T_truth: np.ndarray) -> tuple[float, float]:
    """(translation error m, rotation error deg) of an estimated relative pose."""
    E = invert_transform(T_truth) @ T_estimate
    return float(np.linalg.norm(E[:3, 3])), float(np.degrees(np.linalg.norm(so3_log(E[:3, :3]))))


def _relative_truth(sequence, candidate: int, query: int) -> np.ndarray:
    return invert_transform(sequence.T_world_cam[candidate]) @ sequence.T_world_cam[query]


# ------------------------------------------------------------------------------------------------ vocabulary
def test_shipped_vocabulary_has_its_shape_and_weights(vocabulary):
    assert vocabulary.branching == 10 and vocabulary.depth == 4
    assert 9000 <= vocabulary.num_words <= 10_000
    assert (vocabulary.idf[vocabulary.valid[-1]] >= 0.0).all()
    assert (vocabulary.idf[~vocabulary.valid[-1]] == 0.0).all()


def test_trained_vocabulary_groups_noisy_copies_and_round_trips(tmp_path):
    rng = np.random.default_rng(3)
    prototypes = rng.integers(0, 256, (30, 32), dtype=np.uint8)
    images = [jittered(np.repeat(prototypes, 20, axis=0), rng, 0.02) for _ in range(4)]
    trained = train_vocabulary(images, branching=6, depth=2, seed=1)
    words = trained.words(np.concatenate(images)).reshape(4, 30, 20)
    # Copies of one prototype (a few flipped bits) fall in one word, different prototypes mostly do not.
    majority = [np.bincount(words[:, p].ravel()).max() / 80 for p in range(30)]
    assert np.median(majority) >= 0.9
    assert len({np.bincount(words[:, p].ravel()).argmax() for p in range(30)}) >= 20
    trained.save(tmp_path / "v.npz")
    loaded = Vocabulary.load(tmp_path / "v.npz")
    np.testing.assert_array_equal(loaded.words(images[0]), trained.words(images[0]))
    np.testing.assert_allclose(loaded.idf, trained.idf, rtol=1e-6)


def test_bag_of_words_is_l1_normalised_and_empty_without_descriptors(vocabulary):
    rng = np.random.default_rng(0)
    bow = bag_of_words(vocabulary, rng.integers(0, 256, (300, 32), dtype=np.uint8))
    assert bow.weights.sum() == pytest.approx(1.0)
    assert len(bag_of_words(vocabulary, np.zeros((0, 32), np.uint8)).words) == 0
    with pytest.raises(ValueError, match="uint8"):
        bag_of_words(vocabulary, np.zeros((5, 32), np.float32))


# ------------------------------------------------------------------------------------------------ index
def test_index_excludes_recent_keyframes_and_refuses_repeated_ids(vocabulary):
    rng = np.random.default_rng(1)
    images = [rng.integers(0, 256, (400, 32), dtype=np.uint8) for _ in range(5)]
    index = KeyframeIndex(vocabulary)
    for keyframe_id, descriptors in enumerate(images):
        index.add(100 + keyframe_id, descriptors)
    assert index.query(images[4], top_k=1)[0].keyframe_id == 104
    assert index.query(images[4], top_k=1)[0].score == pytest.approx(1.0)
    assert 104 not in [c.keyframe_id for c in index.query(images[4], exclude_recent=1, top_k=5)]
    assert index.query(images[4], exclude_recent=5) == []
    assert index.query(np.zeros((0, 32), np.uint8)) == []
    assert index.score(images[2], 102) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="already"):
        index.add(102, images[0])


def test_index_scores_equal_a_dense_scan_across_folds(vocabulary):
    rng = np.random.default_rng(6)
    prototypes = [rng.integers(0, 256, (300, 32), dtype=np.uint8) for _ in range(7)]
    index = KeyframeIndex(vocabulary)
    dense = np.zeros((150, len(vocabulary.idf)))
    for keyframe_id in range(150):  # the index folds its recent lists at 64 and 128 keyframes
        bow = index.add(keyframe_id, jittered(prototypes[keyframe_id % 7], rng, 0.02))
        dense[keyframe_id, bow.words] = bow.weights
    query = jittered(prototypes[3], rng, 0.02)
    q = np.zeros(len(vocabulary.idf))
    bow = bag_of_words(vocabulary, query)
    q[bow.words] = bow.weights
    expected = np.minimum(dense, q).sum(axis=1)
    candidates = index.query(query, exclude_recent=10, top_k=20)
    order = np.argsort(-expected[:140], kind="stable")[:20]
    assert [c.keyframe_id for c in candidates] == order.tolist()
    np.testing.assert_allclose([c.score for c in candidates], expected[order], rtol=1e-9)
    assert all(c.keyframe_id % 7 == 3 for c in candidates[:10])


@pytest.mark.data
def test_query_with_2000_keyframes_is_fast(vocabulary, kitti):
    rng = np.random.default_rng(2)
    index = KeyframeIndex(vocabulary)
    # 200 jittered copies of the real frames, each indexed 10 times: 2,000 keyframes, 200 vectors computed.
    bags = [
        bag_of_words(vocabulary, jittered(kitti.features[i % len(kitti.features)].descriptors, rng))
        for i in range(200)
    ]
    for keyframe_id in range(2000):
        index.add_bag(keyframe_id, bags[keyframe_id % 200])
    query = jittered(kitti.features[5].descriptors, rng)
    times_s = []
    for _ in range(15):
        start = time.perf_counter()
        candidates = index.query(query, top_k=10)
        times_s.append(time.perf_counter() - start)
    assert {c.keyframe_id % 200 % len(kitti.features) for c in candidates[:3]} == {5}
    # The bench measures the 20 ms target; this loose bound holds on a loaded shared machine.
    assert np.median(times_s) < 0.1


# ------------------------------------------------------------------------------------------------ real places
@pytest.mark.data
def test_kitti_places_are_recognised_and_verified_with_full_precision(vocabulary, kitti):
    """Keyframes every 4.8 m; each query halfway must find one of its two neighbours (2.4 m away, the next
    ones are 7.2 m away) and verify it, or refuse."""
    index = KeyframeIndex(vocabulary)
    keyframes = range(0, len(kitti.features), 2)
    for k in keyframes:
        index.add(k, kitti.features[k].descriptors)
    queries = range(1, len(kitti.features), 2)
    correct = accepted = 0
    for q in queries:
        best = index.query(kitti.features[q].descriptors, top_k=1)[0]
        result = verify_loop(kitti.features[q], kitti.features[best.keyframe_id], kitti.K)
        distance_m = np.linalg.norm(_relative_truth(kitti, best.keyframe_id, q)[:3, 3])
        accepted += result.accepted
        correct += result.accepted and distance_m < 3.0
    precision, recall = correct / max(accepted, 1), correct / len(queries)
    assert precision == 1.0
    assert recall >= 0.8


@pytest.mark.data
def test_verified_pose_agrees_with_ground_truth_on_euroc_revisits(euroc):
    """MH_01's swing brings the camera back to views seen 0.15-0.45 s before: the pose must match."""
    errors, accepted, tried = [], 0, 0
    for gap in (1, 2):
        for candidate in range(0, len(euroc.features) - gap, 2):
            query = candidate + gap
            result = verify_loop(euroc.features[query], euroc.features[candidate], euroc.K)
            tried += 1
            if result.accepted:
                accepted += 1
                errors.append(_pose_error(result.T_candidate_query, _relative_truth(euroc, candidate, query)))
                assert np.all(np.linalg.eigvalsh(result.covariance) > 0.0)
    errors = np.array(errors)
    assert accepted >= 0.8 * tried
    assert errors[:, 0].max() < 0.03 and errors[:, 1].max() < 0.5
    assert np.median(errors[:, 0]) < 0.005


@pytest.mark.data
def test_verified_pose_agrees_with_ground_truth_on_kitti_neighbours(kitti):
    errors = []
    for candidate in range(len(kitti.features) - 1):
        result = verify_loop(kitti.features[candidate + 1], kitti.features[candidate], kitti.K)
        assert result.accepted, result.reason
        errors.append(_pose_error(result.T_candidate_query, _relative_truth(kitti, candidate, candidate + 1)))
        # The covariance is in the query camera's tangent space; its translation sigma is centimetres.
        assert 1e-4 < np.sqrt(np.diag(result.covariance)[3:]).max() < 0.2
    errors = np.array(errors)
    # 2.4 m apart with most points 10-50 m away: stereo depth noise dominates (1.2 m apart in the bench).
    assert np.median(errors[:, 0]) < 0.06 and errors[:, 0].max() < 0.15
    assert errors[:, 1].max() < 0.5


@pytest.mark.data
def test_wrong_places_are_refused(kitti, euroc):
    for q in range(0, len(kitti.features), 5):
        for c in range(0, len(euroc.features), 10):
            assert not verify_loop(kitti.features[q], euroc.features[c], kitti.K).accepted
            assert not verify_loop(euroc.features[c], kitti.features[q], euroc.K).accepted
    # Along the road: 24 m and more apart is another place.
    for q in range(10, len(kitti.features)):
        result = verify_loop(kitti.features[q], kitti.features[q - 10], kitti.K)
        assert not result.accepted and result.reason


# ------------------------------------------------------------------------------------------------ bad input
def _features(n: int, rng: np.random.Generator) -> PlaceFeatures:
    points = np.column_stack([rng.uniform(-2, 2, (n, 2)), rng.uniform(2, 10, n)])
    pixels = rng.uniform(0, 500, (n, 2))
    descriptors = rng.integers(0, 256, (n, 32), dtype=np.uint8)
    return PlaceFeatures(pixels, descriptors, np.zeros(n, dtype=int), points, 400.0 * 0.1 / points[:, 2])


def _cut(f: PlaceFeatures, n: int) -> PlaceFeatures:
    return PlaceFeatures(
        f.keypoints_px[:n], f.descriptors[:n], f.octaves[:n], f.points_cam_m[:n], f.disparity_px[:n]
    )


@pytest.mark.parametrize(
    "spoil, reason",
    [
        (lambda f: _cut(f, 0), "0 features"),
        (lambda f: _cut(f, 10), "10 features"),
        (lambda f: replace(f, descriptors=f.descriptors.astype(float)), "uint8"),
        (lambda f: replace(f, keypoints_px=f.keypoints_px[:-1]), "length"),
        (lambda f: replace(f, octaves=f.octaves[:-1]), "length"),
        (lambda f: replace(f, keypoints_px=np.full_like(f.keypoints_px, np.nan)), "finite"),
    ],
)
def test_bad_query_is_refused_with_a_reason(spoil, reason):
    rng = np.random.default_rng(4)
    candidate = _features(200, rng)
    result = verify_loop(spoil(_features(200, rng)), candidate, np.diag([400.0, 400.0, 1.0]))
    assert not result.accepted and reason in result.reason


def test_candidate_without_depth_or_bad_camera_is_refused():
    rng = np.random.default_rng(5)
    query, candidate = _features(200, rng), _features(200, rng)
    no_depth = replace(candidate, points_cam_m=np.full((200, 3), np.nan))
    K = np.diag([400.0, 400.0, 1.0])
    assert "stereo depth" in verify_loop(query, no_depth, K).reason
    no_disparity = replace(candidate, disparity_px=np.full(200, np.nan))
    assert "stereo depth" in verify_loop(query, no_disparity, K).reason
    assert "length" in verify_loop(query, replace(candidate, disparity_px=np.ones(3)), K).reason
    assert "camera matrix" in verify_loop(query, candidate, np.full((3, 3), np.nan)).reason
    # Unrelated random features: matched by chance at most, never a pose.
    assert not verify_loop(query, candidate, K, VerificationConfig()).accepted
