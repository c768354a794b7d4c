"""Windowed samples over a demonstration store for training the diffusion policies (Sec. II-C, II-G).

Time convention: row ``t`` of the store holds the observation ``s_t`` (state,
image) and the action ``a_t`` taken *after* observing ``s_t``; so ``a_t`` is
the store's ``action[t]`` and the next observation is ``state[t + 1]``.

One sample per time step ``t`` of each selected episode (length ``L``)::

    state          (t_obs, 5)   s_{t-t_obs+1} .. s_t        before the start: s_0 repeated
    past_action    (t_obs, 2)   a_{t-t_obs} .. a_{t-1}      before the start: a_0 repeated
    future_action  (t_pred, 2)  a_t .. a_{t+t_pred-1}       after the end: a_{L-1} repeated
    future_state   (t_pred, 5)  s_{t+1} .. s_{t+t_pred}     after the end: s_{L-1} repeated
    latent         (t_obs, D)   rows of ``latents`` aligned with ``state`` (if given)
    image          (t_obs, 96, 96, 3) uint8, aligned with ``state`` (if ``include_images``)
    episode, t     ints: the episode index in the store and the step within it

Arrays are returned as torch tensors (float32; images uint8) so the default
``DataLoader`` collation stacks them. Padding repeats the edge frame.
:meth:`WindowDataset.stats` gives normalisation statistics over the selected
episodes, to compute once on the training split and store with the model.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from dsafe_agents.data.integrity import check_rows, read_rows, verify_data
from dsafe_agents.data.store import check_store, episode_ranges, open_store


def split_episodes(n_episodes: int, val_fraction: float = 0.1, seed: int = 0) -> tuple[list[int], list[int]]:
    """Split episode indices ``0..n_episodes-1`` into sorted ``(train, validation)`` lists, by episode.

    At least one validation episode when ``val_fraction > 0`` and there are two
    or more episodes; the split is a function of ``seed``.
    """
    if isinstance(n_episodes, bool) or not isinstance(n_episodes, (int, np.integer)) or n_episodes < 1:
        raise ValueError(f"n_episodes must be a positive integer, got {n_episodes!r}")
    if not 0 <= val_fraction < 1:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction!r}")
    n_val = 0 if val_fraction == 0 or n_episodes < 2 else min(max(int(round(n_episodes * val_fraction)), 1),
                                                             n_episodes - 1)
    perm = np.random.default_rng(seed).permutation(n_episodes)
    return sorted(int(i) for i in perm[n_val:]), sorted(int(i) for i in perm[:n_val])


class WindowDataset(torch.utils.data.Dataset):
    """Observation-history / future-action windows over a demonstration store (see the module docstring).

    Args:
        store: a store path or an opened zarr group. Its layout is checked, and the rows of the selected
            episodes of every array the dataset uses are checked against their checksums once, here (see
            :mod:`~dsafe_agents.data.integrity`): a damaged store raises ``StoreCorruptError``.
        t_obs: observation history length (>= 1).
        t_pred: predicted future actions (>= 1).
        episodes: indices of the episodes to use (default all), e.g. from :func:`split_episodes`.
        latents: optional ``(T_total, D)`` array aligned with the store's rows (``data/*``).
        include_images: add the ``image`` window (read from the store lazily, about 150 random
            windows/s; the store's chunks hold 64 frames).
        images_in_memory: with ``include_images``, read all images once into memory
            (27,648 bytes a frame) for fast random access.
    """

    def __init__(
        self,
        store,
        t_obs: int,
        t_pred: int,
        episodes: Sequence[int] | None = None,
        latents: np.ndarray | None = None,
        include_images: bool = False,
        images_in_memory: bool = False,
    ) -> None:
        for name, v in (("t_obs", t_obs), ("t_pred", t_pred)):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        if isinstance(store, (str, Path)):
            store = open_store(store, verify=False)  # the rows used are checked below, as they are read
        else:
            check_store(store)
        self.root = store
        self.t_obs, self.t_pred = int(t_obs), int(t_pred)
        ranges = episode_ranges(self.root)
        n = len(ranges)
        if episodes is None:
            episodes = list(range(n))
        episodes = [int(e) for e in episodes]
        bad = [e for e in episodes if not 0 <= e < n]
        if bad:
            raise ValueError(f"episode indices {bad[:5]} out of range: the store has {n} episodes")
        if not episodes:
            raise ValueError("no episodes selected")
        self.episodes = episodes
        total = int(ranges[-1, 1]) if n else 0
        self._state = self._read_checked("state", total)
        self._action = self._read_checked("action", total)
        if latents is not None:
            latents = np.asarray(latents, dtype=np.float32)
            if latents.ndim != 2 or latents.shape[0] != total:
                raise ValueError(f"latents must have shape (T_total={total}, D), got {latents.shape}")
        self._latents = latents
        self._images = None
        self._images_in_memory = include_images and images_in_memory
        if self._images_in_memory:
            self._images = self._read_checked("image", total)
        elif include_images:
            verify_data(self.root, ["image"], episodes)  # one pass now; windows then read the checked rows
            self._images = self.root["data/image"]
        sel = ranges[episodes]
        lengths = sel[:, 1] - sel[:, 0]
        self._ep = np.repeat(np.asarray(episodes), lengths)
        self._start = np.repeat(sel[:, 0], lengths)
        self._len = np.repeat(lengths, lengths)
        self._t = np.concatenate([np.arange(L) for L in lengths])
        self._rows = np.concatenate([np.arange(a, b) for a, b in sel])

    def _read_checked(self, name: str, total: int) -> np.ndarray:
        """Rows ``0..total-1`` of ``data/<name>``, the selected episodes' checked against their checksums."""
        values = read_rows(self.root, f"data/{name}", 0, total)
        check_rows(self.root, name, values, self.episodes)
        return values

    def __len__(self) -> int:
        return len(self._t)

    def _index(self, i: int, offsets: np.ndarray) -> np.ndarray:
        """Global rows of steps ``t + offsets`` of sample ``i``'s episode, clamped to the episode (edge padding)."""
        return self._start[i] + np.clip(self._t[i] + offsets, 0, self._len[i] - 1)

    def __getitem__(self, i: int) -> dict:
        if isinstance(i, torch.Tensor):
            i = int(i)
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"window {i} out of range for a dataset of {n} windows")
        i = i % n
        obs_rows = self._index(i, np.arange(-self.t_obs + 1, 1))
        out = {
            "state": torch.from_numpy(self._state[obs_rows]),
            "past_action": torch.from_numpy(self._action[self._index(i, np.arange(-self.t_obs, 0))]),
            "future_action": torch.from_numpy(self._action[self._index(i, np.arange(0, self.t_pred))]),
            "future_state": torch.from_numpy(self._state[self._index(i, np.arange(1, self.t_pred + 1))]),
            "episode": int(self._ep[i]),
            "t": int(self._t[i]),
        }
        if self._latents is not None:
            out["latent"] = torch.from_numpy(self._latents[obs_rows])
        if self._images is not None:
            lo, hi = int(obs_rows.min()), int(obs_rows.max()) + 1
            if self._images_in_memory:
                block = self._images[lo:hi]
            else:  # from the store: a chunk that no longer decodes is named
                block = read_rows(self.root, "data/image", lo, hi, array=self._images)
            out["image"] = torch.from_numpy(np.ascontiguousarray(block[obs_rows - lo]))
        return out

    def stats(self) -> dict[str, dict[str, np.ndarray]]:
        """``{"state"|"action"(|"latent"): {"min", "max", "mean", "std"}}`` over the selected episodes' rows."""
        rows = self._rows
        arrays = {"state": self._state[rows], "action": self._action[rows]}
        if self._latents is not None:
            arrays["latent"] = self._latents[rows]
        return {
            k: {
                "min": a.min(0).astype(np.float32),
                "max": a.max(0).astype(np.float32),
                "mean": a.mean(0, dtype=np.float64).astype(np.float32),
                "std": a.std(0, dtype=np.float64).astype(np.float32),
            }
            for k, a in arrays.items()
        }
