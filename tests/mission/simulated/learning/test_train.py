"""Training the learned navigators: the papers' metrics on hand-made cases, DroNet's loss schedule and hard
mining, the mirrored augmentation, and the training loop on a tiny rendered dataset (the loss falls;
a resumed run ends with the same weights as an uninterrupted one)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mission.onboard.learned import labels
from mission.simulated.learning import losses, metrics
from mission.simulated.learning.train import TrainConfig, augment, mirror

# -- metrics on hand-made cases --------------------------------------------------------------------------


def test_rmse_of_known_errors():
    assert metrics.rmse([1.0, 2.0, 3.0, 4.0], [1.0, 2.0, 3.0, 0.0]) == pytest.approx(2.0)  # sqrt(16 / 4)
    assert metrics.rmse(np.zeros((2, 3)), np.full((2, 3), 0.5)) == pytest.approx(0.5)


def test_explained_variance_perfect_mean_and_offset():
    true = np.array([-1.0, 0.0, 1.0, 2.0])
    assert metrics.explained_variance(true, true) == pytest.approx(1.0)
    assert metrics.explained_variance(np.full(4, true.mean()), true) == pytest.approx(0.0)
    # A constant offset is not penalised by EVA (variance of the residual is 0), unlike RMSE.
    assert metrics.explained_variance(true + 0.3, true) == pytest.approx(1.0)
    # Residual [0.5, -0.5, 0.5, -0.5]: variance 0.25 of the labels' 1.25 -> 0.8.
    assert metrics.explained_variance(true + np.array([0.5, -0.5, 0.5, -0.5]), true) == pytest.approx(0.8)
    with pytest.raises(ValueError, match="zero variance"):
        metrics.explained_variance([1.0, 2.0], [3.0, 3.0])


def test_f1_and_accuracy_of_a_known_confusion():
    true = np.array([1, 1, 1, 1, 0, 0, 0, 0, 0, 0])
    pred = np.array([1, 1, 1, 0, 1, 1, 0, 0, 0, 0])  # TP 3, FN 1, FP 2, TN 4
    assert metrics.accuracy(pred, true) == pytest.approx(0.7)
    assert metrics.f1_score(pred, true) == pytest.approx(2 * 3 / (2 * 3 + 2 + 1))
    assert metrics.f1_score(np.zeros(4), np.zeros(4)) == 0.0
    with pytest.raises(ValueError):
        metrics.f1_score([1, 0], [1, 0, 1])


def test_per_class_accuracy_is_each_true_class_recall():
    true = np.array([0, 0, 0, 0, 1, 1, 2, 2, 2, 2])
    pred = np.array([0, 0, 0, 1, 1, 2, 2, 2, 2, 2])
    assert metrics.per_class_accuracy(pred, true, 3) == pytest.approx([0.75, 0.5, 1.0])
    assert math.isnan(metrics.per_class_accuracy([0, 0], [0, 0], 3)[2])  # no sample of class 2
    assert metrics.confusion_matrix(pred, true, 3).tolist() == [[3, 1, 0], [0, 1, 1], [0, 0, 4]]


# -- DroNet's loss ---------------------------------------------------------------------------------------


def test_dronet_bce_weight_follows_the_paper_schedule():
    assert losses.dronet_bce_weight(0.0) == 0.0
    assert losses.dronet_bce_weight(10.0) == 0.0
    assert losses.dronet_bce_weight(20.0) == pytest.approx(1 - math.exp(-1))
    assert losses.dronet_bce_weight(100.0) > 0.999
    # A 10-epoch run reaches the paper's epoch 20 weight at its epoch 2.
    assert losses.dronet_bce_weight(losses.paper_epoch(2, 10)) == pytest.approx(1 - math.exp(-1))


def test_hard_mining_keeps_the_largest_losses():
    per_sample = torch.tensor([0.1, 5.0, 0.2, 3.0])
    assert float(losses.hard_mined_mean(per_sample, 2)) == pytest.approx(4.0)
    assert float(losses.hard_mined_mean(per_sample, 10)) == pytest.approx(per_sample.mean().item())
    assert losses.hard_mining_k(32, 0.0) == 32 and losses.hard_mining_k(32, 1.0) == 16
    steering_pred = torch.tensor([0.0, 0.0, 0.0, 0.0])
    steering = torch.tensor([0.0, 0.0, 1.0, 2.0])
    logit = torch.zeros(4)
    loss, parts = losses.dronet_loss(steering_pred, logit, steering, torch.zeros(4), bce_weight=0.0, k=2)
    assert float(loss) == pytest.approx(2.5)  # mean of the two largest squared errors, 1 and 4
    assert parts["bce"] == pytest.approx(math.log(2.0))


# -- augmentation ----------------------------------------------------------------------------------------


def _hand_batch(n: int = 4) -> dict:
    rng = np.random.default_rng(3)
    image = rng.integers(0, 256, (n, 6, 8), dtype=np.uint8)
    return {
        "image": image,
        "previous": image // 2,
        "ranges_m": np.array([[1.0, 2.0, 3.0]] * n, np.float32),
        "steering": np.linspace(-0.5, 0.5, n).astype(np.float32),
        "expert_yaw_rad": np.linspace(-0.8, 0.8, n).astype(np.float32),
        "collision": np.array([0, 1] * (n // 2), np.uint8),
        "lrf_class": np.resize(np.array([0, 1, 2, 0], np.int64), n),
    }


def test_mirror_swaps_left_and_right():
    batch = _hand_batch()
    m = mirror(batch)
    assert np.array_equal(m["image"][:, :, 0], batch["image"][:, :, -1])
    assert np.array_equal(m["previous"][:, :, ::-1], batch["previous"])
    assert m["ranges_m"][0].tolist() == [3.0, 2.0, 1.0]
    assert np.array_equal(m["steering"], -batch["steering"])
    assert np.array_equal(m["expert_yaw_rad"], -batch["expert_yaw_rad"])
    assert m["lrf_class"].tolist() == [2, 1, 0, 2]
    assert np.array_equal(m["collision"], batch["collision"])
    # The mirrored labels are the contract's labels of the mirrored yaw.
    assert np.array_equal(m["lrf_class"][:3], labels.lrf_class_from_yaw(-np.array([0.5, 0.0, -0.5])))
    again = mirror(m)
    assert all(np.array_equal(again[k], batch[k]) for k in batch)


def test_augment_is_seeded_and_keeps_each_sample_consistent():
    batch = _hand_batch(8)
    config = TrainConfig(policy="lrf_cnn", brightness=0.0)
    a = augment(batch, config, np.random.default_rng(5))
    b = augment(batch, config, np.random.default_rng(5))
    assert all(np.array_equal(a[k], b[k]) for k in batch)
    flipped = a["steering"] != batch["steering"]
    assert flipped.any() and not flipped.all()
    for i in range(8):  # each sample is either itself or its whole mirror
        ref = mirror({k: v[i : i + 1] for k, v in batch.items()}) if flipped[i] else batch
        j = 0 if flipped[i] else i
        assert all(np.array_equal(a[k][i], ref[k][j]) for k in batch)
    bright = augment(
        batch, TrainConfig(policy="lrf_cnn", flip=False, brightness=0.3), np.random.default_rng(1)
    )
    ratio = (bright["image"].astype(float) + 1) / (batch["image"].astype(float) + 1)
    assert not np.allclose(ratio, 1.0)
    assert np.array_equal(bright["ranges_m"], batch["ranges_m"])


# -- the loop on a tiny rendered dataset -----------------------------------------------------------------

# Small networks (the shipped shapes are the modules' defaults): the loop is what is under test.
TINY_DTC = {"channels": (4, 8, 8), "input_hw": (48, 64), "dropout": 0.0}


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    """One training world's rendered samples (the real dataset code), split in two halves."""
    from mission.simulated.learning.dataset import TRAIN_SEEDS, load_shards, render_dataset

    out = tmp_path_factory.mktemp("policy-data")
    arrays = load_shards(render_dataset([TRAIN_SEEDS[0]], 24, out, seed=0, progress=False))
    first = {k: v[:16] for k, v in arrays.items()}
    second = {k: v[16:] for k, v in arrays.items()}
    return first, second


