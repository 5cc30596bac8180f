from __future__ import annotations

import numpy as np
import pytest
import torch

from detection.runtime.checkpoints import CheckpointError
from detection.runtime.crops import (
    CropEmbedder,
    CropNet,
    CropNetConfig,
    crop_box,
    default_crop_weights_path,
    load_crop_checkpoint,
    save_crop_checkpoint,
)
from detection.runtime.detector import SpeciesDetector
from detection.runtime.inference import InferenceNet
from detection.runtime.network import Detector
from detection.runtime.postprocess import box_iou
from detection.runtime.preprocess import PAD_VALUE
from tests.detection.runtime.test_model import TINY as TINY_DETECTOR

TINY = CropNetConfig(crop_px=16, widths=(4, 4, 8, 8), embedding_dim=4, class_names=("a", "b"))


def test_crop_is_the_box_with_context_and_grey_outside():
    image = np.zeros((100, 120, 3), np.uint8)
    image[40:60, 50:70] = (200, 10, 10)  # a 20 px red square
    crop = crop_box(image, np.array([50.0, 40.0, 70.0, 60.0]), 30, 1.5)
    assert crop.shape == (30, 30, 3)
    # The box fills the middle two thirds: red inside, black (the image) in the margin.
    np.testing.assert_array_equal(crop[8:22, 8:22], np.broadcast_to([200, 10, 10], (14, 14, 3)))
    assert crop[1, 1].tolist() == [0, 0, 0]
    edge = crop_box(image, np.array([0.0, 0.0, 10.0, 10.0]), 30, 2.0)
    assert edge[2, 2].tolist() == [PAD_VALUE] * 3 and edge[-2, -2].tolist() == [0, 0, 0]


def test_outputs_and_checkpoint_round_trip(tmp_path):
    model = CropNet(TINY).eval()
    out = model(torch.rand(3, 3, 16, 16))
    assert out["logits"].shape == (3, 3)  # two species + background
    torch.testing.assert_close(out["emb"].norm(dim=-1), torch.ones(3))
    save_crop_checkpoint(tmp_path / "c.pt", model, steps=1)
    loaded, ckpt = load_crop_checkpoint(tmp_path / "c.pt")
    assert ckpt["steps"] == 1 and CropEmbedder(loaded).version == CropEmbedder(model).version
    (tmp_path / "bad.pt").write_bytes(b"garbage")
    with pytest.raises(CheckpointError, match="not a torch checkpoint"):
        load_crop_checkpoint(tmp_path / "bad.pt")
    torch.save({"format": "sylvan-detector"}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="not a Sylvan crop network"):
        load_crop_checkpoint(tmp_path / "other.pt")
    with pytest.raises(FileNotFoundError):
        load_crop_checkpoint(tmp_path / "missing.pt")


def test_detector_with_crop_net_rescores_and_reembeds():
    """One pass: scores become objectness x specimen probability; embeddings and logits come from the crop
    network."""
    torch.manual_seed(0)
    detector = Detector(TINY_DETECTOR)
    image = np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    plain = SpeciesDetector(detector, score_threshold=0.0).detect_one(image)
    embedder = CropEmbedder(CropNet(TINY))
    one_pass = {"candidate_threshold": 0.0, "refine_passes": 1, "objectness_exponent": 1.0}
    checked = SpeciesDetector(detector, 0.0, embedder=embedder, **one_pass).detect_one(image)
    assert len(plain) > 0 and 0 < len(checked) <= len(plain)
    crop = embedder.embed(image, plain.boxes_xyxy)
    for box, score, embedding, logits in zip(
        checked.boxes_xyxy, checked.scores, checked.embeddings, checked.logits, strict=True
    ):
        i = int(np.argmin(np.abs(crop.boxes_xyxy - box).sum(1)))  # the candidate it came from
        np.testing.assert_allclose(box, crop.boxes_xyxy[i], atol=1e-4)  # the refined box
        assert score == pytest.approx(plain.scores[i] * crop.specimen[i], rel=1e-5)
        np.testing.assert_allclose(embedding, crop.embeddings[i], atol=1e-6)
        np.testing.assert_allclose(logits, crop.logits[i], atol=1e-5)
        assert logits.shape == (2,)


def test_shipped_crop_net_tells_specimens_from_background():
    """On a never-trained world: labelled specimens are specimens of their species, random ground is not."""
    from detection.training.dataset import RenderConfig, ViewRenderer, world_config_for_split
    from sim.world import World

    embedder = CropEmbedder.load(default_crop_weights_path())
    names = embedder.config.class_names
    rng = np.random.default_rng(3)
    hits, total, background = 0, 0, []
    with World.build(world_config_for_split("val"), 29) as world:
        renderer = ViewRenderer(world, RenderConfig())
        for _ in range(12):
            view = renderer.render(renderer.sample_pose(rng, range_m=float(rng.uniform(5, 12))), rng)
            keep = [i for i, v in enumerate(view.visibility) if v > 0.6]
            if keep:
                crop = embedder.embed(view.image_rgb, view.boxes_xyxy[keep])
                logits, specimen = crop.logits, crop.specimen
                hits += sum(
                    names[int(np.argmax(lg))] == view.species[i] and p > 0.5
                    for lg, p, i in zip(logits, specimen, keep, strict=True)
                )
                total += len(keep)
            # Boxes on the ground, in the lower part of the frame, away from every specimen.
            for _ in range(3):
                x, y = rng.uniform(20, 280), rng.uniform(170, 210)
                box = np.array([x, y, x + 20, y + 20])
                if all(bench_iou(box, b) == 0 for b in np.concatenate([view.boxes_xyxy, view.ignore_xyxy])):
                    background.append(embedder.embed(view.image_rgb, box[None]).specimen[0])
    assert total >= 10 and hits / total >= 0.8
    assert len(background) >= 10 and np.mean(np.array(background) < 0.5) >= 0.8


