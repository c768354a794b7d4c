"""SharedAutonomyController: the Diffusion-SAFE decision loop without Gymnasium (paper Sec. II-A, II-E).

```python
ctrl = SharedAutonomyController(evaluator, copilot, dynamics)     # or SharedAutonomyController.default()
ctrl.reset(certificate=V, seed=0)                                 # at the start of a drive
while driving:
    decision = ctrl.step(observation, human_action)               # {"image", "state"}, [steer, longitudinal]
    robot.apply(decision.action)                                  # decision.assist.phase, .rho, .risk, .plan
```

Every ``t_exec`` steps (a replanning instant) the controller

1. samples ``N`` human-intent plans from the evaluator on its windows (Eq. 1, 8), when the trigger or
   the handover needs them;
2. asks the trigger for a verdict (Eq. 3-4 for the paper's, :mod:`dsafe_agents.trigger`) and, while the human
   drives, reads the alert from the samples (:mod:`dsafe_agents.alert`; it changes no action);
3. advances the authority schedule (the ρ ramp and hand-back, :mod:`~dsafe_agents.controller.authority`);
4. while assistance is active, plans with the safety-guided copilot from the partially noised human plan
   (Eq. 12-13, Alg. 1), keeping a plan that passes the horizon certificate
   (:mod:`~dsafe_agents.controller.selection`).

Between replans it executes the current plan's next action. The method (:mod:`~dsafe_agents.controller.methods`)
decides the schedule, the ρ of the copilot's plans and how the executed action is made.

A model failure (an exception or a non-finite plan) never reaches the actuators: the controller
continues the last finite copilot plan, or brakes straight when there is none, and says so in
``decision.assist.fallback``. Every action is clipped into ``[-1, 1]²``.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
import torch

from dsafe_agents.alert import AlertMonitor, failure_forecast
from dsafe_agents.controller.config import SharedAutonomyConfig
from dsafe_agents.controller.history import ObservationHistory
from dsafe_agents.controller.methods import make_method
from dsafe_agents.controller.selection import CertifiedPlan, PlanRequest, certified_plan, human_reference, shifted
from dsafe_agents.devices import resolve_device
from dsafe_agents.policy import own_chain
from dsafe_agents.risk import ReplanContext, RiskAssessment
from dsafe_agents.trigger import Situation
from dsafe_env.certificate import warm_up_kernels as warm_up_certificate
from dsafe_env.kinematics import warm_up_kernels as warm_up_rollout
from dsafe_env.validation import check_action

BRAKE_STRAIGHT = np.array([0.0, -1.0], dtype=np.float32)
SEED_STRIDE = 7919  # a prime: episode seed s and config seed c give the generator seed s + 7919 (c + 1)
ALERT_STREAM = 104_729  # the alert's generator is seeded this far (a prime) from the decision's


@dataclass(frozen=True)
class AssistInfo:
    """What the shared-autonomy loop is doing at one step: ``Decision.assist``; ``info["assist"]`` is
    :meth:`to_dict`.

    Attributes:
        active: the copilot holds some authority (any phase but ``human``).
        phase: the authority schedule's phase (:mod:`~dsafe_agents.controller.authority`).
        rho: the forward-diffusion ratio of the ramp, in [0, 1].
        risk: the trigger's last score, in [0, 1].
        triggered: assistance started at this step.
        plan: the copilot plan ``(t_pred, 2)`` being executed (None while the human drives).
        human_plan: the human plan handed over (None when none was drawn).
        plan_certificate: the kept plan's horizon certificate (Eq. 3, world units; None: no plan).
        plan_rho: the ρ the kept plan was partially diffused from (None: no plan).
        fallback: why a model failure was bypassed at this step (None: no failure).
        alert: the raised alert, ``{"probability", "time_to_failure_s"}`` (None: none is raised;
            :mod:`dsafe_agents.alert`).
        alert_probability: the alert's failure probability at the last replan (None: not computed, e.g. while
            the copilot holds the car).
    """

    active: bool
    phase: str
    rho: float
    risk: float
    triggered: bool
    plan: np.ndarray | None
    human_plan: np.ndarray | None
    plan_certificate: float | None
    plan_rho: float | None
    fallback: str | None
    alert: dict[str, float] | None = None
    alert_probability: float | None = None

    def __getitem__(self, name: str) -> Any:
        """``assist["alert"]`` reads the field as ``info["assist"]["alert"]`` does."""
        return getattr(self, name)

    def to_dict(self) -> dict[str, Any]:
        """The fields by name, as ``info["assist"]`` holds them."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass
class Decision:
    """One step's decision: the action to execute and what the shared-autonomy loop did (:class:`AssistInfo`)."""

    action: np.ndarray
    human_action: np.ndarray
    assist: AssistInfo


