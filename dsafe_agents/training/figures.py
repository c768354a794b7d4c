"""The figures of a training run: the loss curves and the autoencoder's reconstructions."""

from __future__ import annotations

from pathlib import Path
from typing import Any

RECONSTRUCTION_PANELS = 8  # images shown in reconstructions.png


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def loss_plot(hist: dict[str, Any], path: Path, title: str, key_val: str = "val_loss") -> Path:
    """The training loss (``hist["train_loss"]``, ``(step, loss)`` pairs) and the EMA validation loss, log scale."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 4))
    tr = hist["train_loss"]
    ax.plot([s for s, _ in tr], [v for _, v in tr], label="train")
    if hist.get(key_val):
        ax.plot([s for s, _ in hist[key_val]], [v for _, v in hist[key_val]], "o-", label="validation (EMA)")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_yscale("log")
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def reconstruction_figure(model: Any, images: Any, path: Path, mse: float, n: int = RECONSTRUCTION_PANELS) -> Path:
    """``n`` evenly spaced images (uint8 ``(N, 96, 96, 3)``) above the autoencoder's reconstructions of them."""
    import numpy as np
    import torch

    from dsafe_agents.models.encoder import images_to_tensor

    plt = _plt()
    idx = np.linspace(0, len(images) - 1, n).round().astype(int)
    x = images_to_tensor(images[idx])
    with torch.no_grad():
        rec = model(x).permute(0, 2, 3, 1).numpy()
    fig, axes = plt.subplots(2, n, figsize=(1.6 * n, 3.6))
    for j in range(n):
        axes[0, j].imshow(images[idx[j]])
        axes[1, j].imshow(np.clip(rec[j], 0, 1))
        for a in axes[:, j]:
            a.axis("off")
    axes[0, 0].set_title("original", fontsize=8, loc="left")
    axes[1, 0].set_title("reconstruction", fontsize=8, loc="left")
    fig.suptitle(f"visual autoencoder on held-out episodes (MSE {mse:.4f})", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
