"""Training data in memory: window tensors gathered once from a window dataset, and cached latents.

Indexing a window dataset item by item inside the training loop is slow on these CPUs, so
:class:`WindowTensors` stacks every window once (latents as float16 to halve the memory) and
serves random batches by tensor indexing.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

KEYS = ("state", "past_action", "future_action", "future_state", "latent")


@dataclass
class WindowTensors:
    """All windows of a split: ``state (N, t_obs, 5)``, ``past_action (N, t_obs, 2)``,
    ``future_action (N, t_pred, 2)``, ``future_state (N, t_pred, 5)``, optional
    ``latent (N, t_obs, D)`` (float16), and ``episode``, ``t`` ``(N,)``."""

    tensors: dict[str, torch.Tensor]
    episode: torch.Tensor
    t: torch.Tensor

    def __post_init__(self) -> None:
        n = {k: v.shape[0] for k, v in self.tensors.items()}
        if len(set(n.values()) | {len(self.episode), len(self.t)}) != 1:
            raise ValueError(f"window tensors of different lengths: {n}, episode {len(self.episode)}")
        for k in ("state", "future_action"):
            if k not in self.tensors:
                raise ValueError(f"window tensors need {k!r}, have {sorted(self.tensors)}")

    def __len__(self) -> int:
        return int(self.episode.shape[0])

    def batch(self, idx: torch.Tensor | slice) -> dict[str, torch.Tensor]:
        """Windows ``idx`` as a float32 batch dict (the policy's window keys + futures)."""
        return {k: v[idx].float() for k, v in self.tensors.items()}

    @classmethod
    def from_items(cls, items: Sequence[Mapping[str, Any]] | Any, progress: bool = False, desc: str = "windows"):
        """Stack the items of a window dataset (``__len__`` / ``__getitem__`` returning dicts)."""
        from tqdm import tqdm

        n = len(items)
        if n == 0:
            raise ValueError("the window dataset is empty")
        first = items[0]
        keys = [k for k in KEYS if k in first]
        out = {
            k: torch.empty(
                (n, *torch.as_tensor(first[k]).shape), dtype=torch.float16 if k == "latent" else torch.float32
            )
            for k in keys
        }
        ep = torch.empty(n, dtype=torch.long)
        tt = torch.empty(n, dtype=torch.long)
        for i in tqdm(range(n), desc=desc, disable=not progress, mininterval=1.0):
            it = first if i == 0 else items[i]
            for k in keys:
                out[k][i] = torch.as_tensor(it[k])
            ep[i] = int(it.get("episode", 0))
            tt[i] = int(it.get("t", i))
        return cls(out, ep, tt)

    @classmethod
    def from_arrays(cls, episode: Any = None, t: Any = None, **arrays: Any) -> WindowTensors:
        """From ready arrays (tests, synthetic data)."""
        tensors = {k: torch.as_tensor(np.asarray(v)) for k, v in arrays.items() if v is not None}
        tensors = {k: v.half() if k == "latent" else v.float() for k, v in tensors.items()}
        n = next(iter(tensors.values())).shape[0]
        ep = torch.zeros(n, dtype=torch.long) if episode is None else torch.as_tensor(np.asarray(episode)).long()
        tt = torch.arange(n) if t is None else torch.as_tensor(np.asarray(t)).long()
        return cls(tensors, ep, tt)

    def digest(self) -> str:
        """A digest of every tensor, the episodes and the steps: the identity of the data for a resume."""
        from dsafe_agents.training.resume import data_digest

        return data_digest(*(self.tensors[k] for k in sorted(self.tensors)), self.episode, self.t)

    def flat_states_actions(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """States, actions and latents flattened over windows, for normalisation statistics."""
        s = self.tensors["state"].reshape(-1, 5)
        a = torch.cat(
            [self.tensors["future_action"].reshape(-1, 2)]
            + ([self.tensors["past_action"].reshape(-1, 2)] if "past_action" in self.tensors else [])
        )
        z = self.tensors.get("latent")
        return s, a, None if z is None else z[:, -1].float()


def encode_images(encoder: Any, images: Any, batch_size: int = 256, progress: bool = False) -> np.ndarray:
    """Run the visual encoder over an image array ``(T, 96, 96, 3)`` (numpy or zarr) → ``(T, D)`` float32."""
    from tqdm import tqdm

    n = images.shape[0]
    out = np.empty((n, encoder.config.latent_dim), dtype=np.float32)
    with torch.no_grad():
        for i in tqdm(range(0, n, batch_size), desc="encoding images", disable=not progress, mininterval=1.0):
            out[i : i + batch_size] = encoder.encode(np.asarray(images[i : i + batch_size])).numpy()
    return out


def cached_latents(
    encoder: Any, encoder_key: str, images: Any, store_key: str, cache_dir: Path, progress: bool = False
) -> np.ndarray:
    """Latents of every image of a store, cached as ``cache_dir/latents-<hash>.npy`` (atomic write).

    The cache is keyed by ``encoder_key`` (e.g. the encoder file's path, size and mtime) and
    ``store_key`` (the store's path and length), so a new encoder or store is re-encoded.
    """
    h = hashlib.sha1(f"{encoder_key}|{store_key}|{images.shape}".encode()).hexdigest()[:12]
    path = Path(cache_dir) / f"latents-{h}.npy"
    if path.is_file():
        z = np.load(path)
        if z.shape == (images.shape[0], encoder.config.latent_dim):
            return z
    z = encode_images(encoder, images, progress=progress)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".latents.", suffix=".npy")
    with os.fdopen(fd, "wb") as f:
        np.save(f, z)
    os.chmod(tmp, 0o644)  # mkstemp creates 0600; a checkpoint is an ordinary file
    os.replace(tmp, path)
    return z


def file_key(path: Path) -> str:
    """Identity of a file or store for caches: resolved path, size and modification time."""
    p = Path(path).resolve()
    st = p.stat()
    return f"{p}|{st.st_size}|{st.st_mtime_ns}"


def store_latents(encoder: Any, root: Any, store_path: Path, cache_dir: Path, progress: bool = False) -> np.ndarray:
    """Latents of every row of a demonstration store (cached, keyed by the weights, see :func:`cached_latents`)."""
    images = root["data/image"]
    ends = np.asarray(root["meta/episode_ends"][:])
    total = int(ends[-1]) if len(ends) else 0
    enc_key = encoder.fingerprint()
    store_key = f"{Path(store_path).resolve()}|{total}|{hashlib.sha1(ends.tobytes()).hexdigest()}"
    z = cached_latents(encoder, enc_key, _Rows(images, total), store_key, cache_dir, progress)
    return z


class _Rows:
    """The first ``n`` rows of an array, with ``shape`` and slicing (for a store with trimmed tails)."""

    def __init__(self, arr: Any, n: int) -> None:
        self.arr, self.n = arr, n
        self.shape = (n, *arr.shape[1:])

    def __getitem__(self, s: slice) -> np.ndarray:
        start, stop, _ = s.indices(self.n)
        return np.asarray(self.arr[start:stop])
