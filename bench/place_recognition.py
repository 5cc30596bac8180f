"""Place recognition and loop verification on real frames: vocabulary, query time, precision, recall, pose.

Prints the shipped vocabulary's size; the index query time (bag of words of a ~1,000-descriptor image + the
inverted-index lookup, one thread) at 500, 1,000 and 2,000 keyframes made of the real frames' descriptors
with 5 % of their bits flipped; then, on real frames no vocabulary image came from:

- KITTI seq1: keyframes every 4th frame (4.8 m apart), the frames between them queried (a keyframe within
  3 m is near);
- KITTI seq1 along the road: each frame queried against the frames 24 m and more behind it, as a SLAM
  system would with ``exclude_recent`` (every acceptance is false: a self-similar road, as a forest is);
- EuRoC MH_01 clip: keyframes from its first half, queries from its second half (the swing revisits views);
  a keyframe within 0.3 m and 20 deg of the query's camera is near;
- wrong places: KITTI queries against the EuRoC keyframes and the reverse (every acceptance is false).

The best ``--verify-top`` candidates (1 by default) through :func:`verify_loop`, best first. An accepted
loop is right when its relative pose is within 0.3 m and 2 deg of the ground truth; precision = right /
accepted, recall = right / queries with a near keyframe.
"""

from __future__ import annotations

import argparse
import re
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mapping.frames import invert_transform, so3_log  # noqa: E402
from mapping.loop_verification import verify_loop  # noqa: E402
from mapping.paths import shared_data_dir  # noqa: E402
from mapping.place_recognition import KeyframeIndex  # noqa: E402
from mapping.vocabulary import DEFAULT_VOCABULARY_PATH, Vocabulary  # noqa: E402
from tests.mapping._place_data import PlaceSequence, euroc_sequence, jittered, kitti_sequence  # noqa: E402


def query_times_ms(
    vocabulary: Vocabulary, sources: list[np.ndarray], sizes: list[int], queries: int, seed: int
):
    """{size: (p50, p90) ms} of full queries against indexes of jittered real descriptors."""
    rng = np.random.default_rng(seed)
    index = KeyframeIndex(vocabulary)
    results = {}
    for size in sizes:
        while len(index) < size:
            index.add(len(index), jittered(sources[len(index) % len(sources)], rng))
        times_ms = []
        for q in range(queries):
            descriptors = jittered(sources[q % len(sources)], rng)
            start = time.perf_counter()
            index.query(descriptors, exclude_recent=20, top_k=5)
            times_ms.append((time.perf_counter() - start) * 1e3)
        results[size] = (np.percentile(times_ms, 50), np.percentile(times_ms, 90))
    return results


def _relative(sequence: PlaceSequence, candidate: int, query: int) -> np.ndarray:
    return invert_transform(sequence.T_world_cam[candidate]) @ sequence.T_world_cam[query]


def _angle_deg(T: np.ndarray) -> float:
    return float(np.degrees(np.linalg.norm(so3_log(T[:3, :3]))))


def evaluate(
    name: str,
    keyframes: PlaceSequence,
    keyframe_ids: list[int],
    queries: PlaceSequence,
    query_ids: list[int],
    is_near,
    verify_top: int,
) -> None:
    """Top candidates verified in score order (the first accepted is the loop) for each query; prints
    precision, recall, counts and pose errors.

    ``is_near(k, q)`` says keyframe k shows query q's place (None for another dataset: no ground truth, every
    acceptance is false). An accepted loop is right when its pose is within 0.3 m and 2 deg of the truth.
    """
    index = KeyframeIndex()
    for k in keyframe_ids:
        index.add(k, keyframes.features[k].descriptors)
    accepted, answerable, bow_near, errors, reasons = 0, 0, 0, [], {}
    for q in query_ids:
        answerable += is_near is not None and any(is_near(k, q) for k in keyframe_ids)
        candidates = index.query(queries.features[q].descriptors, top_k=verify_top)
        if not candidates:
            continue
        bow_near += is_near is not None and is_near(candidates[0].keyframe_id, q)
        for candidate in candidates:
            k = candidate.keyframe_id
            result = verify_loop(queries.features[q], keyframes.features[k], queries.K)
            if result.accepted:
                break
        if not result.accepted:
            reason = re.sub(r"[\d.]+", "N", result.reason.split(" (")[0])
            reasons[reason] = reasons.get(reason, 0) + 1
            continue
        accepted += 1
        if is_near is None:
            errors.append((np.inf, np.inf))
            continue
        truth = invert_transform(keyframes.T_world_cam[k]) @ queries.T_world_cam[q]
        E = invert_transform(truth) @ result.T_candidate_query
        errors.append((np.linalg.norm(E[:3, 3]), _angle_deg(E)))
    e = np.array(errors).reshape(-1, 2)
    right = int(((e[:, 0] < 0.3) & (e[:, 1] < 2.0)).sum())
    print(f"{name}: {len(query_ids)} queries against {len(keyframe_ids)} keyframes ({answerable} answerable)")
    print(f"  bag-of-words top-1 near the query: {bow_near}/{answerable}")
    print(f"  verification: {accepted} accepted, {len(query_ids) - accepted} refused {reasons}")
    precision = right / accepted if accepted else float("nan")
    recall = right / answerable if answerable else float("nan")
    print(f"  false loops accepted: {accepted - right}; precision {precision:.3f}, recall {recall:.3f}")
    if right:
        e = e[np.isfinite(e[:, 0])]
        print(
            f"  pose error of accepted loops: translation median {np.median(e[:, 0]) * 100:.1f} cm, "
            f"p90 {np.percentile(e[:, 0], 90) * 100:.1f} cm, max {e[:, 0].max() * 100:.1f} cm; "
            f"rotation median {np.median(e[:, 1]):.2f} deg, max {e[:, 1].max():.2f} deg"
        )


