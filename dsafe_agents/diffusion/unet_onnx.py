"""The ε U-Net's inference-time forward through onnxruntime (``runtime.backend=onnx``, the shipped setting).

:func:`onnx_unet` exports a :class:`~dsafe_agents.diffusion.unet.ConditionalUnet1D` to ONNX with a free batch
axis and runs it with onnxruntime on a fixed number of threads. On the shipped models' small tensors it is
1.5-2× faster than the ``torch.jit`` trace (``benchmarks/model_latency.py --runtimes eager,jit,onnx``). Its
outputs agree with torch's to about 1e-6, not to the bit, and it holds a copy of the weights made at export.
Sessions are kept per process by a fingerprint of the U-Net's structure and weights
(:func:`weights_fingerprint`) and the plan shape, so controllers built on the same models export once (about
0.2 s per U-Net here), and a model whose weights change gets a new export.
"""

from __future__ import annotations

import hashlib
import io
import warnings
from collections import OrderedDict
from typing import Any

import torch

INSTALL_HINT = "pip install onnx onnxruntime (dependencies of diffusion-safe)"
INPUT_NAMES = ("x", "k", "c")
BATCH_AXES = {name: {0: "batch"} for name in (*INPUT_NAMES, "eps")}
MAX_SESSIONS = 8  # exported U-Nets kept per process (a controller's evaluator and copilot use two)
_SESSIONS: OrderedDict[tuple, OnnxUnet] = OrderedDict()


def require_onnxruntime() -> Any:
    """The onnxruntime module; ImportError naming what to install when it is missing."""
    try:
        import onnxruntime
    except ImportError as e:
        raise ImportError(f"runtime.backend=onnx needs onnxruntime: {INSTALL_HINT}, or set runtime.backend=jit") from e
    return onnxruntime


def weights_fingerprint(module: torch.nn.Module) -> str:
    """sha256 of ``module``'s structure (its ``repr``) and every tensor of its state dict, names and shapes included."""
    h = hashlib.sha256(repr(module).encode())
    for name, t in module.state_dict().items():
        h.update(f"{name}{tuple(t.shape)}{t.dtype}".encode())
        h.update(t.detach().cpu().contiguous().view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


class OnnxUnet:
    """``(x_k, k, cond) -> ε`` of ``unet`` run by onnxruntime, for any batch of inputs shaped like ``example``.

    Args:
        unet: the U-Net (called as ``unet(x_k, k, cond)``).
        example: ``(x_k, k, cond)`` tensors of the shape the session will take (``k`` a ``(B,)`` long tensor),
            with any batch size ``B``.
        threads: onnxruntime's intra-op threads (the decision's torch thread count).
    """

    def __init__(self, unet: torch.nn.Module, example: tuple[torch.Tensor, ...], *, threads: int = 1) -> None:
        ort = require_onnxruntime()
        buffer = io.BytesIO()
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the exporter's tracer warnings on the U-Net's shape checks
            torch.onnx.export(unet, example, buffer, input_names=list(INPUT_NAMES), output_names=["eps"],
                              dynamic_axes=BATCH_AXES, dynamo=False)
        options = ort.SessionOptions()
        options.intra_op_num_threads = options.inter_op_num_threads = int(threads)
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        self.session = ort.InferenceSession(buffer.getvalue(), options, providers=["CPUExecutionProvider"])
        self.dtype = example[0].dtype

    def __call__(self, x_k: torch.Tensor, k: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        feeds = {name: t.detach().cpu().numpy() for name, t in zip(INPUT_NAMES, (x_k, k, cond), strict=True)}
        return torch.from_numpy(self.session.run(None, feeds)[0]).to(self.dtype)


def onnx_unet(unet: torch.nn.Module, example: tuple[torch.Tensor, ...], *, threads: int = 1) -> OnnxUnet:
    """The :class:`OnnxUnet` of ``unet``'s current weights on ``threads`` threads: exported now, or the one this
    process already exported for the same fingerprint, input shapes past the batch axis and thread count (the
    :data:`MAX_SESSIONS` most recent are kept)."""
    shapes = tuple((tuple(t.shape[1:]), str(t.dtype)) for t in example)  # the export fixes all but the batch axis
    key = (weights_fingerprint(unet), shapes, int(threads))
    session = _SESSIONS.get(key)
    if session is None:
        session = _SESSIONS[key] = OnnxUnet(unet, example, threads=threads)
        while len(_SESSIONS) > MAX_SESSIONS:
            _SESSIONS.popitem(last=False)
    _SESSIONS.move_to_end(key)
    return session
