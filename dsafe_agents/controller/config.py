"""The shared-autonomy configuration tree: one nested dataclass, its defaults read from the shipped file.

```python
from dsafe_agents import SharedAutonomyConfig
cfg = SharedAutonomyConfig()                                   # the shipped behaviour
cfg = cfg.override({"authority.rho_min": 0.2, "margin.clearance": 0.4})
cfg.to_dict()                                                  # what a run writes as config.json
```

The same dotted names work on the command line (``--set authority.rho_min=0.2``). Every default is read
from ``dsafe_agents/defaults/config.json``, which ``dsafe ship`` writes with the models it ships;
``dsafe config`` prints the resolved tree.

Sections: ``trigger`` (when assistance starts, :mod:`dsafe_agents.trigger`), ``margin`` (how far inside the safe set
the trigger's check, the plan selection and the guidance stay, :class:`~dsafe_agents.risk.MarginConfig`), ``alert``
(the driver's warning, :mod:`dsafe_agents.alert`),
``authority`` (the ρ ramp and hand-back, :mod:`~dsafe_agents.controller.authority`), ``guidance`` (the copilot's
guidance terms, :mod:`dsafe_agents.guidance`), ``selection`` (the human plan and the certified copilot plan,
:mod:`~dsafe_agents.controller.selection`), ``sampler`` (the reverse chain, :mod:`dsafe_agents.diffusion.sampler`),
``runtime`` (how the decision is computed, not what it is) and ``models`` (which shipped checkpoints a loop without
models of its own loads).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

from dsafe_agents import configuration
from dsafe_agents.alert import AlertConfig
from dsafe_agents.controller.authority import AuthorityConfig
from dsafe_agents.controller.methods import METHODS
from dsafe_agents.controller.selection import SelectionConfig
from dsafe_agents.devices import check_device
from dsafe_agents.diffusion.sampler import SamplerConfig
from dsafe_agents.guidance import GuidanceConfig
from dsafe_agents.loading import SHIPPED_CHECKPOINTS, check_shipped_name, load_default_models
from dsafe_agents.risk import MarginConfig
from dsafe_agents.shipped import shipped_field
from dsafe_agents.trigger import TriggerConfig

MAX_T_EXEC = 100  # steps; the copilot's own plan horizon bounds it further
MAX_SEED = 2**63 - 1


MAX_THREADS = 256
BACKENDS = ("eager", "jit", "onnx")  # how the U-Nets run at inference (RuntimeConfig.backend)


@dataclass(frozen=True)
class ModelsConfig:
    """The ``models`` section: the shipped checkpoints a loop loads when it is given no models of its own
    (``SharedAutonomyWrapper(env)``, ``SharedAutonomyController.default()``, the commands without ``--evaluator``
    or ``--copilot``; :func:`~dsafe_agents.loading.load_default_models`).

    Attributes:
        evaluator: ``evaluator.pt``, the teacher, sampled with the ``sampler`` section's chain, or
            ``evaluator_student.pt``, its few-step student, sampled with its own chain (``dsafe train student``,
            :mod:`dsafe_agents.training.distill`).
        copilot: ``copilot.pt`` (a copilot's student, benchmarked with ``--copilot PATH``, is not shipped: partial
            diffusion starts its chain at ``k_ρ < K``, where it was not distilled).
    """

    evaluator: str = shipped_field("models.evaluator")
    copilot: str = shipped_field("models.copilot")

    def __post_init__(self) -> None:
        for role in SHIPPED_CHECKPOINTS:
            check_shipped_name(role, getattr(self, role))

    def load(self) -> tuple[Any, Any, Any]:
        """The shipped evaluator, copilot and surrogate this section names."""
        return load_default_models(self.evaluator, self.copilot)


@dataclass(frozen=True)
class RuntimeConfig:
    """The ``runtime`` section: how a decision is computed (the same decision either way).

    Attributes:
        backend: how the evaluator's and the copilot's U-Nets run at inference (``DiffusionPolicy.enable_jit``):
            ``eager`` (torch modules), ``jit`` (:mod:`torch.jit` traces: the same numbers as eager mode, less Python
            overhead per call) or ``onnx`` (onnxruntime on the CPU, the shipped setting, 2-3× faster than the traces
            here; outputs agree with torch's to about 1e-6, not to the bit; ``dsafe_agents/diffusion/unet_onnx.py``).
            Networks placed on another device than the CPU run the traces there under ``onnx``.
        threads: torch threads a decision runs on, 1..256 (torch's process-wide setting is restored after it);
            ``None`` leaves torch's setting alone. One thread is the fastest for these small networks, and
            several threads slow a decision down badly when the machine has other work (``docs/performance.md``).
        device: where the networks of a decision run: ``cpu``, ``auto`` (the GPU where torch sees one),
            ``cuda`` or ``cuda:N`` (``DiffusionPolicy.place_networks``). Everything else of a decision stays on
            the CPU.
    """

    backend: str = shipped_field("runtime.backend")
    threads: int | None = shipped_field("runtime.threads")
    device: str = shipped_field("runtime.device")

    def __post_init__(self) -> None:
        check_device(self.device, "runtime.device")
        if self.backend not in BACKENDS:
            raise ValueError(f"runtime.backend must be one of {BACKENDS}, got {self.backend!r}")
        t = self.threads
        if t is not None and (isinstance(t, bool) or not isinstance(t, int) or not 1 <= t <= MAX_THREADS):
            raise ValueError(f"runtime.threads must be an integer in 1..{MAX_THREADS} or null, got {t!r}")


@dataclass(frozen=True)
class SharedAutonomyConfig:
    """Settings of the shared-autonomy loop (module docstring).

    Attributes:
        method: a name of :data:`~dsafe_agents.controller.methods.METHODS` (``diffusion_safe`` is the paper's).
        t_exec: steps executed between two replanning instants, 1..100 and at most the copilot's t_pred.
        seed: seed of the decision's random draws when ``reset`` gets no seed (0 .. 2**63 - 1).
        trigger, margin, alert, authority, guidance, selection, sampler, runtime, models: the sections.
    """

    method: str = shipped_field("method")
    t_exec: int = shipped_field("t_exec")
    seed: int = shipped_field("seed")
    trigger: TriggerConfig = field(default_factory=TriggerConfig)
    margin: MarginConfig = field(default_factory=MarginConfig)
    alert: AlertConfig = field(default_factory=AlertConfig)
    authority: AuthorityConfig = field(default_factory=AuthorityConfig)
    guidance: GuidanceConfig = field(default_factory=GuidanceConfig)
    selection: SelectionConfig = field(default_factory=SelectionConfig)
    sampler: SamplerConfig = field(default_factory=SamplerConfig)
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    models: ModelsConfig = field(default_factory=ModelsConfig)

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {tuple(METHODS)}, got {self.method!r}")
        t = self.t_exec
        if isinstance(t, bool) or not isinstance(t, int) or not 1 <= t <= MAX_T_EXEC:
            raise ValueError(f"t_exec must be an integer in 1..{MAX_T_EXEC}, got {t!r}")
        s = self.seed
        if isinstance(s, bool) or not isinstance(s, int) or not 0 <= s <= MAX_SEED:
            raise ValueError(f"seed must be an integer in 0..2**63-1, got {s!r}")
        for name, cls in (("trigger", TriggerConfig), ("margin", MarginConfig), ("alert", AlertConfig),
                          ("authority", AuthorityConfig),
                          ("guidance", GuidanceConfig),
                          ("selection", SelectionConfig), ("sampler", SamplerConfig), ("runtime", RuntimeConfig),
                          ("models", ModelsConfig)):
            if not isinstance(getattr(self, name), cls):
                raise ValueError(f"{name} must be a {cls.__name__}, got {getattr(self, name)!r}")

    def unread(self, names: Iterable[str]) -> dict[str, str]:
        """Of the dotted field ``names`` (e.g. a command's ``--set`` overrides), those this configuration's loop
        never reads, each with why: a setting of the other trigger's."""
        risk_only = ("trigger.risk.", "margin.risk")
        recoverability_only = ("trigger.recovery.lookahead", "trigger.recovery.release_lookahead")
        drawn_by_trigger = ("selection.intent_samples",)
        kind = self.trigger.kind
        out = {}
        for name in names:
            if kind != "risk" and name.startswith(risk_only):
                out[name] = f"only the risk trigger reads it, and trigger.kind is {kind!r}"
            elif kind == "risk" and name.startswith(recoverability_only):
                out[name] = "only the recoverability trigger reads it, and trigger.kind is 'risk'"
            elif self.trigger.needs_intent and name in drawn_by_trigger:
                out[name] = f"the {kind} trigger's own samples (trigger.risk.samples) serve the handover"
        return out

    def override(self, overrides: Mapping[str, Any]) -> SharedAutonomyConfig:
        """A copy with the dotted fields of ``overrides`` replaced, e.g. ``{"authority.rho_min": 0.2}``."""
        return configuration.with_overrides(self, overrides)

    def to_dict(self) -> dict[str, Any]:
        """The resolved tree as plain values (what a run writes as ``config.json``)."""
        return configuration.to_dict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> SharedAutonomyConfig:
        """A config from a (partial) nested mapping, e.g. a run's ``config.json``; omitted fields are shipped."""
        return configuration.from_dict(cls, data)
