"""The copilot p_θR(Â^R | O_t): the expert planner (Eq. 2, 9) and the rollout safety of its plans (Eq. 14).

It conditions on observations only; defaults t_obs = 10, t_pred = 15 (Sec. II-G). Safety
guidance (Eq. 12, Alg. 1) is applied at inference on top of :meth:`Copilot.denoise` and lives
elsewhere; this module is the unguided prior.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from dsafe_agents.policy import DiffusionPolicy, PolicyConfig


@dataclass(frozen=True)
class CopilotConfig(PolicyConfig):
    """:class:`~dsafe_agents.policy.PolicyConfig` with the copilot's defaults (Sec. II-G).

    Attributes:
        t_obs: observation window (paper: 10).
        t_pred: plan horizon (paper: 15).
        use_action_history: must stay False: the copilot conditions on O_t only (Eq. 2).
    """

    t_obs: int = 10
    t_pred: int = 15
    use_action_history: bool = False

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.use_action_history:
            raise ValueError("the copilot conditions on observations only (Eq. 2): use_action_history must be False")


class Copilot(DiffusionPolicy):
    """Expert planner; ``sample(obs_window, n=...)`` draws n expert plans (Eq. 9)."""

    KIND = "copilot"
    CONFIG_CLS = CopilotConfig


def plan_safety(
    xy: np.ndarray,
    road_mask: np.ndarray,
    certificate: Any,
    obstacles: Sequence[Any],
    collision_margin: float = 1.2,
) -> dict[str, np.ndarray]:
    """Per-rollout outcome of rolled-out plan positions ``xy (N, T, 2)`` on one track (Eq. 14).

    ``collision``: some position is closer than ``collision_margin`` (the car's half width) to an
    obstacle block, the environment's own collision test. ``off_road``: some position is off the
    road surface (``road_mask[j, i]`` at the nearest grid cell of ``certificate``, as the env
    decides ``on_road``). Returns boolean arrays ``(N,)``.
    """
    xy = np.asarray(xy, dtype=np.float64)
    if xy.ndim != 3 or xy.shape[-1] != 2:
        raise ValueError(f"expected positions (N, T, 2), got {xy.shape}")
    clearance = np.full(xy.shape[:2], np.inf)
    for ob in obstacles:
        clearance = np.minimum(clearance, ob.signed_distance(xy))
    collision = (clearance < collision_margin).any(1)
    ij = np.rint(certificate.world_to_grid(xy)).astype(int)
    h, w = road_mask.shape
    inside = (ij[..., 0] >= 0) & (ij[..., 0] < w) & (ij[..., 1] >= 0) & (ij[..., 1] < h)
    on = np.zeros(xy.shape[:2], dtype=bool)
    on[inside] = road_mask[ij[..., 1][inside], ij[..., 0][inside]]
    return {"collision": collision, "off_road": (~on).any(1)}