def far_behind(sequence: PlaceSequence, gap: int, verify_top: int) -> None:
    """Each frame against an index of the frames at least ``gap`` behind it; prints the false acceptances."""
    index = KeyframeIndex()
    accepted, queries = 0, 0
    for q in range(gap, len(sequence.features)):
        index.add(q - gap, sequence.features[q - gap].descriptors)
        queries += 1
        accepted += any(
            verify_loop(sequence.features[q], sequence.features[c.keyframe_id], sequence.K).accepted
            for c in index.query(sequence.features[q].descriptors, top_k=verify_top)
        )
    print(
        f"KITTI seq1 along the road ({gap} frames behind and more): {accepted} of {queries} accepted (false)"
    )


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--queries", type=int, default=200, help="timed queries per index size")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--verify-top", type=int, default=1, help="candidates verified per query, best first")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    vocabulary = Vocabulary.load()
    print(
        f"vocabulary: {vocabulary.num_words} words (branching {vocabulary.branching}, "
        f"depth {vocabulary.depth}), {DEFAULT_VOCABULARY_PATH.stat().st_size / 1024:.0f} kB"
    )
    data = shared_data_dir()
    kitti = kitti_sequence(data)
    euroc = euroc_sequence(data)
    sources = [f.descriptors for f in kitti.features + euroc.features]
    print(f"descriptors per image: median {np.median([len(s) for s in sources]):.0f}")
    for size, (p50, p90) in query_times_ms(
        vocabulary, sources, [500, 1000, 2000], args.queries, args.seed
    ).items():
        print(f"query with {size:5d} keyframes: p50 {p50:.2f} ms, p90 {p90:.2f} ms")

    n_kitti, n_euroc = len(kitti.features), len(euroc.features)
    evaluate(
        "KITTI seq1",
        kitti,
        list(range(0, n_kitti, 4)),
        kitti,
        [q for q in range(n_kitti) if q % 4],
        lambda k, q: np.linalg.norm(_relative(kitti, k, q)[:3, 3]) < 3.0,
        args.verify_top,
    )

    def near(k: int, q: int) -> bool:
        T = _relative(euroc, k, q)
        return bool(np.linalg.norm(T[:3, 3]) < 0.3 and _angle_deg(T) < 20.0)

    evaluate(
        "EuRoC MH_01 revisits",
        euroc,
        list(range(0, n_euroc // 2, 3)),
        euroc,
        list(range(n_euroc // 2, n_euroc)),
        near,
        args.verify_top,
    )
    far_behind(kitti, 20, args.verify_top)
    evaluate("wrong places (KITTI queries, EuRoC keyframes)", euroc, list(range(0, n_euroc, 3)), kitti,
             list(range(n_kitti)), None, args.verify_top)  # fmt: skip
    evaluate("wrong places (EuRoC queries, KITTI keyframes)", kitti, list(range(n_kitti)), euroc,
             list(range(0, n_euroc, 2)), None, args.verify_top)  # fmt: skip


if __name__ == "__main__":
    main()
