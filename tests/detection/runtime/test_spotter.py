from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from detection.runtime.novelty import NoveltyChecker
from detection.runtime.postprocess import Detections
from detection.runtime.sighting import SightingMetadata
from detection.runtime.spotter import Spotter, SpotterConfig
from mapping.frames import LocalTangentPlane
from mapping.messages import NavState, StereoFrame
from sim.camera import StereoCameraConfig, rig_from_config

HOME = LocalTangentPlane(46.5, 7.9, 1200.0)
RIG = rig_from_config(StereoCameraConfig(width_px=320, height_px=240))


class StubDetector:
    """Finds pure red (novel: pure blue) squares; embedding says which."""

    version = "stub-v1"

    def detect_one(self, image):
        boxes, embs = [], []
        for colour, emb in (((255, 0, 0), [1.0, 0.0, 0.0]), ((0, 0, 255), [0.0, 0.0, 1.0])):
            mask = np.all(image == colour, axis=2)
            if mask.sum() > 4:
                rows, cols = np.nonzero(mask)
                boxes.append([cols.min(), rows.min(), cols.max() + 1, rows.max() + 1])
                embs.append(emb)
        n = len(boxes)
        return Detections(
            np.asarray(boxes, np.float32).reshape(n, 4),
            np.full(n, 0.9, np.float32),
            np.asarray(embs, np.float32).reshape(n, 3),
            np.zeros((n, 2), np.float32),
        )


def frame(t: int, squares: list[tuple[tuple[int, int, int], int, int]], depth_m: float = 10.0) -> StereoFrame:
    rng = np.random.default_rng(t)
    image = rng.integers(40, 200, (240, 320, 3), dtype=np.uint8)
    depth = np.full((240, 320), 50.0, np.float32)
    for colour, u, v in squares:
        image[v - 8 : v + 8, u - 8 : u + 8] = colour
        depth[v - 8 : v + 8, u - 8 : u + 8] = depth_m
    return StereoFrame(t * 100_000_000, image, image.copy(), depth_left_m=depth)


def nav(t: int, x_m: float = 0.0) -> NavState:
    T = np.eye(4)
    T[:3, 3] = [x_m, 0.0, 2.0]
    return NavState(t * 100_000_000, T, np.zeros(3))


def expected_world(u: float, v: float, z: float, T_world_body: np.ndarray) -> np.ndarray:
    cam = RIG.cam0
    p_cam = z * np.array([(u - cam.cx_px) / cam.fx_px, (v - cam.cy_px) / cam.fy_px, 1.0])
    T = T_world_body @ cam.T_body_cam
    return T[:3, :3] @ p_cam + T[:3, 3]


def make_spotter(**config) -> Spotter:
    checker = NoveltyChecker(["sim:duck", "sim:cat"], np.array([[1.0, 0, 0], [0, 1.0, 0]]), {"distance": 0.3})
    return Spotter(
        StubDetector(),
        checker,
        RIG,
        HOME,
        SpotterConfig(use_ground_truth_depth=True, max_missed_frames=3, burst_size=4, **config),
    )


def test_one_sighting_per_animal_georeferenced():
    spotter = make_spotter()
    sightings = []
    # A known animal (red) for 10 frames while the drone moves 0.1 m per frame (the pixel stays put here,
    # so it is a different ENU point each frame unless compensated: the square moves to keep the point fixed).
    target = expected_world(160.0, 120.0, 10.0, nav(0).T_world_body)
    for t in range(10):
        n = nav(t, 0.0)
        sightings += spotter.process(
            frame(
                t, [((255, 0, 0), 160, 120), ((0, 0, 255), 60, 200)] if t < 6 else [((255, 0, 0), 160, 120)]
            ),
            n,
        )
    for t in range(10, 16):
        sightings += spotter.process(frame(t, []), nav(t))
    assert len(sightings) == 2 and spotter.stats.sightings == 2
    by_novel = {s.novel: s for s in sightings}
    known, novel = by_novel[False], by_novel[True]
    assert known.metadata.species_id == "sim:duck" and known.metadata.scores["species_probability"] > 0.9
    assert known.metadata.scores["frames"] == 10
    lat, lon, alt = HOME.to_wgs84(target)
    position = HOME.to_enu(known.metadata.lat_deg, known.metadata.lon_deg, known.metadata.alt_m)
    assert np.linalg.norm(position - target) < 0.05
    assert 0.0 < known.metadata.uncertainty_m < 1.0
    assert 1 <= len(known.burst_jpeg) <= 4 and known.metadata.model_version == "stub-v1"
    SightingMetadata.from_json_bytes(known.metadata.to_json_bytes())  # valid for the link
    assert novel.novel and novel.metadata.scores["novelty_distance"] > 0.3


