"""Policy checkpoints: the file format, the registry of the learned policies' networks, strict loading.

A policy checkpoint is the detection runtime's generic checkpoint (:mod:`detection.runtime.checkpoints`: a
``torch.save`` dict, atomic write, strict read) with ``format`` = :data:`POLICY_FORMAT`, ``model_version`` =
:data:`POLICY_VERSION` and two more keys: ``policy`` (the navigator name, one of :data:`POLICY_NETWORKS`)
and ``training`` (a dict of what trained it: seeds, epochs, data, metrics; free-form, JSON-like). The
network's pydantic ``config`` records its camera frame size (``frame_hw``) and its input size, so a
checkpoint for another camera or another policy is refused before take-off (:func:`load_policy`).

Shipped checkpoints live in ``mission/onboard/weights/NAME.pt`` (:func:`default_policy_path`), written by
``sylvan train policy NAME``. Each is at most :data:`MAX_CHECKPOINT_BYTES`.
"""

from __future__ import annotations

import io
from collections.abc import Callable, Sequence
from pathlib import Path

import torch
from pydantic import BaseModel
from torch import nn

from detection.runtime.checkpoints import CheckpointError, load_checkpoint, save_checkpoint, weights_hash
from mapping.errors import MissionError
from mission.onboard.learned.depth_dqn import DQNAgent, DQNAgentConfig
from mission.onboard.learned.dronet import DroNet, DroNetConfig
from mission.onboard.learned.dtc import DTCConfig, DTCNet
from mission.onboard.learned.lrf_cnn import LRFConfig, LRFNet
from mission.onboard.learned.preprocess import FRAME_HW

POLICY_FORMAT = "sylvan-policy"
POLICY_VERSION = 1  # bump when an architecture or an output convention changes
MAX_CHECKPOINT_BYTES = 10 * 1024 * 1024
WEIGHTS_DIR = Path(__file__).resolve().parents[1] / "weights"

# navigator name -> (config class, network class); issue 20's policy adds one line here.
POLICY_NETWORKS: dict[str, tuple[type[BaseModel], Callable[..., nn.Module]]] = {
    "dtc_two_stream": (DTCConfig, DTCNet),
    "dronet": (DroNetConfig, DroNet),
    "lrf_cnn": (LRFConfig, LRFNet),
    "dqn_contrastive": (DQNAgentConfig, DQNAgent),
}


class PolicyCheckpointError(MissionError):
    """A policy checkpoint that is missing, not a policy checkpoint, another policy's, for another camera
    frame size, another version, or weights that do not fit its config. Raised when the navigator is built,
    before take-off."""


def _train_hint(name: str) -> str:
    return f"train it with `sylvan train policy {name}` (or pass another checkpoint)"


def default_policy_path(name: str) -> Path:
    """The shipped checkpoint of a policy: ``mission/onboard/weights/NAME.pt``."""
    _check_name(name)
    return WEIGHTS_DIR / f"{name}.pt"


def _check_name(name: str) -> None:
    if name not in POLICY_NETWORKS:
        raise PolicyCheckpointError(f"unknown policy {name!r}; known: {', '.join(POLICY_NETWORKS)}")


def build_policy(name: str, config: BaseModel | dict | None = None) -> nn.Module:
    """An untrained (randomly initialised: seed torch first) network of a policy, from its config."""
    _check_name(name)
    config_cls, net_cls = POLICY_NETWORKS[name]
    if config is None:
        config = config_cls()
    elif not isinstance(config, config_cls):
        config = config_cls.model_validate(config if isinstance(config, dict) else config.model_dump())
    return net_cls(config)


def save_policy(path: Path | str, name: str, model: nn.Module, training: dict | None = None) -> Path:
    """Writes a policy checkpoint atomically; returns the path.

    Raises:
        PolicyCheckpointError: an unknown policy, a network that is not that policy's, or a file over
            :data:`MAX_CHECKPOINT_BYTES` (removed again).
    """
    _check_name(name)
    if not isinstance(model, POLICY_NETWORKS[name][1]):
        raise PolicyCheckpointError(f"a {type(model).__name__} is not the {name} policy's network")
    path = Path(path)
    save_checkpoint(path, model, POLICY_FORMAT, POLICY_VERSION, policy=name, training=dict(training or {}))
    size = path.stat().st_size
    if size > MAX_CHECKPOINT_BYTES:
        path.unlink()
        raise PolicyCheckpointError(
            f"{name} checkpoint is {size / 1e6:.1f} MB, over the {MAX_CHECKPOINT_BYTES / 2**20:.0f} MiB limit"
        )
    return path


def load_policy(
    name: str, path: Path | str | None = None, frame_hw: Sequence[int] = FRAME_HW
) -> tuple[nn.Module, dict]:
    """Loads a policy checkpoint for flight -> (the network in eval mode, the whole checkpoint dict).

    Args:
        name: the navigator name the checkpoint must hold (``policy``).
        path: the checkpoint; None: the shipped one (:func:`default_policy_path`).
        frame_hw: the camera frame (rows, columns) the policy will see; the checkpoint's config must have
            been trained on that size.

    Raises:
        PolicyCheckpointError: missing file, not a Sylvan policy checkpoint, another policy's, another
            version, another frame size, or weights that do not fit; the message says how to train one.
    """
    _check_name(name)
    path = Path(path) if path is not None else default_policy_path(name)
    if not path.is_file():
        raise PolicyCheckpointError(f"no {name} checkpoint at {path}: {_train_hint(name)}")
    held = _recorded_policy(path)
    if held is not None and held != name:
        raise PolicyCheckpointError(f"{path} holds the {held!r} policy, not {name!r}; {_train_hint(name)}")
    config_cls, net_cls = POLICY_NETWORKS[name]
    try:
        model, data = load_checkpoint(
            path,
            POLICY_FORMAT,
            POLICY_VERSION,
            build=lambda config: net_cls(config_cls.model_validate(config)),
            what="policy",
        )
    except CheckpointError as error:
        raise PolicyCheckpointError(f"{error}; {_train_hint(name)}") from error
    held = data.get("policy")
    if held != name:
        raise PolicyCheckpointError(f"{path} holds the {held!r} policy, not {name!r}; {_train_hint(name)}")
    trained_hw = tuple(model.config.frame_hw)
    if trained_hw != tuple(frame_hw):
        raise PolicyCheckpointError(
            f"{path} was trained on {trained_hw[1]} x {trained_hw[0]} frames, the camera gives "
            f"{frame_hw[1]} x {frame_hw[0]}; {_train_hint(name)} for this camera"
        )
    return model, data


def _recorded_policy(path: Path) -> str | None:
    """The ``policy`` a policy checkpoint records (read before its config is validated, so another
    policy's file is named as such); None for anything else (:func:`load_checkpoint` then says what)."""
    try:
        data = torch.load(io.BytesIO(path.read_bytes()), map_location="cpu", weights_only=True)
    except Exception:  # torch raises many types for garbage files; load_checkpoint reports them
        return None
    if isinstance(data, dict) and data.get("format") == POLICY_FORMAT:
        return data.get("policy")
    return None


def policy_version_string(name: str, model: nn.Module) -> str:
    """``sylvan-policy-NAME-v<POLICY_VERSION>-<8 hex of the weights>``: names the exact weights flown."""
    return f"sylvan-policy-{name}-v{POLICY_VERSION}-{weights_hash(model)}"
