"""Policy checkpoints: round trip, size limit, and the refusals that keep a wrong policy off the drone."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from detection.runtime.checkpoints import save_checkpoint
from mission.onboard.learned import depth_dqn, dronet, dtc, lrf_cnn
from mission.onboard.learned.checkpoints import (
    MAX_CHECKPOINT_BYTES,
    POLICY_FORMAT,
    POLICY_NETWORKS,
    PolicyCheckpointError,
    build_policy,
    default_policy_path,
    load_policy,
    save_policy,
)

PREPROCESS = {
    "dtc_two_stream": lambda f: dtc.preprocess(f, f),
    "dronet": dronet.preprocess,
    "lrf_cnn": lrf_cnn.preprocess,
    # The DQN sees depth (the frames read as metres here) and the goal.
    "dqn_contrastive": lambda f: (
        torch.from_numpy(np.stack([depth_dqn.depth_observation(g / 20.0) for g in f])),
        torch.from_numpy(
            np.stack([depth_dqn.goal_observation((3.0, 4.0 * k), 0.2, 25.0) for k in range(len(f))])
        ),
    ),
}


@pytest.mark.parametrize("name", list(POLICY_NETWORKS))
def test_round_trip_gives_the_same_outputs_and_stays_under_10_mb(tmp_path, name):
    torch.manual_seed(0)
    model = build_policy(name).eval()
    path = save_policy(tmp_path / f"{name}.pt", name, model, {"seed": 0, "epochs": 0})
    assert path.stat().st_size <= MAX_CHECKPOINT_BYTES
    loaded, data = load_policy(name, path)
    assert data["policy"] == name and data["training"] == {"seed": 0, "epochs": 0}
    assert not loaded.training
    x = PREPROCESS[name](np.random.default_rng(0).integers(0, 256, (2, 240, 320), dtype=np.uint8))
    with torch.inference_mode():
        inputs = x if isinstance(x, tuple) else (x,)
        a, b = model(*inputs), loaded(*inputs)
    for u, v in zip(a if isinstance(a, tuple) else (a,), b if isinstance(b, tuple) else (b,), strict=True):
        assert torch.isfinite(u).all()
        torch.testing.assert_close(u, v)


def test_another_policys_checkpoint_is_refused(tmp_path):
    path = save_policy(tmp_path / "lrf.pt", "lrf_cnn", build_policy("lrf_cnn"))
    with pytest.raises(PolicyCheckpointError, match="holds the 'lrf_cnn' policy.*sylvan train policy dronet"):
        load_policy("dronet", path)


def test_a_checkpoint_for_another_frame_size_is_refused(tmp_path):
    config = dronet.DroNetConfig(frame_hw=(480, 640))
    path = save_policy(tmp_path / "big.pt", "dronet", dronet.DroNet(config))
    with pytest.raises(
        PolicyCheckpointError, match="trained on 640 x 480 frames, the camera gives 320 x 240"
    ):
        load_policy("dronet", path)
    assert load_policy("dronet", path, frame_hw=(480, 640))[0].config == config


def test_missing_garbage_and_other_version_files_are_refused(tmp_path):
    with pytest.raises(PolicyCheckpointError, match="no dronet checkpoint.*sylvan train policy dronet"):
        load_policy("dronet", tmp_path / "none.pt")
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint")
    with pytest.raises(PolicyCheckpointError, match="not a torch checkpoint"):
        load_policy("dronet", garbage)
    old = tmp_path / "old.pt"
    save_checkpoint(old, dronet.DroNet(), POLICY_FORMAT, 99, policy="dronet", training={})
    with pytest.raises(PolicyCheckpointError, match="version 99"):
        load_policy("dronet", old)
    detector_like = tmp_path / "other_format.pt"
    save_checkpoint(detector_like, dronet.DroNet(), "sylvan-detector", 1)
    with pytest.raises(PolicyCheckpointError, match="not a Sylvan policy checkpoint"):
        load_policy("dronet", detector_like)


def test_saving_checks_the_policy_and_its_network(tmp_path):
    with pytest.raises(PolicyCheckpointError, match="unknown policy"):
        save_policy(tmp_path / "x.pt", "nope", dronet.DroNet())
    with pytest.raises(PolicyCheckpointError, match="not the dronet policy's network"):
        save_policy(tmp_path / "x.pt", "dronet", lrf_cnn.LRFNet())
    assert default_policy_path("dronet").name == "dronet.pt"
    assert default_policy_path("dronet").parent.name == "weights"
