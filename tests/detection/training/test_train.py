from __future__ import annotations

import numpy as np
import torch

from detection.runtime.checkpoints import load_checkpoint
from detection.runtime.network import Detector, DetectorConfig, grid_points
from detection.runtime.preprocess import to_tensor
from detection.training.train_detector import (
    TrainConfig,
    assign,
    compute_loss,
    export,
    make_sample,
    run,
)
from detection.training.training_set import TrainingSet

TINY_MODEL = DetectorConfig(
    widths=(8, 8, 16, 16, 16), depths=(0, 0, 0, 0), neck_channels=16, embedding_dim=8, input_px=160
)


def tiny(steps: int) -> TrainConfig:
    return TrainConfig(
        steps=steps,
        batch_size=4,
        crop_px=64,
        lr=5e-3,
        warmup_steps=2,
        checkpoint_every=100,
        threads=1,
        model=TINY_MODEL,
        seed=3,
    )


def test_centre_sampling_assigns_each_box_to_its_level():
    centres, strides = grid_points(64, 64)
    gt = torch.tensor([[10.0, 10.0, 20.0, 22.0], [0.0, 0.0, 60.0, 60.0]])
    match = assign(gt, centres, strides, 1.5)
    small, large = strides[match == 0], strides[match == 1]
    assert len(small) >= 1 and set(small.tolist()) == {8.0}
    assert len(large) >= 1 and set(large.tolist()) <= {16.0, 32.0}
    assert (match == -1).sum() > 0


def _fixed_batch_loss(model, dataset, config) -> float:
    data = TrainingSet(dataset, "train", model.config.class_names)
    rng = np.random.default_rng(999)
    samples = [make_sample(data, i % len(data), config, rng) for i in range(16)]
    model.train()
    with torch.no_grad():
        out = model(to_tensor([s[0] for s in samples]))
        return float(compute_loss(out, [s[1:] for s in samples], (64, 64), config.radius)[0])


def test_loss_decreases(tiny_dataset, tmp_path):
    config = tiny(30)
    summary = run(tiny_dataset, tmp_path, config, progress=False, export_torchscript=False)
    assert len(summary["history"]) == 30
    trained = summary["model"]
    torch.manual_seed(config.seed)
    initial = Detector(trained.config)
    before = _fixed_batch_loss(initial, tiny_dataset, config)
    after = _fixed_batch_loss(trained, tiny_dataset, config)
    assert after < 0.85 * before  # a clear drop: 30 steps of a 10 k-parameter model


def test_resume_gives_identical_weights(tiny_dataset, tmp_path):
    straight = run(tiny_dataset, tmp_path / "a", tiny(6), progress=False, export_torchscript=False)["model"]
    run(tiny_dataset, tmp_path / "b", tiny(6), stop_after=3, progress=False)
    resumed = run(
        tiny_dataset, tmp_path / "b", tiny(6), resume=True, progress=False, export_torchscript=False
    )
    assert resumed["steps"] == 6
    for (k, a), b in zip(straight.state_dict().items(), resumed["model"].state_dict().values(), strict=True):
        assert torch.equal(a, b), k
    model, ckpt = load_checkpoint(tmp_path / "b" / "detector.pt")
    assert ckpt["train_seeds"] == [0]


def test_torchscript_export_matches(tiny_dataset, tmp_path):
    model = run(tiny_dataset, tmp_path, tiny(1), progress=False, export_torchscript=False)["model"].eval()
    path = export(model, tmp_path / "m.ts")
    loaded = torch.jit.load(str(path))
    x = torch.rand(1, 3, 160, 160)
    with torch.no_grad():
        obj, box, emb, logits = loaded(x)
        out = model(x)
    torch.testing.assert_close(obj, out["obj"])
    torch.testing.assert_close(emb, out["emb"])
