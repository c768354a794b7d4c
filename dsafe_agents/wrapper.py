"""SharedAutonomyWrapper: any agent or script becomes the "human" of Diffusion-SAFE (Sec. II-A, II-E).

```python
env = SharedAutonomyWrapper(gym.make("DSafeCarRacing-v0"))     # the package's default models
obs, info = env.reset(seed=0)
obs, reward, terminated, truncated, info = env.step(human_action)
info["executed_action"], info["assist"]["phase"], info["assist"]["rho"]
```

Every ``t_exec`` steps (a replanning instant) the wrapper samples ``N``
human-intent plans from the evaluator (Eq. 1, 8), scores the risk (Eq. 3-4)
and, while assistance is active, plans with the safety-guided copilot from
the partially noised human plan (Eq. 12-13, Alg. 1). Between replans it
executes the current plan's next action. Phases:

* ``human``: the human's action is executed; a risk score above ``η``
  triggers assistance.
* ``handover``: ρ ramps linearly from ``ρ_min`` to 1 over ``ramp_replans``
  replans; the executed action is the copilot plan's (never a mix of the two).
  The handover window of the metrics ends when ρ reaches 1.
* ``copilot``: ρ = 1, the guided copilot drives.
* ``handback``: after the risk has stayed below ``release_threshold`` for
  ``release_time`` seconds, control returns to the human by the reverse ramp
  of ρ (default; ``handback="instant"`` gives it back at once). The reverse
  ramp is the default for the reason the paper gives for the forward one: a
  jump from copilot to human commands is the same abrupt transition that
  hard switching is penalised for, and partial diffusion with falling ρ hands
  authority back through plans that move towards the human's intent.

Methods (``method=``): ``diffusion_safe`` (the paper), ``no_guidance``
(λ0 = 0), ``hard_switch`` (ρ jumps 0 → 1, and the first copilot plan is chosen
without regard to the human's last action: ``plan_continuity`` applies only
between the copilot's own plans), ``simple_blend``
(``a = k a^H + (1 - k) a^C`` with ``k = 1 - ρ`` falling over the same window,
the action-level mixing of Sec. IV-C), ``human_only`` (risk is still scored
and logged, nothing is changed) and ``copilot_only`` (the guided copilot
drives from the first step).

A model failure (an exception or a non-finite plan) never reaches the env:
the wrapper continues the last finite copilot plan, or brakes straight when
there is none, and says so in ``info["assist"]["fallback"]``. Every emitted
action is clipped into the action space.
"""

from __future__ import annotations

from collections import deque
from dataclasses import asdict, dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from dsafe_agents.defaults import DEFAULTS_DIR
from dsafe_agents.diffusion.strided import sample_policy
from dsafe_agents.guidance import GuidanceConfig
from dsafe_agents.handover import MAX_LEVELS, CertifiedPlan, certified_plan
from dsafe_agents.risk import RiskAssessment, RiskConfig, assess_risk
from dsafe_env.kinematics import CONTROL_PERIOD
from dsafe_env.validation import check_action

METHODS = ("diffusion_safe", "no_guidance", "hard_switch", "simple_blend", "human_only", "copilot_only")
PHASES = ("human", "handover", "copilot", "handback")
BRAKE_STRAIGHT = np.array([0.0, -1.0], dtype=np.float32)
HANDOVER_SMOOTHNESS = 0.15  # the wrapper's default GuidanceConfig.smoothness (docs/results.md, eighth session)


