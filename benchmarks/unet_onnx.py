"""The shipped U-Nets' ε forward through onnxruntime against the traced torch path, side by side.

Exports each model's U-Net to ONNX (in memory), runs it with onnxruntime on one thread, and times it
against the ``torch.jit`` trace (``runtime.backend=jit``) and eager mode, interleaved, at the
batch sizes of a replan (8 copilot candidates, 15 evaluator samples). Prints the medians, the ratio and
the largest difference between the two outputs. Needs ``pip install onnx onnxruntime`` (not a
dependency of the package).

Usage: ``python benchmarks/unet_onnx.py [--repeats 300] [--rounds 3]``
"""

from __future__ import annotations

import argparse
import io
import warnings

import numpy as np
import torch
from model_latency import timed  # the same timing loop as the other U-Net figures (benchmarks/)

from dsafe_agents.policies import load_default_models

TORCH_THREADS = 1
DIFFUSION_STEP = 10  # any k of the chain: the network's cost does not depend on it


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=300, help="timed calls per path and round")
    parser.add_argument("--rounds", type=int, default=3, help="interleaved rounds of the three paths")
    args = parser.parse_args()
    try:
        import onnxruntime as ort
    except ImportError:
        parser.error("this benchmark needs onnxruntime and onnx: pip install onnx onnxruntime")
    torch.set_num_threads(TORCH_THREADS)
    evaluator, copilot, _ = load_default_models()
    options = ort.SessionOptions()
    options.intra_op_num_threads = options.inter_op_num_threads = TORCH_THREADS
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    print(f"onnxruntime {ort.__version__}, torch {torch.__version__}, {TORCH_THREADS} thread")
    for name, policy, batch in (("copilot", copilot, 8), ("evaluator", evaluator, 15)):
        unet = policy.unet.eval()
        gen = torch.Generator().manual_seed(0)
        x = torch.randn(batch, policy.config.t_pred, 2, generator=gen)
        k = torch.full((batch,), DIFFUSION_STEP, dtype=torch.long)
        c = torch.randn(batch, policy.config.cond_dim, generator=gen)
        buffer = io.BytesIO()
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the export's tracer warnings on shape checks
            reference = unet(x, k, c)
            traced = torch.jit.trace(unet, (x, k, c), check_trace=False)
            torch.onnx.export(unet, (x, k, c), buffer, input_names=["x", "k", "c"], output_names=["eps"],
                              dynamo=False)
        session = ort.InferenceSession(buffer.getvalue(), options, providers=["CPUExecutionProvider"])
        feeds = {"x": x.numpy(), "k": k.numpy(), "c": c.numpy()}
        diff = float(np.abs(session.run(None, feeds)[0] - reference.numpy()).max())
        print(f"{name}, batch {batch}: largest |onnx - torch| {diff:.2e} (largest output "
              f"{float(reference.abs().max()):.2f})")
        paths = (lambda u=unet, a=(x, k, c): u(*a), lambda t=traced, a=(x, k, c): t(*a),
                 lambda s=session, f=feeds: s.run(None, f))
        with torch.no_grad():
            for r in range(args.rounds):
                eager, jit, onnx = (float(np.median(timed(fn, args.repeats))) for fn in paths)
                print(f"  round {r + 1}: eager {eager:.3f} ms, jit {jit:.3f} ms, onnxruntime {onnx:.3f} ms; "
                      f"jit / onnxruntime {jit / onnx:.2f}x")


if __name__ == "__main__":
    main()
