"""Inference of a frozen network on CPU: batch norm folded into the convolutions, run in ONNX Runtime."""

from __future__ import annotations

import copy
import io
import warnings

import numpy as np
import onnxruntime
import torch
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval


class InferenceNet(nn.Module):
    """A frozen copy of a network for CPU inference, run in ONNX Runtime.

    Every convolution followed by batch norm is folded into one convolution
    (``torch.nn.utils.fusion.fuse_conv_bn_eval``); the folded network is exported to ONNX on the first call
    of each input size (any batch size) and run by an ONNX Runtime session with as many threads as torch
    has (``torch.set_num_threads``; a new session when that changes). Same outputs as the eval-mode network
    up to float rounding; on one thread the 320x320 detector takes 6.7 ms instead of torch's 9.3 ms folded
    and 12.5 ms as trained.

    Args:
        model: the network (left untouched; its ``config`` is kept). Its forward returns a dict of tensors.
        input_px: export now for square inputs of this side (the export takes ~0.9 s: at start-up, not on
            the first frame in flight), or None: on the first call.
    """

    def __init__(self, model: nn.Module, input_px: int | None = None) -> None:
        super().__init__()
        net = copy.deepcopy(model).eval()
        for module in net.modules():
            if isinstance(module, nn.Sequential):
                for k in range(len(module) - 1):
                    conv, bn = module[k], module[k + 1]
                    if isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d):
                        module[k], module[k + 1] = fuse_conv_bn_eval(conv, bn), nn.Identity()
        self.net = net.requires_grad_(False)
        self.config = model.config
        # One session per (input height, width, torch's thread count): ONNX Runtime fixes both at creation.
        self._sessions: dict[tuple[int, int, int], tuple[onnxruntime.InferenceSession, list[str]]] = {}
        if input_px is not None:
            self._session(torch.zeros(1, 3, input_px, input_px))

    def _session(self, x: torch.Tensor) -> tuple[onnxruntime.InferenceSession, list[str]]:
        key = (int(x.shape[2]), int(x.shape[3]), torch.get_num_threads())
        if key not in self._sessions:
            self._sessions[key] = self._export(x[:1])
        return self._sessions[key]

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        session, keys = self._session(x)
        outputs = session.run(None, {"x": np.ascontiguousarray(x.detach().numpy(), dtype=np.float32)})
        return {key: torch.from_numpy(value) for key, value in zip(keys, outputs, strict=True)}

    def _export(self, example: torch.Tensor) -> tuple[onnxruntime.InferenceSession, list[str]]:
        with torch.inference_mode():
            keys = list(self.net(example).keys())

        class Outputs(nn.Module):  # ONNX wants a tuple of outputs, not a dict
            def __init__(self, net: nn.Module) -> None:
                super().__init__()
                self.net = net

            def forward(self, x):
                out = self.net(x)
                return tuple(out[key] for key in keys)

        buffer = io.BytesIO()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the TorchScript-based exporter's deprecation notice
            torch.onnx.export(
                Outputs(self.net),
                (example.detach().clone(),),
                buffer,
                dynamo=False,
                opset_version=17,
                input_names=["x"],
                output_names=keys,
                dynamic_axes={"x": {0: "n"}, **{key: {0: "n"} for key in keys}},
            )
        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = torch.get_num_threads()
        options.inter_op_num_threads = 1
        session = onnxruntime.InferenceSession(buffer.getvalue(), options, providers=["CPUExecutionProvider"])
        return session, keys
