"""The ε U-Net's inference-time forward through onnxruntime (an optional dependency).

:class:`OnnxUnet` exports a :class:`~dsafe_agents.diffusion.unet.ConditionalUnet1D` to ONNX for one input
shape and runs it with onnxruntime on a fixed number of threads. On the shipped models' small tensors it is
2-3× faster than the ``torch.jit`` trace (``benchmarks/unet_onnx.py``). Its outputs agree with torch's to
about 1e-6, not to the bit, and it holds a copy of the weights made at export: a model whose weights change
needs a new one (``DiffusionPolicy.enable_jit`` drops its cache when called). Install with
``pip install 'diffusion-safe[onnx]'``.
"""

from __future__ import annotations

import io
import warnings
from typing import Any

import torch

INSTALL_HINT = "pip install 'diffusion-safe[onnx]' (onnx and onnxruntime)"
INPUT_NAMES = ("x", "k", "c")


def require_onnxruntime() -> Any:
    """The onnxruntime module; ImportError naming the extra to install when it is missing."""
    try:
        import onnxruntime
    except ImportError as e:
        raise ImportError(f"runtime.onnx needs onnxruntime: {INSTALL_HINT}") from e
    return onnxruntime


class OnnxUnet:
    """``(x_k, k, cond) -> ε`` of ``unet`` for inputs shaped like ``example``, run by onnxruntime.

    Args:
        unet: the U-Net (called as ``unet(x_k, k, cond)``).
        example: ``(x_k, k, cond)`` tensors of the shape the session will take (``k`` a ``(B,)`` long tensor).
        threads: onnxruntime's intra-op threads (the decision's torch thread count).
    """

    def __init__(self, unet: torch.nn.Module, example: tuple[torch.Tensor, ...], *, threads: int = 1) -> None:
        ort = require_onnxruntime()
        buffer = io.BytesIO()
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the exporter's tracer warnings on the U-Net's shape checks
            torch.onnx.export(unet, example, buffer, input_names=list(INPUT_NAMES), output_names=["eps"],
                              dynamo=False)
        options = ort.SessionOptions()
        options.intra_op_num_threads = options.inter_op_num_threads = int(threads)
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        self.session = ort.InferenceSession(buffer.getvalue(), options, providers=["CPUExecutionProvider"])
        self.dtype = example[0].dtype

    def __call__(self, x_k: torch.Tensor, k: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        feeds = {name: t.detach().cpu().numpy() for name, t in zip(INPUT_NAMES, (x_k, k, cond), strict=True)}
        return torch.from_numpy(self.session.run(None, feeds)[0]).to(self.dtype)
