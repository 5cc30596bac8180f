from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from detection.runtime.catalogue_updates import OnboardCatalogue
from detection.runtime.novelty import NoveltyChecker
from detection.runtime.photos import crop_photo
from detection.runtime.postprocess import Detections
from detection.runtime.sighting import (
    Sighting,
    SightingMetadata,
    SightingUpdate,
    apply_update,
    parse_record,
)
from detection.runtime.spotter import Spotter, SpotterConfig
from mapping.frames import LocalTangentPlane
from mapping.messages import NavState, NavStatus, StereoFrame
from mission.link.catalogue_sync import CatalogueChange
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


def frame(t: int, squares: list[tuple[tuple[int, int, int], float, float]]) -> StereoFrame:
    """Noise with flat-colour 16 px squares at (u, v); right image = left (no disparity: rays alone)."""
    rng = np.random.default_rng(t)
    image = rng.integers(40, 200, (240, 320, 3), dtype=np.uint8)
    for colour, u, v in squares:
        u0, v0 = int(round(u)) - 8, int(round(v)) - 8
        image[max(0, v0) : max(0, v0 + 16), max(0, u0) : max(0, u0 + 16)] = colour
    return StereoFrame(t * 100_000_000, image, image.copy())


def nav(t: int, x_m: float = 0.0, status: NavStatus = NavStatus.OK, y_m: float = 0.0) -> NavState:
    T = np.eye(4)
    T[:3, 3] = [x_m, y_m, 2.0]
    return NavState(t * 100_000_000, T, np.zeros(3), covariance=np.eye(9) * 0.01**2, status=status)


def pixel_of(point_world_m: np.ndarray, state: NavState) -> tuple[float, float]:
    cam = RIG.cam0
    T_cam_world = np.linalg.inv(state.T_world_body @ cam.T_body_cam)
    p = T_cam_world[:3, :3] @ point_world_m + T_cam_world[:3, 3]
    return cam.fx_px * p[0] / p[2] + cam.cx_px, cam.fy_px * p[1] / p[2] + cam.cy_px


def make_spotter(**config) -> Spotter:
    checker = NoveltyChecker(["sim:duck", "sim:cat"], np.array([[1.0, 0, 0], [0, 1.0, 0]]), {"distance": 0.3})
    return Spotter(StubDetector(), checker, RIG, HOME, SpotterConfig(burst_size=4, **config))


DUCK = np.array([10.0, 1.0, 0.3])  # red: a catalogue species
NOVEL = np.array([9.0, -2.0, 0.3])  # blue: no catalogue species


def fly(spotter: Spotter, frames: range, visible, speed_mps: float = 1.0) -> list:
    """The drone faces east and flies north from y = -3 m at ``speed_mps`` (10 frames a second); at frame t
    it sees the specimens ``visible(t)`` names."""
    records = []
    for t in frames:
        state = nav(t, y_m=-3.0 + speed_mps * t * 0.1)
        squares = [((255, 0, 0), *pixel_of(DUCK, state))] if "duck" in visible(t) else []
        squares += [((0, 0, 255), *pixel_of(NOVEL, state))] if "novel" in visible(t) else []
        records += spotter.process(frame(t, squares), state)
    return records


def test_one_record_per_individual_then_updates_triangulated():
    spotter = make_spotter()
    records = fly(spotter, range(30), lambda t: {"duck", "novel"} if t < 20 else {"duck"})
    records += fly(spotter, range(30, 45), lambda t: set())
    records += spotter.flush()
    firsts = [r for r in records if isinstance(r, Sighting)]
    updates = [r for r in records if isinstance(r, SightingUpdate)]
    assert len(firsts) == 2 and spotter.stats.sightings == 2
    by_novel = {s.novel: s for s in firsts}
    duck, novel = by_novel[False], by_novel[True]
    assert duck.metadata.species_id == "sim:duck"
    assert novel.metadata.scores["novelty_distance"] > 0.3
    # The first record goes out at confirmation (once placed within 2 m), the updates refine it.
    assert 3 <= duck.metadata.observations < 30 and duck.metadata.first_seen_t_ns == 0
    assert duck.metadata.uncertainty_m <= 2.0
    duck_updates = [u for u in updates if u.sighting_id == duck.sighting_id]
    assert duck_updates and [u.revision for u in duck_updates] == list(range(1, len(duck_updates) + 1))
    final = duck.metadata
    for update in duck_updates:
        final = apply_update(final, update)
    position = HOME.to_enu(final.lat_deg, final.lon_deg, final.alt_m)
    assert np.linalg.norm((position - DUCK)[:2]) < 0.1
    assert np.linalg.norm((position - DUCK)[:2]) <= final.uncertainty_m < 1.5
    assert final.uncertainty_m < duck.metadata.uncertainty_m  # more views, a tighter radius
    assert final.observations == 30 and final.last_seen_t_ns == 29 * 100_000_000
    assert 1 <= len(duck.burst_jpeg) <= 4 and duck.metadata.model_version == "stub-v1"
    assert len(duck.metadata.embedding) == 3 and abs(np.linalg.norm(duck.metadata.embedding) - 1) < 1e-3
    SightingMetadata.from_json_bytes(duck.metadata.to_json_bytes())  # valid for the link
    assert all(parse_record(u.to_json_bytes()) == u.model_copy(update={"photo_jpeg": None}) for u in updates)