def test_bad_frames_are_skipped_and_counted():
    spotter = make_spotter()
    good = frame(0, [((255, 0, 0), 100, 100)])
    corrupt = SimpleNamespace(t_ns=1, image_left=np.zeros((240, 320), np.float32), image_right=None)
    truncated = SimpleNamespace(t_ns=2, image_left=np.zeros((240,), np.uint8), image_right=None)
    flat = StereoFrame(3, np.zeros((240, 320, 3), np.uint8), np.zeros((240, 320, 3), np.uint8))
    bad_pose = nav(0)
    bad_pose.T_world_body[0, 3] = math.nan
    for f, n in (
        (good, nav(0)),
        (corrupt, nav(1)),
        (truncated, nav(2)),
        (flat, nav(3)),
        (good, bad_pose),
        (None, nav(4)),
    ):
        assert spotter.process(f, n) == []
    assert spotter.stats.frames == 6
    assert spotter.stats.skipped_corrupt == 4 and spotter.stats.skipped_empty == 1
    # A track with too few hits gives no sighting.
    assert spotter.flush() == []


@pytest.mark.sim
def test_stereo_georeference_within_a_metre_at_10m():
    from detection.training.dataset import world_config_for_split
    from sim.camera import StereoCamera, boxes_from_segmentation
    from sim.world import World

    config = StereoCameraConfig()
    errors = []
    with World.build(world_config_for_split("test", 8), 10_050) as world:
        camera = StereoCamera(config, world)
        spotter = Spotter(StubDetector(), NoveltyChecker([], np.zeros((0, 3))), camera.rig, HOME)
        for obj in [o for o in world.objects if o.kind == "specimen"][:4]:
            centre = obj.position_world_m + [0, 0, obj.height_m / 2]
            for az in (0.3, 2.0):
                eye = centre + 10.0 * np.array([math.cos(az), math.sin(az), 0.0])
                eye[2] = max(eye[2], world.terrain_height_m(eye[0], eye[1]) + 1.0)
                yaw = math.atan2(centre[1] - eye[1], centre[0] - eye[0])
                pitch = -math.radians(config.pitch_down_deg)
                R = np.array(
                    [[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]]
                ) @ np.array(
                    [[math.cos(pitch), 0, math.sin(pitch)], [0, 1, 0], [-math.sin(pitch), 0, math.cos(pitch)]]
                )
                T = np.eye(4)
                T[:3, :3], T[:3, 3] = R, eye - R @ camera.rig.cam0.T_body_cam[:3, 3]
                pair = camera.render(T)
                boxes = [
                    b for b in boxes_from_segmentation(pair.segmentation_left, world) if b[0] == obj.object_id
                ]
                if not boxes or boxes[0][6] < 200:
                    continue  # hidden behind something
                _, _, x0, y0, x1, y1, _ = boxes[0]
                fix = spotter.georeference(
                    pair, NavState(0, T, np.zeros(3)), np.array([x0, y0, x1 + 1, y1 + 1], float)
                )
                assert fix.position_world_m is not None
                errors.append(np.linalg.norm((fix.position_world_m - centre)[:2]))
                assert 0.05 < fix.sigma_m < 3.0
        camera.close()
    print(f"georeference errors at 10 m (m): {np.round(errors, 2).tolist()}")
    assert len(errors) >= 4
    assert np.median(errors) <= 1.0, errors