def _plain_loss(policy: str, model, arrays: dict) -> float:
    from mission.simulated.learning.policy_tasks import get_task

    task = get_task(policy)
    model.eval()
    with torch.no_grad():
        loss, _ = task.loss(model(*task.inputs(arrays, model.config)), arrays, 9.0, 10)
    return float(loss)


def test_a_few_epochs_lower_the_training_loss(tiny_data):
    from mission.simulated.learning.policy_tasks import get_task
    from mission.simulated.learning.train import train_policy

    policy, train, validation = "dtc_two_stream", *tiny_data
    torch.manual_seed(0)
    untrained = get_task(policy).build(TINY_DTC)
    before = _plain_loss(policy, untrained, train)
    config = TrainConfig(
        policy=policy,
        epochs=10,
        batch_size=8,
        lr=1e-2,
        patience=10,
        flip=False,
        brightness=0.0,
        model=TINY_DTC,
    )
    model, info = train_policy(config, train, validation, progress=False)
    after = _plain_loss(policy, model, train)
    assert after < 0.5 * before, (before, after)
    assert info["epochs_run"] == 10 and len(info["history"]) == 10
    assert info["train_samples"] == 16 and info["validation_samples"] == 8
    assert info["validation"] == info["history"][info["best_epoch"]]["validation"]
    assert info["validation"]["rmse"] == min(h["validation"]["rmse"] for h in info["history"])