def test_seen_again_after_a_gap_is_the_same_individual():
    spotter = make_spotter()
    # In view, hidden for 12 frames (beyond max_missed_frames: the track leaves the view), in view again.
    records = fly(spotter, range(60), lambda t: {"duck"} if t < 30 or t >= 42 else set())
    records += spotter.flush()
    assert sum(isinstance(r, Sighting) for r in records) == 1
    assert {r.sighting_id for r in records} == {records[0].sighting_id}
    assert spotter.tracker.stats.reattached == 1


def test_a_detection_seen_twice_is_refused_and_a_lost_pose_gives_no_ray():
    spotter = make_spotter()
    records = fly(spotter, range(2), lambda t: {"novel"})
    records += fly(spotter, range(2, 15), lambda t: set())
    assert records == [] and spotter.tracker.stats.refused_unconfirmed == 1
    lost = make_spotter()
    for t in range(6):
        state = nav(t, 0.2 * t, NavStatus.LOST, y_m=-2.0)
        assert lost.process(frame(t, [((255, 0, 0), *pixel_of(DUCK, state))]), state) == []
    assert lost.stats.frames_pose_lost == 6 and lost.tracker.individuals[0].hits == 6
    assert lost.tracker.individuals[0].estimate is None  # no ray from a lost pose: not confirmed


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
    # A track with too few views gives no record.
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


def test_a_species_confirmed_at_the_station_relabels_a_reported_novel_individual():
    checker = NoveltyChecker(["sim:duck", "sim:cat"], np.array([[1.0, 0, 0], [0, 1.0, 0]]), {"distance": 0.3})
    catalogue = OnboardCatalogue(checker, "stub-v1")
    spotter = Spotter(StubDetector(), catalogue, RIG, HOME, SpotterConfig(burst_size=2))
    records = fly(spotter, range(30), lambda t: {"novel"})
    (first,) = [r for r in records if isinstance(r, Sighting)]
    assert first.novel
    # The station confirms the blue animal as a new species; the change reaches the drone mid-flight.
    catalogue.apply_catalogue_changes(
        [CatalogueChange(1, "new:bluebird", "Cyanornis novus", "", "stub-v1", np.array([0.0, 0.0, 1.0]))]
    )
    records = fly(spotter, range(30, 31), lambda t: set())
    (relabel,) = records
    assert isinstance(relabel, SightingUpdate) and relabel.sighting_id == first.sighting_id
    assert not relabel.novel and relabel.species_id == "new:bluebird" and spotter.stats.relabelled == 1
    # Seen again after the change: known from the start, no further relabelling.
    assert fly(spotter, range(31, 32), lambda t: set()) == []


def test_a_box_cut_by_the_image_edge_gives_a_looser_ray_and_a_worse_photo():
    spotter = make_spotter()
    state = nav(0)
    camera = spotter._camera(frame(0, []), state)
    image = frame(0, [((255, 0, 0), 160, 120), ((255, 0, 0), 3, 120)])
    whole, cut = np.array([152.0, 112.0, 168.0, 128.0]), np.array([0.0, 112.0, 11.0, 128.0])
    ray_whole = spotter._ray(image, camera, whole, with_depth=False)
    ray_cut = spotter._ray(image, camera, cut, with_depth=False)
    # Half a box of bearing noise at the edge (the specimen's centre may lie outside the image).
    assert ray_cut.sigma_angle_rad * camera.fx_px >= 0.5 * 16 - 1e-9
    assert ray_cut.sigma_angle_rad > 3 * ray_whole.sigma_angle_rad
    assert (
        crop_photo(image.image_left, cut, 0.9, 0).quality
        < 0.5 * crop_photo(image.image_left, whole, 0.9, 0).quality
    )


def test_each_photo_carries_the_detector_box_within_its_crop():
    image = frame(0, [((255, 0, 0), 160, 120), ((255, 0, 0), 3, 120)])
    whole, cut = np.array([152.0, 112.0, 168.0, 128.0]), np.array([0.0, 112.0, 11.0, 128.0])
    # A quarter box of margin on each side: the box is the middle two thirds of the crop.
    assert np.allclose(
        crop_photo(image.image_left, whole, 0.9, 0).box, [1 / 6, 1 / 6, 5 / 6, 5 / 6], atol=0.04
    )
    # Cut by the image edge: no margin on the left.
    x0, _, x1, _ = crop_photo(image.image_left, cut, 0.9, 0).box
    assert x0 == 0.0 and 0.75 < x1 < 0.85