class SharedAutonomyController:
    """The shared-autonomy loop around a human (module docstring).

    Args:
        evaluator: human-intent model with ``sample(obs_window, action_window, n, generator, sampler=...)``.
        copilot: the diffusion copilot (``encode_condition``, ``denoise``, ...).
        dynamics: the surrogate ``F_hat`` (``rollout``).
        config: :class:`SharedAutonomyConfig` (default: the shipped one).
    """

    def __init__(self, evaluator: Any, copilot: Any, dynamics: Any, config: SharedAutonomyConfig | None = None,
                 ) -> None:
        cfg = self.config = config or SharedAutonomyConfig()
        self.evaluator, self.copilot, self.dynamics = evaluator, copilot, dynamics
        if cfg.t_exec > int(copilot.config.t_pred):
            raise ValueError(f"t_exec={cfg.t_exec} exceeds the copilot's plan horizon t_pred={copilot.config.t_pred}")
        self.method = make_method(cfg.method)
        self.trigger = cfg.trigger.build(cfg.margin)
        self.trigger.check_models(evaluator)
        self.alerts = AlertMonitor(cfg.alert)
        self.authority = self.method.schedule(cfg.authority, cfg.t_exec)
        self.guidance = self.method.guidance(cfg.guidance)
        self.selection = self.method.selection(cfg.selection)
        self.sampler = cfg.sampler.build()
        self.samplers = {role: own_chain(model) or self.sampler for role, model in
                         (("evaluator", evaluator), ("copilot", copilot))}
        self.history = ObservationHistory([evaluator, copilot])
        self._recoveries = cfg.trigger.recovery.manoeuvres() if self.selection.recovery else None
        self._generator = torch.Generator()
        self._alert_generator = torch.Generator()  # the alert's own draws leave the copilot's stream as it was
        self.fallbacks = 0
        self.place_networks(cfg.runtime.device)
        self.set_backend(cfg.runtime.backend)
        warm_up_rollout()  # the compiled F_hat and certificate loops, before the first decision
        warm_up_certificate()
        self.certificate: Any = None
        self._reset_state()

    @classmethod
    def default(cls, config: SharedAutonomyConfig | None = None) -> SharedAutonomyController:
        """A controller with the shipped evaluator, copilot and surrogate (the ``models`` section names which)."""
        config = config or SharedAutonomyConfig()
        return cls(*config.models.load(), config=config)

    def place_networks(self, device: str) -> None:
        """Run the models' networks on ``device`` (``runtime.device``: cpu, auto, cuda, cuda:N); the rest of a
        decision stays on the CPU. Models without ``place_networks`` are left where they are.

        Raises:
            ValueError: a bad setting, or a GPU that torch does not see.
        """
        target = resolve_device(device, "runtime.device")
        for model in (self.evaluator, self.copilot):
            if hasattr(model, "place_networks"):
                model.place_networks(target)

    def set_backend(self, backend: str) -> None:
        """Run the models' U-Nets eagerly, through jit traces or through onnxruntime (``runtime.backend``,
        ``DiffusionPolicy.enable_jit``).

        Past ``eager``, the shapes the replans use (the evaluator's samples: the trigger's N, or
        ``selection.intent_samples`` when the trigger draws none, and the alert's; the copilot's candidates) are traced
        now: the first handover is when a traced call's start-up cost would hurt. Models without jit support
        are left alone.
        """
        with torch_threads(self.config.runtime.threads):  # an onnxruntime session takes the decision's threads
            intents = {self.config.trigger.samples or self.selection.intent_samples, self._alert_samples()} - {0}
            for model, batches in ((self.evaluator, intents), (self.copilot, {self.selection.candidates})):
                if hasattr(model, "enable_jit"):
                    model.enable_jit(backend != "eager", onnx=backend == "onnx")
                for batch in batches if hasattr(model, "warm_up_jit") else ():
                    model.warm_up_jit(batch)

    # ------------------------------------------------------------------ state
    def _reset_state(self) -> None:
        self.history.reset()
        self.trigger.reset()
        self.authority.reset()
        self.alerts.reset()
        self._t = 0
        self._plan: np.ndarray | None = None
        self._plan_step = 0
        self._last_safe_plan: np.ndarray | None = None
        self._human_plan: np.ndarray | None = None
        self._kept: CertifiedPlan | None = None
        self._risk = 0.0
        self._prev_executed: np.ndarray | None = None
        self._takeover_requested = False
        self.last_assessment: RiskAssessment | None = None

    def reset(self, *, certificate: Any, seed: int | None = None) -> None:
        """Start a drive on the map whose safety certificate is ``certificate`` (``value_torch``).

        ``seed`` seeds the decision's random draws (default: ``config.seed``).
        """
        if not hasattr(certificate, "value_torch"):
            raise TypeError(f"certificate must be a safety certificate with value_torch(), got "
                            f"{type(certificate).__name__}")
        cfg = self.config
        generator_seed = cfg.seed if seed is None else int(seed) + SEED_STRIDE * (cfg.seed + 1)
        self._generator.manual_seed(generator_seed)
        self._alert_generator.manual_seed(generator_seed + ALERT_STREAM)
        self.certificate = certificate
        self._reset_state()

    @property
    def phase(self) -> str:
        return self.authority.phase

    @property
    def rho(self) -> float:
        return self.authority.rho

    @property
    def risk(self) -> float:
        return self._risk

    def observe(self, observation: dict[str, np.ndarray]) -> None:
        """Record the observation ``{"image", "state"}`` the next decision is made on."""
        self.history.record_observation(observation)

    def step(self, observation: dict[str, np.ndarray], human_action: Any) -> Decision:
        """Record ``observation`` and decide on ``human_action``: :meth:`observe` then :meth:`decide`."""
        self.observe(observation)
        return self.decide(human_action)

    def request_takeover(self) -> None:
        """Start assistance at the next replanning instant, whatever the trigger says (ignored while assisting)."""
        self._takeover_requested = True

    def decide(self, human_action: Any) -> Decision:
        """The action to execute now, given the human's command and the observations recorded so far."""
        if self.certificate is None or not self.history.states:
            raise RuntimeError("SharedAutonomyController: call reset() and observe() before deciding")
        a_h = check_action(human_action, "human action").astype(np.float32)
        if not self.history.actions:
            self.history.record_action(a_h)  # pad the history before the first action with the first action
        triggered, fallback = False, None
        if self._t % self.config.t_exec == 0:
            with torch_threads(self.config.runtime.threads):
                triggered, fallback = self._replan(a_h)
        executed, fb = self._executed_action(a_h)
        fallback = "; ".join(m for m in (fallback, fb) if m) or None
        executed = np.clip(executed, -1.0, 1.0).astype(np.float32)
        self._t += 1
        self._plan_step += 1
        self.history.record_action(a_h)
        self._prev_executed = executed
        return Decision(executed, a_h, self.assist_info(triggered, fallback))

    # -------------------------------------------------------------- the loop
    def _replan(self, a_h: np.ndarray) -> tuple[bool, str | None]:
        """Trigger verdict, authority update and, while active, a new copilot plan."""
        fallback, intent, context = None, None, None
        try:
            context = self._context()
            if self.trigger.needs_intent:
                intent = self._sample_intent(a_h, self.config.trigger.samples)
            fire = self._assess(context, a_h, intent)
        except Exception as e:  # a model failure must never stop the car safely being driven
            fallback = f"evaluator: {type(e).__name__}: {e}"
            fire = self.phase != "human"  # keep the current phase; do not trigger on a failure
        else:
            try:  # the alert is the driver's: its failure leaves the trigger's verdict as it is
                self._read_alert(context, intent)
            except Exception as e:
                self.alerts.reset()
                fallback = f"alert: {type(e).__name__}: {e}"
        if self._takeover_requested:
            fire, self._takeover_requested = True, False
        triggered = self.authority.update(fire, self._risk)
        if self.phase == "human":
            self._plan = self._kept = None
            return triggered, fallback
        try:
            if intent is None and self.method.plan_rho(self.rho) < 1.0:
                self._sample_intent(a_h, self.selection.intent_samples)  # the human plan to partially diffuse
            self._plan = self._copilot_plan(context or self._context())
            self._plan_step = 0
            self._last_safe_plan = self._plan
        except Exception as e:
            fallback = fallback or f"copilot: {type(e).__name__}: {e}"
            self._plan = None
        return triggered, fallback

    def _alert_samples(self) -> int:
        """Evaluator samples the alert draws per replan beyond the trigger's (0: it reads the trigger's or none)."""
        alert = self.config.alert
        return alert.samples if alert.enabled and alert.samples != self.config.trigger.samples else 0

    def _read_alert(self, context: ReplanContext, intent: torch.Tensor | None) -> None:
        """While the human drives, the alert from this replan's samples (the trigger's when it drew as many)."""
        alert = self.config.alert
        if not alert.enabled or self.phase != "human":
            self.alerts.reset()
            return
        if intent is None or len(intent) != alert.samples:
            intent = self._draw_intent(alert.samples, self._alert_generator)
        self.alerts.update(*failure_forecast(intent, context, horizon=alert.horizon, depth=alert.depth))

    def _sample_intent(self, a_h: np.ndarray, n: int) -> torch.Tensor:
        """``n`` human-intent plans of the evaluator (Eq. 1); the one closest to the command becomes the human plan."""
        plans = self._draw_intent(n, self._generator)
        self._human_plan = human_reference(plans, a_h, self.config.selection)
        return plans

    def _draw_intent(self, n: int, generator: torch.Generator) -> torch.Tensor:
        """``n`` human-intent plans ``(n, t_pred, 2)`` of the evaluator on the current windows (Eq. 1)."""
        w, acts = self.history.window(self.evaluator, with_actions=True)
        plans = self.evaluator.sample(w, acts, n=n, generator=generator, sampler=self.samplers["evaluator"])
        plans = torch.as_tensor(plans, dtype=torch.float32)
        if not torch.isfinite(plans).all():
            raise FloatingPointError("evaluator returned non-finite plans")
        return plans

    def _assess(self, context: ReplanContext, a_h: np.ndarray, intent: torch.Tensor | None) -> bool:
        """The trigger's verdict on this replan (its score is kept for the hand-back and reported)."""
        result = self.trigger.assess(Situation(self._t, context, a_h, intent, assisting=self.phase != "human"))
        self.last_assessment = result.assessment
        self._risk = result.score
        return result.fire

    def _context(self) -> ReplanContext:
        """This replan's :class:`ReplanContext`: what the trigger's check and the copilot's plan both read."""
        states, rec = self.history.states, self.config.trigger.recovery
        state, prev_state = self.history.state, (states[-2] if len(states) > 1 else None)
        check = rec.check_dynamics(self.dynamics, self.certificate, state, prev_state)
        return ReplanContext(state, self.certificate, self.dynamics, self._prev_executed, check)

    def _copilot_plan(self, context: ReplanContext) -> np.ndarray:
        rho = self.method.plan_rho(self.rho)
        w, _ = self.history.window(self.copilot, with_actions=False)
        sel, rec = self.selection, self.config.trigger.recovery
        request = PlanRequest(
            self.copilot, w, context, rho, None if rho >= 1.0 else torch.as_tensor(self._human_plan),
            self.guidance, self.samplers["copilot"], sel, self.config.margin, recoveries=self._recoveries,
            generator=self._generator, substeps=rec.substeps, pull_away=rec.pull_away, steer_rate=rec.steer_rate,
            previous=None if self._kept is None or self._plan is None else shifted(self._kept, self._plan_step),
        )
        self._kept = certified_plan(request)  # never keeps a non-finite plan (raises when every candidate is one)
        if sel.escalate:
            self.authority.raise_to(self._kept.rho)
        return self._kept.plan.numpy()

    def _executed_action(self, a_h: np.ndarray) -> tuple[np.ndarray, str | None]:
        if self.phase == "human":
            return a_h, None
        plan, step, fallback = self._plan, self._plan_step, None
        if plan is None or step >= len(plan):
            fallback = "continuing the last finite copilot plan"
            plan, step = self._last_safe_plan, self._plan_step
            if plan is None or step >= len(plan):
                self.fallbacks += 1
                return BRAKE_STRAIGHT.copy(), "braking straight: no finite copilot plan"
            self.fallbacks += 1
        return self.method.execute(a_h, plan[step], self.rho), fallback

    def assist_info(self, triggered: bool = False, fallback: str | None = None) -> AssistInfo:
        """What the loop is doing now (``Decision.assist``)."""
        return AssistInfo(
            active=self.phase != "human",
            phase=self.phase,
            rho=float(self.rho),
            risk=float(self._risk),
            triggered=bool(triggered),
            plan=None if self._plan is None else self._plan.copy(),
            human_plan=None if self._human_plan is None else self._human_plan.copy(),
            plan_certificate=None if self._kept is None else self._kept.certificate,
            plan_rho=None if self._kept is None else self._kept.rho,
            fallback=fallback,
            alert=None if self.alerts.alert is None else self.alerts.alert.to_dict(),
            alert_probability=self.alerts.probability,
        )

    def context(self) -> dict[str, Any]:
        """What the next replan would see: state, the models' windows, the last human plan, the last action.

        For analyses that re-plan from a recorded situation (e.g. the ρ sweeps of the benchmark).
        """
        ev_w, ev_a = self.history.window(self.evaluator, with_actions=True)
        cp_w, _ = self.history.window(self.copilot, with_actions=False)
        return {
            "state": self.history.state.copy(),
            "evaluator_window": ev_w,
            "action_window": ev_a,
            "copilot_window": cp_w,
            "human_plan": None if self._human_plan is None else self._human_plan.copy(),
            "prev_action": None if self._prev_executed is None else self._prev_executed.copy(),
        }


@contextmanager
def torch_threads(n: int | None) -> Iterator[None]:
    """Run the block on ``n`` torch threads and restore torch's setting after it (``None``: leave it alone)."""
    before = torch.get_num_threads()
    if n is None or n == before:
        yield
        return
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)