def bench_iou(a: np.ndarray, b: np.ndarray) -> float:
    return float(box_iou(a, b)[0, 0])


def test_augmented_target_follows_the_object():
    """Whatever the jitter and flip, the target box, mapped back through the crop window, covers the
    drawn rectangle in the augmented crop."""
    from detection.runtime.crops import box_from_window
    from detection.training.train_crops import CropTrainConfig, augment

    config = CropTrainConfig(net=CropNetConfig(crop_px=48, class_names=("a",)), occlusion_probability=0.0)
    patch = np.full((80, 80, 3), 40, np.uint8)
    target = np.array([30.0, 34.0, 50.0, 46.0], np.float32)  # a 20 x 12 px white rectangle
    patch[34:46, 30:50] = 255
    for seed in range(20):
        crop, t = augment(patch, target, config, np.random.default_rng(seed))
        box = box_from_window(t, (24.0, 24.0, 48))  # the crop is its window, 48 px
        x0, y0, x1, y1 = np.round(box).astype(int)
        gray = crop.mean(2)
        assert gray[y0 + 2 : y1 - 2, x0 + 2 : x1 - 2].mean() > 120  # inside: the rectangle
        mask = gray > 120
        mask[max(0, y0 - 3) : y1 + 3, max(0, x0 - 3) : x1 + 3] = False
        assert mask.mean() < 0.02  # nothing bright outside it


def test_mined_crops_are_labelled(tiny_dataset):
    """Labelled boxes give patches of their species with the box as target; background has no target."""
    from detection.training.train_crops import CropTrainConfig, mine, patch_box, training_class_names

    names = training_class_names(tiny_dataset)
    crops = mine(tiny_dataset, "train", SpeciesDetector.load(crop_net=False), CropTrainConfig(), names, False)
    positive = crops.labels < len(names)
    assert positive.sum() >= 5 and np.all(np.isfinite(crops.targets[positive]))
    assert np.all(np.isnan(crops.targets[~positive]))
    ious = box_iou(patch_box(crops.patches.shape[1]), crops.targets[positive])[0]
    assert np.median(ious) > 0.5


def test_crop_net_checks_at_most_max_checked_boxes():
    torch.manual_seed(0)
    detector = Detector(TINY_DETECTOR.model_copy(update={"input_px": 96}))
    noise = np.random.default_rng(1).integers(0, 255, (96, 96, 3), dtype=np.uint8)
    assert len(SpeciesDetector(detector, 0.0).detect_one(noise)) > 3
    checked = SpeciesDetector(
        detector, 0.0, embedder=CropEmbedder(CropNet(TINY)), max_checked=3, candidate_threshold=0.0
    )
    assert 0 < len(checked.detect_one(noise)) <= 3


def test_second_pass_looks_again_around_the_first_refinement():
    """Two passes: the kept boxes of the first pass are cut again around their refined boxes; box, embedding,
    logits and specimen probability come from that second look, the score is objectness ** 0.5 x specimen."""
    torch.manual_seed(0)
    detector = Detector(TINY_DETECTOR)
    model = CropNet(TINY)
    with torch.no_grad():
        model.box_out.bias.copy_(torch.tensor([0.1, -0.05, -0.3, -0.2]))  # refinements that move the box
    embedder = CropEmbedder(model)
    image = np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    plain = SpeciesDetector(detector, score_threshold=0.0).detect_one(image)
    options = {"candidate_threshold": 0.0, "objectness_exponent": 0.5, "max_checked": 5}
    two = SpeciesDetector(detector, 0.0, embedder=embedder, refine_passes=2, **options)
    found = two.detect_one(image)
    first = embedder.embed(image, plain.boxes_xyxy[:5])
    second = embedder.embed(image, first.boxes_xyxy)  # a second look at every first-pass box
    assert len(found) > 0 and two.version.endswith("x2")
    assert two.version != SpeciesDetector(detector, embedder=embedder, refine_passes=1).version
    for box, score, embedding in zip(found.boxes_xyxy, found.scores, found.embeddings, strict=True):
        i = int(np.argmin(np.abs(second.boxes_xyxy - box).sum(1)))
        np.testing.assert_allclose(box, second.boxes_xyxy[i], atol=1e-4)
        assert np.abs(box - first.boxes_xyxy[i]).max() > 0.01  # not the first pass's box
        assert score == pytest.approx(plain.scores[i] ** 0.5 * second.specimen[i], rel=1e-5)
        np.testing.assert_allclose(embedding, second.embeddings[i], atol=1e-5)


def test_inference_copy_gives_the_networks_outputs():
    """Batch norm folded, run in ONNX Runtime: the same outputs at any batch size; the trained module is left
    as it was."""

    torch.manual_seed(0)
    for model, x in [
        (Detector(TINY_DETECTOR), torch.rand(2, 3, 64, 64)),
        (CropNet(TINY), torch.rand(5, 3, 16, 16)),
    ]:
        for m in model.modules():  # non-trivial statistics, so folding has something to fold
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
        model.eval()
        copy = InferenceNet(model)
        with torch.inference_mode():
            for batch in (x, x[:1], torch.cat([x, x])):  # exported once per input size, any batch
                expected, got = model(batch), copy(batch)
                assert set(got) == set(expected)
                for key, value in expected.items():
                    torch.testing.assert_close(got[key], value, atol=1e-4, rtol=1e-4)
        assert any(isinstance(m, torch.nn.BatchNorm2d) for m in model.modules())
        assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in copy.modules())
