from __future__ import annotations

import numpy as np
import pytest
import torch

from detection.runtime.checkpoints import (
    CheckpointError,
    default_weights_path,
    load_checkpoint,
    save_checkpoint,
)
from detection.runtime.detector import SpeciesDetector
from detection.runtime.network import Detector, DetectorConfig, count_parameters
from detection.runtime.postprocess import box_iou, nms
from detection.runtime.preprocess import letterbox

TINY = DetectorConfig(
    widths=(4, 8, 8, 8, 8),
    depths=(0, 0, 0, 0),
    neck_channels=8,
    embedding_dim=4,
    class_names=("a", "b"),
    input_px=64,
)


def test_default_model_is_small():
    n = count_parameters(Detector(DetectorConfig(class_names=tuple("abcdef"))))
    assert 100_000 < n <= 2_000_000


def test_outputs_shapes_and_unit_embeddings():
    model = Detector(TINY).eval()
    out = model(torch.rand(2, 3, 64, 64))
    points = 8 * 8 + 4 * 4 + 2 * 2
    assert out["obj"].shape == (2, points) and out["box"].shape == (2, points, 4)
    assert out["logits"].shape == (2, points, 2)
    torch.testing.assert_close(out["emb"].norm(dim=-1), torch.ones(2, points))


def test_letterbox_round_trip():
    image = np.zeros((240, 320, 3), np.uint8)
    boxed, lb = letterbox(image, 160)
    assert boxed.shape == (160, 160, 3) and lb.scale == 0.5 and lb.pad_y == 20
    boxes = np.array([[10.0, 20.0, 100.0, 200.0]])
    np.testing.assert_allclose(lb.to_image(lb.to_input(boxes)), boxes, atol=1e-4)


def test_nms_suppresses_overlaps():
    boxes = np.array([[0, 0, 10, 10], [1, 1, 11, 11], [50, 50, 60, 60]], np.float32)
    keep = nms(boxes, np.array([0.9, 0.8, 0.7]), 0.1, 0.5)
    assert sorted(keep.tolist()) == [0, 2]


def test_bad_images_raise_clear_errors():
    detector = SpeciesDetector(Detector(TINY))
    for bad in (
        np.zeros((10, 10, 3), np.float32),
        np.zeros((5,), np.uint8),
        np.zeros((4, 4, 3), np.uint8),
        None,
    ):
        with pytest.raises(ValueError):
            detector.detect_one(bad)


def test_checkpoint_round_trip_and_bad_checkpoints(tmp_path):
    model = Detector(TINY)
    path = tmp_path / "m.pt"
    save_checkpoint(path, model)
    loaded, _ = load_checkpoint(path)
    for a, b in zip(model.state_dict().values(), loaded.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError):
        load_checkpoint(garbage)
    other = tmp_path / "other.pt"
    torch.save({"format": "sylvan-detector", "model_version": 999, "config": {}, "state_dict": {}}, other)
    with pytest.raises(CheckpointError, match="version 999"):
        load_checkpoint(other)
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(3)}, foreign)
    with pytest.raises(CheckpointError, match="not a Sylvan"):
        load_checkpoint(foreign)
    with pytest.raises(FileNotFoundError):
        load_checkpoint(tmp_path / "missing.pt")


def test_shipped_checkpoint_is_small_and_detects(shipped_detector):
    assert default_weights_path().stat().st_size <= 10 * 1024 * 1024
    assert count_parameters(shipped_detector.model) <= 2_000_000
    from detection.training.dataset import RenderConfig, ViewRenderer, world_config_for_split
    from sim.world import World

    hits = total = 0
    with World.build(world_config_for_split("test", 10), 10_021) as world:
        renderer = ViewRenderer(world, RenderConfig())
        rng = np.random.default_rng(1)
        for obj in [o for o in world.objects if o.kind == "specimen"][:6]:
            view = renderer.render(renderer.sample_pose(rng, obj, 8.0), rng)
            dets = shipped_detector.detect_one(view.image_rgb)
            for box, vis in zip(view.boxes_xyxy, view.visibility, strict=True):
                if vis > 0.7:
                    total += 1
                    hits += int(len(dets) > 0 and box_iou(box, dets.boxes_xyxy).max() >= 0.5)
    assert total >= 4 and hits / total >= 0.8
