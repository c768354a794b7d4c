"""The recorded transitions of demonstration stores as flat arrays: states, actions and episode ends.

What the surrogate's identification (``dsafe fit-dynamics``) reads: every store's ``data/state`` and
``data/action`` rows concatenated (float64), with ``meta/episode_ends`` shifted into the joined rows.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dsafe_agents.data.store import open_store
from dsafe_agents.data.windows import split_episodes


def load_rollouts(paths: list[Path] | tuple[Path, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """States ``(N, 5)``, actions ``(N, 2)`` and episode ends ``(E,)`` of the stores, concatenated in order."""
    states, actions, ends, offset = [], [], [], 0
    for path in paths:
        root = open_store(path)
        s = np.asarray(root["data/state"][:], dtype=np.float64)
        a = np.asarray(root["data/action"][:], dtype=np.float64)
        e = np.asarray(root["meta/episode_ends"][:], dtype=np.int64)
        states.append(s)
        actions.append(a)
        ends.append(e + offset)
        offset += len(s)
    return np.concatenate(states), np.concatenate(actions), np.concatenate(ends)


def split_rollouts(states: np.ndarray, actions: np.ndarray, ends: np.ndarray, val_fraction: float, seed: int,
                   ) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Train and held-out ``(states, actions, episode ends)``, split by whole episodes (``split_episodes``)."""
    train_ids, val_ids = split_episodes(len(ends), val_fraction, seed)
    begins = np.concatenate([[0], ends[:-1]])

    def take(ids: list[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        idx = [np.arange(begins[i], ends[i]) for i in sorted(ids)]
        lengths = np.cumsum([len(i) for i in idx])
        flat = np.concatenate(idx)
        return states[flat], actions[flat], lengths

    return take(train_ids), take(val_ids)