def test_resume_ends_with_the_weights_of_an_uninterrupted_run(tiny_data, tmp_path):
    from mission.simulated.learning.train import train_policy

    train, validation = tiny_data
    config = TrainConfig(
        policy="dtc_two_stream", epochs=3, batch_size=8, patience=3, model=TINY_DTC | {"dropout": 0.3}
    )
    whole, whole_info = train_policy(config, train, validation, tmp_path / "a", progress=False)
    _, first = train_policy(config, train, validation, tmp_path / "b", progress=False, stop_after_epochs=1)
    assert first["epochs_run"] == 1 and (tmp_path / "b" / "last.pt").is_file()
    resumed, info = train_policy(config, train, validation, tmp_path / "b", resume=True, progress=False)
    assert info["epochs_run"] == 3 and info["best_epoch"] == whole_info["best_epoch"]
    for (name, a), b in zip(whole.state_dict().items(), resumed.state_dict().values(), strict=True):
        assert torch.equal(a, b), name
    # Another seed is another run: different weights.
    other, _ = train_policy(config.model_copy(update={"seed": 1}), train, validation, progress=False)
    assert not torch.equal(next(iter(other.state_dict().values())), next(iter(whole.state_dict().values())))


def test_resuming_with_other_settings_is_refused(tiny_data, tmp_path):
    from mapping.errors import ConfigError
    from mission.simulated.learning.train import train_policy

    train, validation = tiny_data
    config = TrainConfig(policy="dtc_two_stream", epochs=2, batch_size=8, model=TINY_DTC)
    train_policy(config, train, validation, tmp_path, progress=False, stop_after_epochs=1)
    with pytest.raises(ConfigError, match="another training configuration"):
        train_policy(
            config.model_copy(update={"lr": 0.1}), train, validation, tmp_path, resume=True, progress=False
        )


def test_unknown_policy_and_missing_arrays_are_clear_errors(tiny_data):
    from mapping.errors import ConfigError
    from mission.simulated.learning.train import train_policy

    train, validation = tiny_data
    with pytest.raises(ConfigError, match="known: dtc_two_stream"):
        train_policy(TrainConfig(policy="tangent_bug"), train, validation, progress=False)
    lacking = {k: v for k, v in train.items() if k != "previous"}
    with pytest.raises(ConfigError, match="previous"):
        train_policy(
            TrainConfig(policy="dtc_two_stream", model=TINY_DTC), lacking, validation, progress=False
        )


def test_balanced_epochs_draw_every_class_equally_often():
    from mission.simulated.learning.train import epoch_order

    classes = np.array([1] * 800 + [0] * 150 + [2] * 50)
    order = epoch_order({"lrf_class": classes}, 1000, "lrf_class", seed=0, epoch=0)
    share = np.bincount(classes[order], minlength=3) / 1000
    assert share == pytest.approx([1 / 3] * 3, abs=0.05)
    assert np.array_equal(order, epoch_order({"lrf_class": classes}, 1000, "lrf_class", 0, 0))
    plain = epoch_order({}, 1000, None, seed=0, epoch=0)
    assert sorted(plain.tolist()) == list(range(1000))


def test_sylvan_train_keeps_the_detector_and_adds_policy():
    from detection.training import cli as detector_cli
    from mission.cli import build_parser, main
    from mission.simulated.learning import cli as policy_cli

    argv = ["train", "policy", "dronet", "--seed", "3", "--epochs", "2", "--out", "x.pt"]
    args = build_parser(argv).parse_args(argv)
    assert args.func is policy_cli._main
    assert (args.name, args.seed, args.epochs, str(args.out), args.resume) == ("dronet", 3, 2, "x.pt", False)
    argv = ["train", "policy", "dqn_contrastive", "--steps", "100", "--resume"]
    args = build_parser(argv).parse_args(argv)
    from mission.simulated.rl import cli as rl_cli

    assert args.other_trainers[args.name] is rl_cli.train_from_args and (args.steps, args.resume) == (
        100,
        True,
    )
    argv = ["train", "--data", "D", "--steps", "5"]
    args = build_parser(argv).parse_args(argv)
    assert args.func is detector_cli._main and (str(args.data), args.steps) == ("D", 5)
    assert main(["train", "--steps", "5"]) == 2  # the detector without --data: a clear error, no training
    with pytest.raises(SystemExit):
        build_parser(["train", "policy", "tangent_bug"]).parse_args(["train", "policy", "tangent_bug"])
