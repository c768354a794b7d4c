"""The headless handover benchmark (paper Sec. IV-C, Table III) and its trigger analysis.

For every (human preset, track seed) the human drives once unassisted (the
counterfactual: would it have failed, and when?) and once under each
handover method. Table III is computed over the episodes in which assistance
was triggered, with the metrics of :mod:`dsafe_agents.evaluation.metrics`.
Beyond the paper, the trigger is checked against the counterfactual:

* a *false takeover*: assistance triggered, but the unassisted human stayed safe;
* a *miss*: the unassisted human failed and no trigger came before the failure;
* *lead time*: seconds from the trigger to the counterfactual failure.

Episodes stop ``after_window`` steps after the handover window (the metrics
are about the handover), at ``max_steps``, or when the env ends them.

With ``forced_lead`` (beyond the paper: handover under imminent danger) the
risk trigger is off and every method is handed over exactly ``forced_lead``
seconds before the step at which the unassisted human fails, on the
episodes where it fails; this isolates the handover mechanism from the
trigger's timing.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dsafe_agents import configuration
from dsafe_agents.controller import HANDOVER_METHODS, METHODS, SharedAutonomyConfig
from dsafe_agents.evaluation.metrics import handover_outcome
from dsafe_agents.evaluation.sweeps import SweepOptions, run_sweep
from dsafe_env.kinematics import CONTROL_PERIOD


@dataclass
class BenchmarkConfig:
    """Settings of ``dsafe benchmark``.

    Attributes:
        episodes: track seeds per human preset.
        humans: human presets (``dsafe_agents.drivers.PRESETS``) that drive.
        methods: handover methods (``SharedAutonomyWrapper`` methods).
        seed: first track seed; seeds ``seed .. seed + episodes - 1`` are used for every human. The default
            is far from the collection seeds of the datasets (0-based), so tracks are unseen.
        max_steps: step limit of an episode (10 Hz).
        after_window: steps driven after the handover window before the episode stops.
        workers: worker processes (1 runs in this process).
        forced_lead: ``None`` (the risk trigger decides), or seconds before the counterfactual failure at which
            the handover is forced (``SharedAutonomyWrapper.request_takeover``), with the risk trigger off.
        assist: the shared-autonomy settings every method runs with.
        env_kwargs: kwargs of ``gym.make("DSafeCarRacing-v0", ...)``.
    """

    episodes: int = 100
    humans: tuple[str, ...] = ("distracted", "aggressive", "novice")
    methods: tuple[str, ...] = HANDOVER_METHODS
    seed: int = 100_000
    max_steps: int = 600
    after_window: int = 20
    workers: int = 2
    forced_lead: float | None = None
    assist: SharedAutonomyConfig = field(default_factory=SharedAutonomyConfig)
    env_kwargs: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        from dsafe_agents.drivers import PRESETS

        if isinstance(self.assist, dict):
            self.assist = SharedAutonomyConfig.from_dict(self.assist)
        for name in ("episodes", "max_steps", "workers"):
            v = getattr(self, name)
            if isinstance(v, bool) or int(v) != v or v < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        if self.forced_lead is not None and not self.forced_lead > 0:
            raise ValueError(f"forced_lead must be None or > 0 seconds, got {self.forced_lead!r}")
        if self.after_window < 0:
            raise ValueError(f"after_window must be >= 0, got {self.after_window!r}")
        self.humans = tuple(self.humans)
        self.methods = tuple(self.methods)
        for h in self.humans:
            if h not in PRESETS:
                raise ValueError(f"unknown human preset {h!r}; expected some of {sorted(PRESETS)}")
        for m in self.methods:
            if m not in METHODS:
                raise ValueError(f"unknown method {m!r}; expected some of {METHODS}")
        if not self.humans or not self.methods:
            raise ValueError("at least one human preset and one method are needed")

    def to_dict(self) -> dict[str, Any]:
        return configuration.to_dict(self)


def nominal_window(assist: SharedAutonomyConfig) -> int:
    """Steps of a full ρ ramp, trigger to ρ = 1 included: every method is scored over at least this window."""
    return (assist.authority.ramp_replans - 1) * assist.t_exec + 1


def unassisted_failure(human: str, seed: int, max_steps: int, env_kwargs: dict[str, Any]) -> int | None:
    """Step index at which the human, driving alone, first leaves the safe set (V <= 0 or a collision)."""
    import gymnasium as gym

    import dsafe_env  # noqa: F401
    from dsafe_agents.drivers import make_driver

    env = gym.make("DSafeCarRacing-v0", max_episode_steps=max_steps, **env_kwargs)
    driver = make_driver(f"human:{human}")
    obs, info = env.reset(seed=seed)
    driver.reset(env, seed=seed)
    for t in range(max_steps):
        obs, _, term, trunc, info = env.step(driver.act(obs, info))
        if info["sdf"] <= 0 or info["collision"]:
            return t
        if term or trunc:
            break
    return None


def assisted_episode(
    method: str,
    human: str,
    seed: int,
    models: tuple[Any, Any, Any],
    config: BenchmarkConfig,
    render: bool = False,
    forced_step: int | None = None,
) -> dict[str, Any]:
    """One episode under ``method``: per-step trace, handover outcome, the decision context at the trigger.

    ``forced_step``: the step at which the handover is requested (the risk trigger is then off).
    """
    import gymnasium as gym

    import dsafe_env  # noqa: F401
    from dsafe_agents.drivers import make_driver
    from dsafe_agents.wrapper import SharedAutonomyWrapper

    ev, cp, dyn = models
    assist = config.assist.override({"method": method, **({} if forced_step is None else {"trigger.auto": False})})
    base = gym.make(
        "DSafeCarRacing-v0", max_episode_steps=config.max_steps, render_mode="rgb_array" if render else None,
        **config.env_kwargs,
    )
    env = SharedAutonomyWrapper(base, ev, cp, dyn, config=assist)
    driver = make_driver(f"human:{human}")
    obs, info = env.reset(seed=seed)
    driver.reset(env, seed=seed)
    keys = ("triggered", "rho", "sdf", "collision", "off_road")
    trace: dict[str, list] = {k: [] for k in (*keys, "executed", "human", "phase", "risk", "xy", "plan", "plan_rho",
                                              "plan_certificate")}
    frames, context, stop_at = [], None, None
    start = time.perf_counter()
    for t in range(config.max_steps):
        before = env.decision_context() if context is None else None
        if t == forced_step:
            env.request_takeover()
        obs, _, term, trunc, info = env.step(driver.act(obs, info))
        a = info["assist"]
        if a["triggered"] and context is None:
            context = {**before, "human_plan": a["human_plan"], "step": t}  # what the trigger's replan saw
        _record_step(trace, obs, info)
        if render:
            frames.append(_frame(env, info))
        if stop_at is None and context is not None and a["rho"] >= 1.0 - 1e-9:
            stop_at = max(t, context["step"] + nominal_window(assist) - 1) + config.after_window
        if (stop_at is not None and t >= stop_at) or term or trunc:
            break
    wall = time.perf_counter() - start
    arrays = [np.array(trace[k]) for k in ("triggered", "rho", "sdf", "collision", "executed", "human")]
    out = handover_outcome(*arrays, min_length=nominal_window(assist))
    record: dict[str, Any] = {
        "method": method, "human": human, "seed": int(seed), "steps": len(trace["rho"]), "wall_s": round(wall, 2),
        "triggered": out is not None, "fallbacks": int(env.fallbacks),
        "episode_collision": bool(np.any(trace["collision"])),
        "episode_unsafe": bool(np.any(np.array(trace["sdf"]) <= 0)),
    }
    if out is not None:
        record.update(_handover_record(out, arrays, trace))
    env.close()
    return {"record": record, "trace": trace, "context": context, "frames": frames}


def _record_step(trace: dict[str, list], obs: dict[str, np.ndarray], info: dict[str, Any]) -> None:
    """Append one step of the wrapper's ``info`` (and the car's position) to ``trace``."""
    a = info["assist"]
    for k, v in (("triggered", a["triggered"]), ("rho", a["rho"]), ("sdf", info["sdf"]),
                 ("collision", info["collision"]), ("off_road", info["off_road"]),
                 ("executed", info["executed_action"]), ("human", info["human_action"]), ("phase", a["phase"]),
                 ("risk", a["risk"]), ("xy", obs["state"][:2].copy()), ("plan", a["plan"]), ("plan_rho", a["plan_rho"]),
                 ("plan_certificate", a["plan_certificate"])):
        trace[k].append(v)


def _handover_record(out: Any, arrays: list[np.ndarray], trace: dict[str, list]) -> dict[str, Any]:
    """The handover's figures of a record: Eq. 14-16 over the window, over the paper's window and what the
    certificate check saw."""
    rec = dict(trigger_step=out.start, window_end=out.end, window_steps=out.length, success=out.success,
               failure=out.failure, jerk=out.jerk, fidelity=out.fidelity)
    # Eq. 15-16 over the paper's window as written: trigger to the first ρ = 1, not stretched (a hard
    # switch's window is its switch step alone)
    lit = handover_outcome(*arrays, min_length=1)
    rec.update(paper_window_steps=lit.length, paper_window_jerk=lit.jerk, paper_window_fidelity=lit.fidelity)
    # what the certificate check saw over the window: the kept plans' lowest Eq. 3 value and highest ρ
    certs = [c for c in trace["plan_certificate"][out.start: out.end + 1] if c is not None]
    rhos = [r for r in trace["plan_rho"][out.start: out.end + 1] if r is not None]
    rec.update(min_plan_certificate=min(certs) if certs else None, max_plan_rho=max(rhos) if rhos else None)
    return rec


def _frame(env: Any, info: dict[str, Any]) -> np.ndarray:
    """Top-down frame with the copilot plan, the human plan and the shadow car drawn over it, and a caption:
    the phase, ρ, the trigger's score and the human's command beside the executed one."""
    from dsafe_agents.evaluation.plots import caption_frame

    env.unwrapped.render_focus = 45.0
    env.draw_plans(info["assist"])
    return caption_frame(env.render(), info)


def forced_step(failure_step: int | None, config: BenchmarkConfig) -> int | None:
    """The replanning instant ``forced_lead`` seconds before the counterfactual failure (None: no handover)."""
    if failure_step is None or config.forced_lead is None:
        return None
    t = failure_step - int(round(config.forced_lead / CONTROL_PERIOD))
    return None if t < 0 else t // config.assist.t_exec * config.assist.t_exec


def episode_job(job: tuple, models: tuple[Any, Any, Any]) -> dict[str, Any]:
    """A sweep's job: the counterfactual ``("counterfactual", human, seed, None, config, None)`` or an assisted
    episode ``("assisted", human, seed, method, config, forced_step)``."""
    kind, human, seed, method, config, forced = job
    if kind == "counterfactual":
        return {"failure_step": unassisted_failure(human, seed, config.max_steps, config.env_kwargs)}
    res = assisted_episode(method, human, seed, models, config, forced_step=forced)
    return {"record": res["record"], "context": res["context"]}


def run_benchmark(config: BenchmarkConfig, models: tuple[Any, Any, Any], options: SweepOptions | None = None,
                  ) -> dict[str, Any]:
    """Run every counterfactual and assisted episode; returns records, contexts and the trigger analysis.

    ``options``: how the sweep runs (default: ``config.workers`` processes, no store, a progress bar).
    """
    opts = options or SweepOptions.for_workers(config.workers)
    seeds = [config.seed + i for i in range(config.episodes)]
    pairs = [(h, s) for h in config.humans for s in seeds]
    counter = [(("counterfactual", h, s), ("counterfactual", h, s, None, config, None)) for h, s in pairs]
    if config.forced_lead is None:  # one batch: the trigger does not need the counterfactual
        assisted = [(("assisted", m, h, s), ("assisted", h, s, m, config, None)) for h, s in pairs
                    for m in config.methods]
        results = run_sweep(episode_job, counter + assisted, models, opts, config=config, desc="benchmark episodes")
    else:  # two batches: the counterfactual failure step decides when, and whether, to hand over
        results = run_sweep(episode_job, counter, models, _part(opts, "counterfactual"), config=config,
                            desc="counterfactual episodes")
        assisted = [(("assisted", m, h, s), ("assisted", h, s, m, config, f)) for h, s in pairs
                    if (f := forced_step(results[("counterfactual", h, s)]["failure_step"], config)) is not None
                    for m in config.methods]
        results |= run_sweep(episode_job, assisted, models, _part(opts, "assisted"), config=config,
                             desc="handover episodes")
    failures = {(h, s): results[("counterfactual", h, s)]["failure_step"] for h, s in pairs}
    records, contexts = [], []
    for key, _ in assisted:
        r = results[key]
        rec = dict(r["record"])
        f = failures[(rec["human"], rec["seed"])]
        rec["unassisted_failure_step"] = f
        if rec["triggered"]:
            rec["false_takeover"] = f is None
            early = f is not None and f >= rec["trigger_step"]
            rec["lead_time_s"] = (f - rec["trigger_step"]) * CONTROL_PERIOD if early else None
        rec["miss"] = f is not None and (not rec["triggered"] or rec["trigger_step"] > f)
        records.append(rec)
        if r["context"] is not None:
            contexts.append({"method": rec["method"], "human": rec["human"], "seed": rec["seed"], **r["context"]})
    records.sort(key=lambda r: (r["method"], r["human"], r["seed"]))
    return {"records": records, "contexts": contexts, "failures": {f"{h}:{s}": v for (h, s), v in failures.items()}}


def _part(options: SweepOptions, part: str) -> SweepOptions:
    return options if options.store is None else dataclasses.replace(options, store=Path(options.store) / part)


def _mean_std(xs: list[float], decimals: int = 2) -> str:
    if not xs:
        return "–"
    return f"{np.mean(xs):.{decimals}f} ± {np.std(xs):.2f}"


def table_iii(records: list[dict[str, Any]], methods: tuple[str, ...], decimals: int = 2) -> str:
    """Markdown table in the shape of Table III over the triggered episodes of each method.

    ``decimals``: digits of the jerk and fidelity means.
    """
    lines = [
        "| Method | Triggered | Success (%) ↑ | Off-Rd. (%) ↓ | Collision (%) ↓ | Jerk ↓ | Fidelity ↑ |",
        "|---|---|---|---|---|---|---|",
    ]
    for m in methods:
        trig = [r for r in records if r["method"] == m and r["triggered"]]
        n = len(trig)
        if n == 0:
            lines.append(f"| {m} | 0 | – | – | – | – | – |")
            continue
        succ = 100.0 * sum(r["success"] for r in trig) / n
        off = 100.0 * sum(r["failure"] == "off_road" for r in trig) / n
        col = 100.0 * sum(r["failure"] == "collision" for r in trig) / n
        lines.append(
            f"| {m} | {n} | {succ:.1f} | {off:.1f} | {col:.1f} | {_mean_std([r['jerk'] for r in trig], decimals)} | "
            f"{_mean_std([r['fidelity'] for r in trig], decimals)} |"
        )
    return "\n".join(lines)


def paper_window_table(records: list[dict[str, Any]], methods: tuple[str, ...], decimals: int = 3) -> str:
    """Jerk and fidelity (Eq. 15, 16) over the paper's window as written, beside the benchmark's.

    The benchmark stretches every window to the ramp's nominal length (``metrics.handover_window``); the
    paper's window ends at the first ρ = 1, which for a hard switch is the switch step alone, so its jerk is
    the one jump from the human's command to the copilot's and its fidelity the distance at that step.
    """
    lines = [
        "| Method | Triggered | Steps, paper's window | Jerk, paper's window ↓ | Fidelity, paper's window ↑ "
        "| Jerk, benchmark's window ↓ |",
        "|---|---|---|---|---|---|",
    ]
    for m in methods:
        trig = [r for r in records if r["method"] == m and r["triggered"] and "paper_window_jerk" in r]
        if not trig:
            lines.append(f"| {m} | 0 | – | – | – | – |")
            continue
        steps = np.mean([r["paper_window_steps"] for r in trig])
        lines.append(
            f"| {m} | {len(trig)} | {steps:.1f} | {_mean_std([r['paper_window_jerk'] for r in trig], decimals)} | "
            f"{_mean_std([r['paper_window_fidelity'] for r in trig], decimals)} | "
            f"{_mean_std([r['jerk'] for r in trig], decimals)} |"
        )
    return "\n".join(lines)


def paired_difference(records: list[dict[str, Any]], method: str, against: str, key: str) -> dict[str, float]:
    """``method`` minus ``against`` in ``key`` over the handovers (human, seed) both triggered.

    Returns ``mean``, ``sem`` (standard error of the mean), ``lower`` and ``higher`` (handovers where
    ``method`` is lower / higher; ties count in neither) and ``n``.

    Raises:
        ValueError: the two methods share no triggered handover.
    """
    by = {m: {(r["human"], r["seed"]): r[key] for r in records if r["method"] == m and r["triggered"]}
          for m in (method, against)}
    pairs = sorted(set(by[method]) & set(by[against]))
    if not pairs:
        raise ValueError(f"{method!r} and {against!r} share no triggered handover in these records")
    d = np.array([by[method][p] - by[against][p] for p in pairs], dtype=np.float64)
    return {"mean": float(d.mean()), "sem": float(d.std() / np.sqrt(len(d))), "lower": int((d < 0).sum()),
            "higher": int((d > 0).sum()), "n": len(d)}


def trigger_table(records: list[dict[str, Any]], methods: tuple[str, ...]) -> str:
    """False takeovers, misses and lead time of the trigger against the unassisted counterfactual."""
    lines = [
        "| Method | Episodes | Unassisted failures | Triggered | False takeovers (%) | Misses (%) | Lead time (s) |",
        "|---|---|---|---|---|---|---|",
    ]
    for m in methods:
        rs = [r for r in records if r["method"] == m]
        fails = [r for r in rs if r["unassisted_failure_step"] is not None]
        trig = [r for r in rs if r["triggered"]]
        false = [r for r in trig if r["false_takeover"]]
        misses = [r for r in fails if r["miss"]]
        leads = [r["lead_time_s"] for r in trig if r.get("lead_time_s") is not None]
        ft = f"{100 * len(false) / len(trig):.1f}" if trig else "–"
        ms = f"{100 * len(misses) / len(fails):.1f}" if fails else "–"
        lines.append(f"| {m} | {len(rs)} | {len(fails)} | {len(trig)} | {ft} | {ms} | {_mean_std(leads)} |")
    return "\n".join(lines)
