"""ONNX Runtime for the encoder's convolutional stages: an optional inference runtime.

``pip install 'bevenv[onnx]'`` (``onnx`` to export, ``onnxruntime`` to run). An
:class:`OrtModule` is an eval-mode module exported to ONNX in memory (the batch axis left
free) and run by ONNX Runtime's CPU kernels on the threads torch was given. Its outputs equal
the module's to float rounding (tested). On this project's 2-core CPU its convolutions run
the image backbone about 1.4x faster than PyTorch's BatchNorm-folded, channels-last forward
(``bevenv bench-map``, path ``fast-ort``), so :class:`.fast.FastEncoder` offers it as
``runtime="onnxruntime"``.
"""

from __future__ import annotations

import importlib.util
import io
import warnings

import numpy as np
import torch
import torch.nn as nn

INSTALL_HINT = "the onnxruntime runtime needs onnx and onnxruntime: pip install 'bevenv[onnx]'"


def available() -> bool:
    """Whether both packages are installed."""
    return all(importlib.util.find_spec(name) is not None for name in ("onnx", "onnxruntime"))


class OrtModule:
    """``module(*inputs)`` for float32 tensors, through ONNX Runtime (inputs of the example's
    shapes but for the first axis)."""

    def __init__(self, module: nn.Module, example_inputs: tuple[torch.Tensor, ...], threads: int | None = None):
        if not available():
            raise ImportError(INSTALL_HINT)
        import onnxruntime

        if module.training:
            raise ValueError("OrtModule exports a module in eval mode; call module.eval() first")
        names = [f"input{i}" for i in range(len(example_inputs))]
        buffer = io.BytesIO()
        with warnings.catch_warnings():  # the TorchScript exporter's deprecation notice
            warnings.simplefilter("ignore")
            torch.onnx.export(module, example_inputs, buffer, dynamo=False, opset_version=17, input_names=names,
                              output_names=["output"], dynamic_axes={n: {0: "batch"} for n in names + ["output"]})
        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = threads or torch.get_num_threads()
        options.inter_op_num_threads = 1
        self.session = onnxruntime.InferenceSession(buffer.getvalue(), options, providers=["CPUExecutionProvider"])
        used = {i.name for i in self.session.get_inputs()}  # the exporter drops inputs the graph never reads
        self._inputs = [(i, n) for i, n in enumerate(names) if n in used]

    def __call__(self, *inputs: torch.Tensor) -> torch.Tensor:
        feed = {n: np.ascontiguousarray(inputs[i].detach().float().numpy()) for i, n in self._inputs}
        return torch.from_numpy(self.session.run(None, feed)[0])
