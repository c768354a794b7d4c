"""The alert: warn the driver when the evaluator's forecast of their next seconds leaves the safe set.

While the human drives, the controller draws ``samples`` human-intent plans from the evaluator at every
replanning instant (Eq. 1), rolls the first ``horizon`` steps of each through the surrogate ``F_hat`` and
reads the certificate ``V`` along them (Eq. 3). The *failure probability* is the share of the plans that
go ``depth`` or more past the safe set's boundary (``V <= -depth``): Eq. 4 over the alert's horizon. The
alert is raised when that probability is at least ``level`` on ``hold`` replans in a row; it says

* ``probability``: the failure probability, how sure the alert is (in [0, 1]);
* ``time_to_failure_s``: the median time (s) at which the plans that leave the safe set first reach it.

An alert costs the driver no control: the executed action is what the trigger and the authority schedule make
it, alert or not. It is reported as ``Decision.assist.alert`` and ``info["assist"]["alert"]`` (None when there
is none) and shown by ``examples/play.py`` and the benchmark's GIF. ``dsafe benchmark`` scores it per drive:
false alerts on the drives that never fail alone, and how far ahead of each failure the first alert came
(:mod:`dsafe_agents.evaluation.drives`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch

from dsafe_agents.risk import ReplanContext, rollout_positions
from dsafe_agents.shipped import shipped_field
from dsafe_env.kinematics import CONTROL_PERIOD

MAX_ALERT_SAMPLES = 1024  # evaluator samples per replan (memory: samples × t_pred × 2 floats, plus rollouts)
MAX_ALERT_HOLD = 100  # replans


@dataclass(frozen=True)
class AlertConfig:
    """The ``alert`` section of the shared-autonomy config (module docstring).

    Attributes:
        enabled: compute the alert at every replan while the human drives (False: ``alert`` is always None and
            the evaluator is sampled only when the trigger or the handover needs it).
        samples: evaluator plans drawn per replan, 1..1024.
        horizon: steps (0.1 s) of each plan that are read, at least 1 (an evaluator's shorter plans are read whole).
        level: the failure probability at which the alert is raised, in (0, 1]. Calibrated on validation drives
            (``dsafe benchmark --seed 50000 ...``, then ``python benchmarks/alert_curve.py RUN --hold H --budget
            0.1``): with ``hold``, the level that alerts the most failures on at most 10 % of the fine drives.
        hold: replans in a row the probability must stay at or above ``level``, 1..100.
        depth: a plan counts as leaving the safe set once it is this far past its boundary, ``V <= -depth``
            (world units, 0..100): open-loop forecasts drift, and one that only grazes the boundary is no
            failure to warn of (``docs/results.md``, the alert).
    """

    enabled: bool = shipped_field("alert.enabled")
    samples: int = shipped_field("alert.samples")
    horizon: int = shipped_field("alert.horizon")
    level: float = shipped_field("alert.level")
    hold: int = shipped_field("alert.hold")
    depth: float = shipped_field("alert.depth")

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, bool):
            raise ValueError(f"alert.enabled must be true or false, got {self.enabled!r}")
        for name, hi in (("samples", MAX_ALERT_SAMPLES), ("hold", MAX_ALERT_HOLD), ("horizon", None)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1 or (hi is not None and v > hi):
                raise ValueError(f"alert.{name} must be an integer >= 1{f' and <= {hi}' if hi else ''}, got {v!r}")
        lv = self.level
        if isinstance(lv, bool) or not isinstance(lv, (int, float)) or not 0 < lv <= 1:
            raise ValueError(f"alert.level must be a probability in (0, 1], got {lv!r}")
        d = self.depth
        if isinstance(d, bool) or not isinstance(d, (int, float)) or not 0 <= d <= 100:
            raise ValueError(f"alert.depth must be in [0, 100] world units, got {d!r}")


@dataclass(frozen=True)
class Alert:
    """A raised alert (module docstring): ``probability`` in [0, 1], ``time_to_failure_s`` in seconds."""

    probability: float
    time_to_failure_s: float

    def to_dict(self) -> dict[str, float]:
        return asdict(self)


def failure_forecast(plans: torch.Tensor, context: ReplanContext, *, horizon: int, depth: float = 0.0,
                     ) -> tuple[float, float | None]:
    """Eq. 4 over the alert's horizon: ``(p, t)`` for human-intent ``plans`` ``(N, T, 2)`` from ``context``.

    ``p`` is the share of plans whose rollout through ``F_hat`` (Eq. 3) reaches ``V <= -depth`` within ``horizon``
    steps; ``t`` the median time (s) at which those first reach it (None when none does).
    """
    plans = torch.as_tensor(plans, dtype=torch.float32)[:, :horizon]
    with torch.no_grad():
        pos = rollout_positions(context.dynamics, context.state, plans, context.prev_action)
        leaves = context.certificate.value_torch(pos) <= -depth  # (N, T)
    left = leaves.any(dim=-1)
    p = float(left.float().mean())
    if not bool(left.any()):
        return p, None
    first = leaves[left].float().argmax(dim=-1)  # the first step at or past the boundary
    return p, float((first.float() + 1.0).median()) * CONTROL_PERIOD


class AlertMonitor:
    """The alert's state over a drive: raised after ``hold`` replans in a row at or above ``level``.

    Attributes:
        probability: the failure probability of the last replan (None: none read since the last reset).
        alert: the raised alert (None: none).
    """

    def __init__(self, config: AlertConfig) -> None:
        self.config = config
        self.reset()

    def reset(self) -> None:
        self._run = 0
        self.probability: float | None = None
        self.alert: Alert | None = None

    def count(self, probability: float | None) -> bool:
        """Count one replan's failure probability (None: not read, which breaks the run); whether the alert is
        raised after it."""
        above = probability is not None and probability >= self.config.level
        self._run = self._run + 1 if above else 0
        return self._run >= self.config.hold

    def update(self, probability: float, time_to_failure_s: float | None) -> Alert | None:
        """The alert after one replan's forecast (``failure_forecast``'s pair); None when it is not raised.

        A probability at or above ``level`` (> 0) has some plan leave, so ``time_to_failure_s`` is then a number.
        """
        self.probability = round(probability, 4)
        raised = self.count(probability)
        self.alert = Alert(self.probability, round(time_to_failure_s, 2)) if raised else None
        return self.alert
