"""The observation history: the windows ``O_t`` and ``A^H_t`` the models condition on (paper Sec. II-C).

The history keeps the last ``t_obs`` states, the visual latents of the same steps (each image is
encoded once per encoder, however many models share it: models whose encoders have the same weights when
the history is built share one) and the human's past actions. A window is
padded at the start of an episode by repeating the first frame (and the first action), as the
training windows are.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from typing import Any

import numpy as np

ACTION_DIM = 2


def _uses_vision(model: Any) -> bool:
    return bool(getattr(model.config, "use_vision", False))


class ObservationHistory:
    """Rolling windows for ``models`` (the evaluator and the copilot).

    Args:
        models: the models whose windows are served; their ``config.t_obs`` sets the length kept.
    """

    def __init__(self, models: Sequence[Any]) -> None:
        self.models = list(models)
        self.length = max(int(m.config.t_obs) for m in self.models)
        self.encoders: dict[str, Any] = {}  # fingerprint of the weights -> the encoder that encodes for all
        self._key: dict[int, str] = {}  # id of each model's encoder -> its fingerprint
        for m in self.models:
            enc = getattr(m, "encoder", None)
            if _uses_vision(m) and enc is not None and id(enc) not in self._key:
                key = enc.fingerprint() if hasattr(enc, "fingerprint") else str(id(enc))
                self._key[id(enc)] = key
                self.encoders.setdefault(key, enc)
        self.reset()

    def reset(self) -> None:
        self.states: deque[np.ndarray] = deque(maxlen=self.length)
        self.actions: deque[np.ndarray] = deque(maxlen=self.length)
        self.latents: dict[str, deque[np.ndarray]] = {k: deque(maxlen=self.length) for k in self.encoders}

    def record_observation(self, observation: dict[str, np.ndarray]) -> None:
        """Append one observation ``{"image", "state"}``: its state and one latent per encoder."""
        self.states.append(np.asarray(observation["state"], dtype=np.float32))
        for key, enc in self.encoders.items():
            self.latents[key].append(enc.encode(observation["image"][None])[0].numpy())

    def record_action(self, action: np.ndarray) -> None:
        """Append the human's action of the step just taken."""
        self.actions.append(np.asarray(action, dtype=np.float32))

    @property
    def state(self) -> np.ndarray:
        """The latest state."""
        return self.states[-1]

    def window(self, model: Any, *, with_actions: bool) -> tuple[dict[str, np.ndarray], np.ndarray | None]:
        """The model's ``t_obs`` observation window and, for a model that conditions on them, past actions."""
        t = int(model.config.t_obs)
        w = {"state": _last(self.states, t)}
        if _uses_vision(model):
            enc = getattr(model, "encoder", None)
            if enc is None:
                raise ValueError(f"{type(model).__name__} conditions on vision but has no embedded encoder")
            w["latent"] = _last(self.latents[self._key[id(enc)]], t)
        actions = None
        if with_actions and getattr(model.config, "use_action_history", False):
            actions = _last(self.actions, t)
        return w, actions


def _last(seq: deque, n: int) -> np.ndarray:
    """The last ``n`` items, padded at the front with the first one (zeros when there is none yet)."""
    items = list(seq)[-n:]
    if not items:  # no action yet (a context taken right after reset)
        return np.zeros((n, ACTION_DIM), dtype=np.float32)
    return np.stack([items[0]] * (n - len(items)) + items)
