"""Checkpoints of the detection networks: the file format, atomic writes, strict reads, weights hashes and the
model version string, and where the shipped weights and catalogue live.

A checkpoint is a ``torch.save`` dict: ``format`` (``"sylvan-detector"`` for the detector), ``model_version``,
``config`` (the network's pydantic config as JSON), ``state_dict`` and any extra keys (training settings,
steps, the seeds of the training worlds).
"""

from __future__ import annotations

import hashlib
import io
from pathlib import Path

import torch
from torch import nn

from detection.runtime.network import Detector, DetectorConfig
from mapping.errors import DetectionError

CHECKPOINT_FORMAT = "sylvan-detector"
MODEL_VERSION = 1  # bump when the architecture or the output convention changes
WEIGHTS_DIR = Path(__file__).resolve().parents[1] / "weights"


class CheckpointError(DetectionError):
    """A file is not a Sylvan checkpoint of the expected network, holds another model version, or holds
    weights that do not fit its recorded config."""


def weights_hash(model: nn.Module) -> str:
    """8 hex digits of the SHA-256 of a module's weights (names the exact weights)."""
    h = hashlib.sha256()
    for tensor in model.state_dict().values():
        h.update(tensor.detach().cpu().numpy().tobytes())
    return h.hexdigest()[:8]


def model_version_string(model: Detector) -> str:
    """``sylvan-det-v<MODEL_VERSION>-<8 hex of the weights>``: names the exact weights in each Sighting."""
    return f"sylvan-det-v{MODEL_VERSION}-{weights_hash(model)}"


def default_weights_path() -> Path:
    """The shipped detector checkpoint, ``detection/weights/detector.pt``."""
    return WEIGHTS_DIR / "detector.pt"


def default_crop_weights_path() -> Path:
    """The shipped crop-network checkpoint, ``detection/weights/crop_net.pt``."""
    return WEIGHTS_DIR / "crop_net.pt"


def default_catalogue_path() -> Path:
    """The shipped species catalogue, ``detection/weights/catalogue.sqlite``."""
    return WEIGHTS_DIR / "catalogue.sqlite"


def checkpoint_dict(
    model: nn.Module, fmt: str = CHECKPOINT_FORMAT, version: int = MODEL_VERSION, **extra
) -> dict:
    """The checkpoint of a model with a pydantic ``config``: format, version, config, weights, ``extra``."""
    return {
        "format": fmt,
        "model_version": version,
        "config": model.config.model_dump(mode="json"),
        "state_dict": {k: v.detach().clone() for k, v in model.state_dict().items()},
        **extra,
    }


def save_checkpoint(
    path: Path, model: nn.Module, fmt: str = CHECKPOINT_FORMAT, version: int = MODEL_VERSION, **extra
) -> None:
    """Writes a checkpoint atomically (temporary file then rename); the detector's by default."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save(checkpoint_dict(model, fmt, version, **extra), tmp)
    tmp.replace(path)


def load_checkpoint(
    path: Path | str,
    fmt: str = CHECKPOINT_FORMAT,
    version: int = MODEL_VERSION,
    build=lambda config: Detector(DetectorConfig.model_validate(config)),
    what: str = "detector",
) -> tuple[nn.Module, dict]:
    """Loads a checkpoint -> (model, the whole checkpoint dict); the detector's by default.

    Args:
        fmt, version: the ``format`` and ``model_version`` the file must hold.
        build: the recorded config -> an untrained model; what: the model's name in errors.

    Raises:
        FileNotFoundError: no such file.
        CheckpointError: not a Sylvan checkpoint of that model, another model version, or weights that do
            not fit.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} checkpoint {path} not found")
    try:
        data = torch.load(io.BytesIO(path.read_bytes()), map_location="cpu", weights_only=True)
    except Exception as error:  # torch raises many types for garbage files
        raise CheckpointError(f"{path} is not a torch checkpoint: {error}") from error
    if not isinstance(data, dict) or data.get("format") != fmt:
        raise CheckpointError(f"{path} is not a Sylvan {what} checkpoint (format {fmt!r} expected)")
    if data.get("model_version") != version:
        raise CheckpointError(
            f"{path} holds {what} version {data.get('model_version')}, "
            f"this code runs version {version}: retrain or use matching code"
        )
    try:
        model = build(data["config"])
        model.load_state_dict(data["state_dict"])
    except Exception as error:
        raise CheckpointError(f"{path}: weights do not match the recorded config: {error}") from error
    return model.eval(), data