@dataclass
class SharedAutonomyConfig:
    """Settings of the shared-autonomy loop; the paper's values where it gives them (Sec. II-E, II-G).

    Attributes:
        method: one of ``METHODS`` (see the module docstring).
        risk_threshold: η in (0, 1): assistance triggers when the risk score exceeds it (paper 0.5).
            The trigger defaults (η, ``risk_horizon``, ``trigger_replans``, ``warmup_steps``) are the ones
            ``dsafe calibrate-trigger`` chose for the shipped models (``dsafe_agents/defaults/trigger.json``,
            the validation drives of ``dsafe pipeline --out runs/v4``; ``docs/guidance.md``): η = 0.7 over 5
            steps (0.5 s) with a 1.5-unit margin and the inaction check, on the first risky replan, no
            warm-up. It announced all 8 validation failures at least 0.3 s ahead, but it also fires on 45
            of 52 safe drives; no setting measured does both.
        risk_margin: a human-intent plan counts as unsafe when its rollout comes within this many world
            units of the safe set's boundary (>= 0; the paper 0; calibrated default 1.5; ``RiskConfig.margin``).
        risk_inaction: also score the human's current command held over the risk horizon; if that leaves
            the safe set, the risk is 1 (beyond the paper; calibrated default on; ``RiskConfig.inaction``).
        num_samples: N evaluator samples per risk assessment (paper 15).
        risk_horizon: steps of each human-intent plan the risk score checks (``None``: all t_pred = 30, the
            paper). Default 5 (calibrated, see ``risk_threshold``).
        rho_min: ρ at the first assisted replan, in [0, 1] (paper 0.3, Fig. 5b).
        ramp_replans: replans over which ρ rises from ρ_min to 1 (>= 1; 1 = straight to 1). With
            ``t_exec = 1`` the default 7 gives a 0.7 s handover, as in the paper's Fig. 6 (2.1 s → 2.9 s).
        t_exec: steps executed between two replanning instants (>= 1, at most the copilot's t_pred). Default
            1, a replan at every 10 Hz step: the trigger and the copilot react 0.1 s sooner than with 2, which
            mattered because most failures give about half a second of warning (``docs/results.md``).
        guidance: the copilot's safety guidance (λ0 = 0.2, Eq. 5 cost, gradient normalised per plan: the
            literal Eq. 12 step on this certificate's units drove plans off the road, see ``docs/guidance.md``),
            plus a smoothness term (``GuidanceConfig.smoothness`` = 0.15, beyond the paper): each reverse step also
            descends the plan's squared action steps, the first one from the action executed last (not at a
            ``hard_switch``'s switch). Without it the copilot replans at every step into plans as jerky as its
            demonstrations; on development seeds 60000+ it took diffusion_safe's handover jerk 0.193 → 0.136
            and hard_switch's 0.217 → 0.165 at the same success (``docs/results.md``). ``no_guidance`` forces
            λ0 = 0 and smoothness 0: the copilot's prior alone.
        sampler_steps: reverse steps per plan: ``None`` is the full K-step DDPM chain of the paper, an
            int the strided DDIM faster path (``benchmarks/replan_latency.py``). Default 10: every shipped
            figure (calibration, benchmark, demo) was measured with it, and the full chain costs about 5x
            more per replan (613 ms against 117 ms per assisted step on the project's 2-core machine).
        trigger_replans: consecutive replans whose risk exceeds η before assistance starts (>= 1; the
            paper and the calibrated default: 1); more filters out one-off spikes of the N-sample estimate.
        warmup_steps: no trigger during the first steps of an episode, while the windows are still
            padded with the first frame (>= 0; the paper and the calibrated default: 0).
        auto_trigger: start assistance when the risk score says so (the paper). ``False`` leaves it to
            :meth:`SharedAutonomyWrapper.request_takeover` alone (a driver's "help" button, or a benchmark
            that hands over at chosen moments); risk is still scored and logged.
        anchor_human_plan: shift the human-intent plan handed over (the evaluator sample closest to the
            human's command) so that it starts at the command the human gives now, the shift fading over
            ``2 t_exec`` steps. The evaluator predicts this step's action too, but the wrapper observes it;
            ``False`` hands over the sample as is (the paper).
        plan_candidates: guided copilot plans drawn per replan, of which the one that passes the horizon
            certificate (Eq. 3, through ``F_hat``) is kept (beyond the paper, ``handover.certified_plan``;
            >= 1; 1 is the paper's single sample). ``no_guidance`` always draws one: it uses the certificate
            nowhere.
        escalate_rho: while ρ < 1 (``diffusion_safe``), when no candidate partially diffused at the ramp's ρ
            passes the certificate, try ρ halfway to 1, then ρ = 1; the ramp's ρ then rises to the level
            used, never falls back (beyond the paper; ``False``: the ramp alone sets ρ).
        certificate_margin: world units by which a candidate's rollout must stay inside the safe set to pass
            (>= 0). Default 1: F̂ is off by 2.7 units on average after 1.5 s (``docs/guidance.md``), and
            with more candidates the choice closest to the human plan would otherwise favour plans that
            pass only by F̂'s error (16 candidates at margin 0 did worse than 8, ``docs/results.md``).
        plan_continuity: weight, in the choice among safe candidates, of the distance from a candidate's first
            action to the action executed last (>= 0; 0: closeness to the human plan alone). Replanning at every
            step otherwise jumps between equally safe samples, which is the jerk of Eq. 15. ``hard_switch`` skips it
            at the switch itself (the human's last action is what a hard switch ignores). Default 3, chosen
            with ``anchor_fade`` on development seeds 60000+ (``docs/results.md``).
        plan_choice_decay: in (0, 1]: step ``k`` of a candidate's distance to the human plan (or the ongoing
            plan) counts with weight ``plan_choice_decay ** k`` in the choice (1: the mean over the plan).
        anchor_fade: steps over which ``anchor_human_plan``'s shift fades (>= 1; ``None``: ``2 t_exec``).
            Default 5: the human's next commands stay close to the current one for about half a second; on the
            development seeds 5 steps with ``plan_continuity = 3`` took diffusion_safe's jerk 0.090 → 0.085 and
            fidelity −0.279 → −0.266 at the same success (``docs/results.md``).
        human_fallback: ``diffusion_safe``: when no copilot candidate passes the certificate at any ρ, the
            human-intent plan itself (ρ = 0) is scored as well and kept if it is safer than every candidate
            (beyond the paper; ``handover.certified_plan``'s ``fallback``): the copilot does not override a
            human whose plan the certificate rates safer than anything the copilot found. Off by default: on the
            development seeds it raised fidelity (−0.266 → −0.248) but also jerk (0.085 → 0.099), switching
            between copilot and human plans, with the same outcomes (``docs/results.md``).
        coherent_noise: draw the copilot's starting noise once per assistance and shift it by ``t_exec`` steps
            at each replan (fresh noise for the steps that enter the horizon), so that candidate ``i`` of one
            replan and of the next start from the same noise for the same future steps (beyond the paper).
            Off by default: on development seeds 60000+ it took diffusion_safe's jerk 0.136 → 0.129 and
            fidelity −0.429 → −0.446, the hard switch's jerk unchanged (``docs/guidance.md``), not enough
            to rerun the benchmark for.
        release_threshold: the risk score under which the copilot may hand control back, in [0, 1).
        release_time: seconds the risk must stay under ``release_threshold`` before handing back (> 0);
            ``None`` never hands back (the paper stops at full takeover).
        handback: ``"ramp"`` (ρ falls back to 0 over ``ramp_replans`` replans) or ``"instant"``.
        jit: run the evaluator's and the copilot's U-Nets through :mod:`torch.jit` traces at inference
            (``DiffusionPolicy.enable_jit``; the wrapper sets it on the models it is given). The same numbers
            as eager mode, less Python overhead per network call (``benchmarks/wrapper_step.py --peer eager``).
        seed: seed of the wrapper's sampling generator when ``reset`` gets no seed.
    """

    method: str = "diffusion_safe"
    risk_threshold: float = 0.7
    risk_margin: float = 1.5
    risk_inaction: bool = True
    num_samples: int = 15
    risk_horizon: int | None = 5
    rho_min: float = 0.3
    ramp_replans: int = 7
    t_exec: int = 1
    guidance: GuidanceConfig = field(default_factory=lambda: GuidanceConfig(smoothness=HANDOVER_SMOOTHNESS))
    sampler_steps: int | None = 10
    trigger_replans: int = 1
    warmup_steps: int = 0
    auto_trigger: bool = True
    anchor_human_plan: bool = True
    plan_candidates: int = 8
    escalate_rho: bool = True
    certificate_margin: float = 1.0
    plan_continuity: float = 3.0
    plan_choice_decay: float = 1.0
    anchor_fade: int | None = 5
    human_fallback: bool = False
    coherent_noise: bool = False
    release_threshold: float = 0.1
    release_time: float | None = 2.0
    handback: str = "ramp"
    jit: bool = True
    seed: int = 0

    def __post_init__(self) -> None:
        if isinstance(self.guidance, dict):
            self.guidance = GuidanceConfig(**self.guidance)
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        _ = self.risk  # validates N, η, the horizon and the margin
        if not 0.0 <= self.rho_min <= 1.0:
            raise ValueError(f"rho_min must be in [0, 1], got {self.rho_min!r}")
        if isinstance(self.warmup_steps, bool) or int(self.warmup_steps) != self.warmup_steps or self.warmup_steps < 0:
            raise ValueError(f"warmup_steps must be an integer >= 0, got {self.warmup_steps!r}")
        if not self.certificate_margin >= 0:
            raise ValueError(f"certificate_margin must be >= 0 world units, got {self.certificate_margin!r}")
        if not self.plan_continuity >= 0:
            raise ValueError(f"plan_continuity must be >= 0, got {self.plan_continuity!r}")
        if not 0 < self.plan_choice_decay <= 1:
            raise ValueError(f"plan_choice_decay must be in (0, 1], got {self.plan_choice_decay!r}")
        fade = self.anchor_fade
        if fade is not None and (isinstance(fade, bool) or int(fade) != fade or fade < 1):
            raise ValueError(f"anchor_fade must be None or an integer >= 1, got {self.anchor_fade!r}")
        for name in ("ramp_replans", "t_exec", "trigger_replans", "plan_candidates"):
            v = getattr(self, name)
            if isinstance(v, bool) or int(v) != v or v < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        if self.sampler_steps is not None and (int(self.sampler_steps) != self.sampler_steps or self.sampler_steps < 1):
            raise ValueError(f"sampler_steps must be None or an integer >= 1, got {self.sampler_steps!r}")
        if not 0.0 <= self.release_threshold < 1.0:
            raise ValueError(f"release_threshold must be in [0, 1), got {self.release_threshold!r}")
        if self.release_time is not None and not self.release_time > 0:
            raise ValueError(f"release_time must be None or > 0 seconds, got {self.release_time!r}")
        if self.handback not in ("ramp", "instant"):
            raise ValueError(f"handback must be 'ramp' or 'instant', got {self.handback!r}")

    @property
    def risk(self) -> RiskConfig:
        return RiskConfig(self.num_samples, self.risk_threshold, self.risk_horizon, self.risk_margin,
                          self.risk_inaction)

    @property
    def effective_guidance(self) -> GuidanceConfig:
        """The guidance actually used: λ0 = 0 for ``no_guidance``."""
        if self.method == "no_guidance":
            return GuidanceConfig(**{**asdict(self.guidance), "scale": 0.0, "smoothness": 0.0})
        return self.guidance

    @property
    def effective_candidates(self) -> int:
        """Copilot candidates actually drawn per replan: one for ``no_guidance`` (no certificate at all)."""
        return 1 if self.method == "no_guidance" else self.plan_candidates

    @property
    def escalates(self) -> bool:
        """Whether the certificate may raise ρ above the ramp: ``escalate_rho``, for ``diffusion_safe`` only."""
        return self.escalate_rho and self.method == "diffusion_safe"

    @property
    def falls_back(self) -> bool:
        """Whether a copilot with no safe plan may keep the human's: ``human_fallback``, for ``diffusion_safe`` only."""
        return self.human_fallback and self.method == "diffusion_safe"

    def choice_continuity(self, switching: bool) -> float:
        """``plan_continuity`` in the plan choice; 0 at a ``hard_switch``'s switch, which ignores the human.

        ``switching``: no copilot plan is being executed, so the last executed action was the human's.
        """
        return 0.0 if switching and self.method == "hard_switch" else self.plan_continuity

    @property
    def effective_anchor_fade(self) -> int:
        """Steps over which the anchoring of the human plan fades: ``anchor_fade``, or ``2 t_exec`` when None."""
        return 2 * self.t_exec if self.anchor_fade is None else int(self.anchor_fade)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def anchor_plan(plan: np.ndarray, action: np.ndarray, fade: int) -> np.ndarray:
    """``plan`` ``(T, 2)`` shifted to start at ``action``; the shift falls linearly to 0 over ``fade`` steps."""
    w = np.clip(1.0 - np.arange(len(plan)) / max(fade, 1), 0.0, 1.0)[:, None]
    return np.clip(plan + w * (np.asarray(action) - plan[0]), -1.0, 1.0).astype(plan.dtype)


def load_default_models():
    """The shipped evaluator, copilot and dynamics surrogate (package data ``dsafe_agents/defaults``)."""
    from dsafe_agents.copilot import Copilot
    from dsafe_agents.dynamics import BicycleModel
    from dsafe_agents.evaluator import Evaluator

    ev, cp = DEFAULTS_DIR / "evaluator.pt", DEFAULTS_DIR / "copilot.pt"
    if not (ev.exists() and cp.exists()):
        raise FileNotFoundError(
            f"no shipped default models in {DEFAULTS_DIR}: pass trained ones, e.g. "
            "SharedAutonomyWrapper(env, evaluator=Evaluator.load(path), copilot=Copilot.load(path)), "
            "after `dsafe train evaluator|copilot --data ... --out ...`"
        )
    return Evaluator.load(ev), Copilot.load(cp), BicycleModel.default()


class SharedAutonomyWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Diffusion-SAFE shared autonomy around an env with the DSafeCarRacing contract (see module docstring).

    Args:
        env: the env (``gym.make("DSafeCarRacing-v0")`` or ``DSafeMapTrack-v0``).
        evaluator: human-intent model with ``sample(obs_window, action_window, n, generator)``; default shipped.
        copilot: the diffusion copilot (``encode_condition``, ``denoise``, ...); default shipped.
        dynamics: the surrogate ``F_hat`` (``rollout``); default the shipped fitted one.
        method: shortcut for ``config.method``.
        config: :class:`SharedAutonomyConfig`.
    """

    def __init__(
        self,
        env: gym.Env,
        evaluator: Any = None,
        copilot: Any = None,
        dynamics: Any = None,
        method: str | None = None,
        config: SharedAutonomyConfig | None = None,
    ) -> None:
        gym.utils.RecordConstructorArgs.__init__(
            self, evaluator=evaluator, copilot=copilot, dynamics=dynamics, method=method, config=config
        )
        gym.Wrapper.__init__(self, env)
        cfg = config or SharedAutonomyConfig()
        if method is not None:
            cfg = SharedAutonomyConfig(**{**asdict(cfg), "method": method})
        self.config = cfg
        if evaluator is None or copilot is None:
            d_ev, d_cp, d_dyn = load_default_models()
            evaluator = evaluator if evaluator is not None else d_ev
            copilot = copilot if copilot is not None else d_cp
            dynamics = dynamics if dynamics is not None else d_dyn
        if dynamics is None:
            from dsafe_agents.dynamics import BicycleModel

            dynamics = BicycleModel.default()
        self.evaluator, self.copilot, self.dynamics = evaluator, copilot, dynamics
        self.set_jit(cfg.jit)
        if cfg.t_exec > int(copilot.config.t_pred):
            raise ValueError(f"t_exec={cfg.t_exec} exceeds the copilot's plan horizon t_pred={copilot.config.t_pred}")
        self._history = max(int(evaluator.config.t_obs), int(copilot.config.t_obs))
        self._generator = torch.Generator()
        self.fallbacks = 0
        self._reset_state()

    def set_jit(self, enabled: bool) -> None:
        """Run the models' U-Nets through jit traces (``DiffusionPolicy.enable_jit``) or eagerly; when enabled,
        trace now the shapes the replans use (N evaluator samples, the copilot's candidates), since the first
        handover is when a traced call's start-up cost would hurt. Models without jit support are left alone."""
        cfg = self.config
        for model, batch in ((self.evaluator, cfg.num_samples), (self.copilot, cfg.effective_candidates)):
            if hasattr(model, "enable_jit"):
                model.enable_jit(enabled)
            if hasattr(model, "warm_up_jit"):
                model.warm_up_jit(batch)

    # ------------------------------------------------------------------ state
    def _reset_state(self) -> None:
        self._states: deque[np.ndarray] = deque(maxlen=self._history)
        self._latents: dict[int, deque[np.ndarray]] = {}
        self._actions: deque[np.ndarray] = deque(maxlen=self._history)
        self._obs: dict[str, np.ndarray] | None = None
        self._t = 0
        self.phase = "human"
        self.rho = 0.0
        self._ramp_index = 0
        self._calm_steps = 0
        self._plan: np.ndarray | None = None
        self._plan_step = 0
        self._last_safe_plan: np.ndarray | None = None
        self._last_safe_step = 0
        self._human_plan: np.ndarray | None = None
        self._noise_bank: torch.Tensor | None = None
        self._kept: CertifiedPlan | None = None  # the last certified copilot plan (its ρ and certificate)
        self._risk = 0.0
        self._prev_executed: np.ndarray | None = None
        self._ever_triggered = False
        self._risky_run = 0
        self._takeover_requested = False
        self.last_assessment: RiskAssessment | None = None  # the latest replan's risk assessment (analyses)

    def _encoders(self) -> list[Any]:
        out = []
        for m in (self.evaluator, self.copilot):
            enc = getattr(m, "encoder", None)
            if getattr(m.config, "use_vision", False) and enc is not None and all(enc is not e for e in out):
                out.append(enc)
        return out

    def _record_observation(self, obs: dict[str, np.ndarray]) -> None:
        self._obs = obs
        self._states.append(np.asarray(obs["state"], dtype=np.float32))
        for enc in self._encoders():
            z = enc.encode(obs["image"][None])[0].numpy()
            self._latents.setdefault(id(enc), deque(maxlen=self._history)).append(z)

    def _window(self, model: Any, with_actions: bool) -> tuple[dict[str, np.ndarray], np.ndarray | None]:
        """The model's ``t_obs`` window, padded at the episode start by repeating the first frame."""
        t = int(model.config.t_obs)

        def last(seq: deque, n: int) -> np.ndarray:
            items = list(seq)[-n:]
            if not items:  # no action yet (a context taken right after reset): zeros
                return np.zeros((n, 2), dtype=np.float32)
            return np.stack([items[0]] * (n - len(items)) + items)

        w = {"state": last(self._states, t)}
        if getattr(model.config, "use_vision", False):
            enc = getattr(model, "encoder", None)
            if enc is None:
                raise ValueError(f"{type(model).__name__} conditions on vision but has no embedded encoder")
            w["latent"] = last(self._latents[id(enc)], t)
        actions = None
        if with_actions and getattr(model.config, "use_action_history", False):
            actions = last(self._actions, t)
        return w, actions

    def decision_context(self) -> dict[str, Any]:
        """What the next replan would see: state, the models' windows, the last human plan, the last action.

        For analyses that re-plan from a recorded situation (e.g. the ρ sweeps of the benchmark).
        """
        ev_w, ev_a = self._window(self.evaluator, with_actions=True)
        cp_w, _ = self._window(self.copilot, with_actions=False)
        return {
            "state": self._states[-1].copy(),
            "evaluator_window": ev_w,
            "action_window": ev_a,
            "copilot_window": cp_w,
            "human_plan": None if self._human_plan is None else self._human_plan.copy(),
            "prev_action": None if self._prev_executed is None else self._prev_executed.copy(),
        }

    def draw_plans(self, assist: dict[str, Any] | None = None) -> None:
        """Overlay the copilot plan (blue), the human-intent plan (orange) and its end pose as a shadow car.

        Plans are rolled out from the car's state through ``F_hat``; they show only while assistance is
        active. Pass ``info["assist"]`` of the last step (default: the wrapper's current plans).
        """
        u = self.env.unwrapped
        a = assist if assist is not None else self._assist_info(False, None)
        state = torch.as_tensor(u.car_state(), dtype=torch.float32)
        for name, plan, color in (("copilot plan", a["plan"], (40, 120, 255)),
                                  ("human plan", a["human_plan"], (255, 140, 0))):
            if plan is None or not a["active"]:
                u.set_overlay(name, None)
                if name == "human plan":
                    u.set_overlay("shadow car", None)
                continue
            with torch.no_grad():
                poses = self.dynamics.rollout(state, torch.as_tensor(plan, dtype=torch.float32)).numpy()
            u.set_overlay(name, poses[:, :2], color=color, width=2)
            if name == "human plan":
                u.set_overlay("shadow car", poses[-1], kind="car", color=color, width=1)

    def request_takeover(self) -> None:
        """Start assistance at the next replanning instant, whatever the risk (ignored while already assisting)."""
        self._takeover_requested = True

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._generator.manual_seed(self.config.seed if seed is None else int(seed) + 7919 * (self.config.seed + 1))
        self._reset_state()
        self._record_observation(obs)
        info = dict(info)
        info["assist"] = self._assist_info(triggered=False, fallback=None)
        return obs, info

    def step(self, human_action: Any):
        if self._obs is None:
            raise RuntimeError("SharedAutonomyWrapper.step() called before reset()")
        a_h = check_action(human_action, "human action").astype(np.float32)
        if not self._actions:
            self._actions.append(a_h)  # pad the history before the first action with the first action
        triggered, fallback = False, None
        if self._t % self.config.t_exec == 0:
            triggered, fallback = self._replan(a_h)
        executed, fb = self._executed_action(a_h)
        fallback = "; ".join(m for m in (fallback, fb) if m) or None
        executed = np.clip(executed, self.action_space.low, self.action_space.high).astype(np.float32)
        obs, reward, terminated, truncated, info = self.env.step(executed)
        self._t += 1
        self._plan_step += 1
        self._actions.append(a_h)
        self._prev_executed = executed
        self._record_observation(obs)
        info = dict(info)
        info["human_action"] = a_h
        info["executed_action"] = executed
        info["assist"] = self._assist_info(triggered, fallback)
        return obs, reward, terminated, truncated, info

    # -------------------------------------------------------------- the loop
    def _replan(self, a_h: np.ndarray) -> tuple[bool, str | None]:
        """Risk assessment, phase and ρ update and, while active, a new copilot plan."""
        cfg = self.config
        state = self._states[-1]
        cert = self.env.unwrapped.certificate
        prev = self._prev_executed
        fallback = None
        triggered = False
        try:
            w, acts = self._window(self.evaluator, with_actions=True)
            plans = sample_policy(self.evaluator, w, acts, cfg.num_samples, self._generator, cfg.sampler_steps)
            plans = torch.as_tensor(plans, dtype=torch.float32)
            if not torch.isfinite(plans).all():
                raise FloatingPointError("evaluator returned non-finite plans")
            assessment = assess_risk(plans, cert, self.dynamics, state, cfg.risk, prev, a_h)
            self.last_assessment = assessment
            self._risk = assessment.score
            # the human plan to hand over from: the sample that agrees best with what the human does now
            first = torch.as_tensor(a_h)
            best = int(torch.argmin((plans[:, 0, :] - first).norm(dim=-1)))
            self._human_plan = plans[best].numpy()
            if cfg.anchor_human_plan:
                self._human_plan = anchor_plan(self._human_plan, a_h, cfg.effective_anchor_fade)
            self._risky_run = self._risky_run + 1 if assessment.triggered else 0
            risky = cfg.auto_trigger and self._risky_run >= cfg.trigger_replans and self._t >= cfg.warmup_steps
        except Exception as e:  # a model failure must never stop the car safely being driven
            fallback = f"evaluator: {type(e).__name__}: {e}"
            risky = self.phase != "human"  # keep the current phase; do not trigger on a failure
        if self._takeover_requested:
            risky, self._takeover_requested = True, False
        triggered = self._advance_phase(risky)
        if self.phase == "human" or cfg.method == "human_only":
            self._plan = self._kept = None
            return triggered, fallback
        try:
            self._plan = self._copilot_plan(state, prev)
            self._plan_step = 0
            self._last_safe_plan, self._last_safe_step = self._plan, 0
        except Exception as e:
            fallback = fallback or f"copilot: {type(e).__name__}: {e}"
            self._plan = None
        return triggered, fallback

    def _advance_phase(self, risky: bool) -> bool:
        """Phase machine of the module docstring; returns whether assistance was triggered at this replan."""
        cfg = self.config
        n = cfg.ramp_replans
        up = 1.0 if n == 1 else (1.0 - cfg.rho_min) / (n - 1)  # ρ change per replan on a ramp
        instant = cfg.method == "hard_switch" or n == 1
        if cfg.method == "copilot_only":
            self.phase, self.rho = "copilot", 1.0
            return False
        if cfg.method == "human_only":  # record when assistance would have come, change nothing
            first = risky and not self._ever_triggered
            self._ever_triggered |= risky
            return first
        if risky and self.phase in ("human", "handback"):
            first = self.phase == "human"
            if instant:
                self.phase, self.rho = "copilot", 1.0
            else:  # a new handover starts at ρ_min; a hand-back that meets risk again ramps up from its ρ
                self.phase, self.rho = "handover", (cfg.rho_min if first else self.rho)
            self._calm_steps = 0
            self._ever_triggered = True
            return first
        if self.phase == "handover":
            self.rho = min(1.0, self.rho + up)
            if self.rho >= 1.0 - 1e-9:
                self.phase, self.rho = "copilot", 1.0
        elif self.phase == "copilot":
            self._calm_steps = self._calm_steps + cfg.t_exec if self._risk < cfg.release_threshold else 0
            if cfg.release_time is not None and self._calm_steps * CONTROL_PERIOD >= cfg.release_time - 1e-9:
                self._calm_steps = 0
                if instant or cfg.handback == "instant":
                    self.phase, self.rho = "human", 0.0
                else:
                    self.phase, self.rho = "handback", 1.0 - up
        elif self.phase == "handback":
            self.rho -= up
            if self.rho < cfg.rho_min - 1e-9:
                self.phase, self.rho = "human", 0.0
        return False

    def _copilot_plan(self, state: np.ndarray, prev: np.ndarray | None) -> np.ndarray:
        cfg = self.config
        cert = self.env.unwrapped.certificate
        w, _ = self._window(self.copilot, with_actions=False)
        rho = 1.0 if cfg.method in ("simple_blend", "hard_switch", "copilot_only") else self.rho
        human = None if rho >= 1.0 else torch.as_tensor(self._human_plan)
        ongoing = None  # the rest of the plan being executed: continuity for the choice among safe plans
        if self._plan is not None and self._plan_step < len(self._plan):
            ongoing = torch.as_tensor(self._plan[self._plan_step:])
        noise = self._shifted_noise() if cfg.coherent_noise else None
        self._kept = certified_plan(  # never keeps a non-finite plan (raises when every candidate is one)
            self.copilot, w, state, cert, self.dynamics, rho, human, cfg.effective_guidance, prev, self._generator,
            cfg.effective_candidates, cfg.sampler_steps, cfg.escalates, cfg.certificate_margin, ongoing,
            cfg.choice_continuity(switching=self._plan is None), cfg.plan_choice_decay,
            torch.as_tensor(self._human_plan) if cfg.falls_back and self._human_plan is not None else None,
            noise,
        )
        if cfg.escalates:
            self._raise_ramp(self._kept.rho)
        return self._kept.plan.numpy()

    def _shifted_noise(self) -> torch.Tensor:
        """``coherent_noise``'s noise bank ``(levels, candidates, t_pred, 2)``: fresh when no copilot plan runs."""
        cfg = self.config
        shape = (MAX_LEVELS, cfg.effective_candidates, int(self.copilot.config.t_pred), 2)
        if self._plan is None or self._noise_bank is None:
            self._noise_bank = torch.randn(shape, generator=self._generator)
        else:
            fresh = torch.randn((*shape[:2], cfg.t_exec, 2), generator=self._generator)
            self._noise_bank = torch.cat([self._noise_bank[:, :, cfg.t_exec:], fresh], dim=2)
        return self._noise_bank

    def _raise_ramp(self, rho: float) -> None:
        """The ramp rises to the ρ the certificate needed (escalation); it never falls back within a handover."""
        if rho > self.rho + 1e-9:
            self.rho = rho
            self.phase = "copilot" if rho >= 1.0 - 1e-9 else "handover"

    def _executed_action(self, a_h: np.ndarray) -> tuple[np.ndarray, str | None]:
        cfg = self.config
        if self.phase == "human" or cfg.method == "human_only":
            return a_h, None
        plan, step, fallback = self._plan, self._plan_step, None
        if plan is None or step >= len(plan):
            fallback = "continuing the last finite copilot plan"
            plan, step = self._last_safe_plan, self._plan_step
            if plan is None or step >= len(plan):
                self.fallbacks += 1
                return BRAKE_STRAIGHT.copy(), "braking straight: no finite copilot plan"
            self.fallbacks += 1
        a_c = plan[step]
        if cfg.method == "simple_blend":
            k = 1.0 - self.rho  # the human's weight falls as ρ rises (Sec. IV-C)
            return k * a_h + (1.0 - k) * a_c, fallback
        return a_c, fallback

    def _assist_info(self, triggered: bool, fallback: str | None) -> dict[str, Any]:
        return {
            "active": self.phase != "human" and self.config.method != "human_only",
            "phase": self.phase,
            "rho": float(self.rho),
            "risk": float(self._risk),
            "triggered": bool(triggered),
            "plan": None if self._plan is None else self._plan.copy(),
            "human_plan": None if self._human_plan is None else self._human_plan.copy(),
            "plan_certificate": None if self._kept is None else self._kept.certificate,
            "plan_rho": None if self._kept is None else self._kept.rho,
            "fallback": fallback,
        }
