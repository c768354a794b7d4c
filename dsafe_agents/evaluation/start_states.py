"""The copilot driving alone from off-nominal standstill starts: does it drive off, and does it stay safe?

Each start is a pose at standstill on a track seed (:func:`~dsafe_agents.data.starts.off_nominal_starts`: up to
60° off the road's direction, 0.5-3 world units from an obstacle or the road's edge; kinds ``obstacle``, ``edge``
and ``angled``, mixed evenly).

From every start the guided copilot drives alone (``method = copilot_only``; the human's command is a
dummy ``[0, 0]``) for ``steps`` steps (10 Hz). Per start the record says:

* ``drive_off``: the car reached :data:`~dsafe_agents.evaluation.drive_off.DRIVE_OFF_SPEED` (10 units/s) within
  the first 3 s, and ``drive_off_s``, when it first reached it (None: never in the drive);
* ``failure_step``: the first step at which ``V <= 0`` or the car touched an obstacle (None: none);
* ``max_speed``, ``distance`` (the path length, world units), ``end_pose``, ``min_sdf`` (the least ``V`` on
  the way), ``progress`` (the fraction of the lap's tiles visited), ``fallbacks`` (steps at which a model
  failure made the controller fall back) and ``stalled``: the car stood still (< 1 unit/s) for 1 s or more
  after it first moved (``longest_stall_s``: the longest such stand-still);
* ``reference_drive_off`` and ``reference_failure_step``: the same of the expert driving alone from the start
  (:func:`reference_from`). A start the expert drives off from without failing is *witnessed*: the real car has a
  way off it, which :func:`is_blocked`'s arcs of a point car do not prove.

A start is *blocked* when the car cannot pull away from it without reversing, which CarRacing's car cannot do
(:func:`is_blocked`: no arc of 8 units ahead, up to a full turn either way, stays on the drivable surface): an
``obstacle`` start right behind a block, or one facing the edge. The goal: at least 95 % of the starts that are not
blocked drive off, and none fails (:data:`DRIVE_OFF_GOAL`).
``dsafe benchmark --start-states N`` runs it after the other parts.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dsafe_agents import configuration
from dsafe_agents.controller import SharedAutonomyConfig
from dsafe_agents.data.starts import KINDS, off_nominal_starts
from dsafe_agents.evaluation.drive_off import (
    STEP_RATE,
    drive_off_step,
    drive_steps,
    drives_off,
    found_way_off,
    witness,
)
from dsafe_agents.evaluation.drives import REFERENCE, STALL_SPEED, STALL_TIME, count_of
from dsafe_agents.evaluation.sweeps import SweepOptions, run_sweep

METHOD = "copilot_only"  # the copilot drives from the first step
HUMAN_ACTION = (0.0, 0.0)  # the dummy human command: the copilot drives alone
DRIVE_OFF_GOAL = 0.95  # fraction of the starts that are not blocked that must drive off (and none may fail)
BLOCK_ROOM = 8.0  # world units of free arc ahead a standing car needs to pull away (is_blocked)


@dataclass
class StartStatesConfig:
    """Settings of the start-state benchmark.

    Attributes:
        starts: off-nominal starts in all, the kinds mixed evenly.
        track_seeds: track seeds the starts are spread over (fewer when there are fewer starts).
        seed: first track seed; seeds ``seed .. seed + track_seeds - 1`` (apart from the other benchmarks'
            100_000+ and the datasets' small seeds).
        steps: steps of a drive from a start (10 Hz).
        workers: worker processes (1 runs in this process).
        assist: the shared-autonomy settings; the method is always ``copilot_only``.
        env_kwargs: kwargs of ``gym.make("DSafeCarRacing-v0", ...)``.
    """

    starts: int = 200
    track_seeds: int = 20
    seed: int = 200_000
    steps: int = 60
    workers: int = 2
    assist: SharedAutonomyConfig = field(default_factory=SharedAutonomyConfig)
    env_kwargs: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if isinstance(self.assist, dict):
            self.assist = SharedAutonomyConfig.from_dict(self.assist)
        self.assist = self.assist.override({"method": METHOD})
        configuration.check_counts(self, "starts", "track_seeds", "steps", "workers")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be an integer >= 0, got {self.seed!r}")

    def seeds(self) -> list[tuple[int, int]]:
        """``(track seed, starts on it)`` for every track seed: the starts spread as evenly as they go."""
        n = min(self.track_seeds, self.starts)
        return [(self.seed + i, self.starts // n + (i < self.starts % n)) for i in range(n)]

    def to_dict(self) -> dict[str, Any]:
        return configuration.to_dict(self)


def all_starts(config: StartStatesConfig) -> list[dict[str, Any]]:
    """Every start of ``config``, seed by seed; the kinds cycle across the seeds, so they stay balanced."""
    import gymnasium as gym

    import dsafe_env  # noqa: F401

    env = gym.make("DSafeCarRacing-v0", **config.env_kwargs)
    out: list[dict[str, Any]] = []
    for track_seed, count in config.seeds():
        out += off_nominal_starts(env, track_seed, count, kind_offset=len(out))
    env.close()
    return out


# ------------------------------------------------------------------ one drive
def longest_stall_steps(speeds: list[float]) -> int:
    """The longest run of steps below :data:`STALL_SPEED` after the car first reached it (0: none)."""
    moving, run, longest = False, 0, 0
    for v in speeds:
        if v >= STALL_SPEED:
            moving, run = True, 0
        elif moving:
            run += 1
            longest = max(longest, run)
    return longest


def drive_from(start: dict[str, Any], config: StartStatesConfig, models: tuple[Any, Any, Any]) -> dict[str, Any]:
    """The copilot alone from ``start`` for ``config.steps`` steps; the start's record (module docstring)."""
    import gymnasium as gym

    import dsafe_env  # noqa: F401
    from dsafe_agents.wrapper import SharedAutonomyWrapper

    env = gym.make("DSafeCarRacing-v0", max_episode_steps=config.steps, **config.env_kwargs)
    env = SharedAutonomyWrapper(env, *models, config=config.assist)
    reset = env.reset(seed=start["track_seed"], options={"start_pose": start["pose"]})
    blocked = is_blocked(env.unwrapped.certificate, start["pose"])
    human = np.array(HUMAN_ACTION)
    begin = time.perf_counter()
    run = drive_steps(env, lambda obs, info: human, config.steps, reset)
    wall_s = round(time.perf_counter() - begin, 2)
    fallbacks = env.fallbacks
    env.close()
    return {**start, "blocked": blocked, "steps": len(run["speeds"]), **speed_outcome(run["speeds"]),
            "failure_step": run["failure_step"], "min_sdf": run["min_sdf"], "distance": run["distance"],
            "end_pose": [float(v) for v in run["state"][:3]], "progress": float(run["info"]["progress"]),
            "fallbacks": int(fallbacks), "wall_s": wall_s, **reference_from(start, config)}


def reference_from(start: dict[str, Any], config: StartStatesConfig) -> dict[str, Any]:
    """The :data:`~dsafe_agents.evaluation.drives.REFERENCE` driver alone from ``start`` for ``config.steps`` steps
    (:func:`~dsafe_agents.evaluation.drive_off.witness`): ``reference_drive_off`` and ``reference_failure_step``."""
    run = witness(REFERENCE, start["track_seed"], start["pose"], steps=config.steps, env_kwargs=config.env_kwargs)
    return {"reference_drive_off": run["drive_off"], "reference_failure_step": run["failure_step"]}


def is_blocked(certificate: Any, pose: Any) -> bool:
    """Whether a car standing at ``pose`` ``[x, y, theta]`` cannot pull away without reversing: no arc of
    :data:`BLOCK_ROOM` world units ahead of it, from a full turn to either side to straight on, stays on the drivable
    surface (:func:`~dsafe_agents.recovery.room_to_drive_on` with no margin). CarRacing's car has no reverse gear,
    so such a start has no drive-off, whatever the copilot does."""
    import torch

    from dsafe_agents.recovery import room_to_drive_on

    p = torch.as_tensor(np.asarray(pose, dtype=np.float32)).reshape(1, 3)
    return not bool(room_to_drive_on(certificate, p, 0.0, BLOCK_ROOM)[0])


def speed_outcome(speeds: list[float]) -> dict[str, Any]:
    """What a drive's speeds (units/s, one per step) say: drive-off, its time (s), the top speed and stalls."""
    first = drive_off_step(speeds)
    stall = longest_stall_steps(speeds)
    return {"drive_off": drives_off(speeds),
            "drive_off_s": None if first is None else first / STEP_RATE, "max_speed": max(speeds, default=0.0),
            "longest_stall_s": stall / STEP_RATE, "stalled": stall >= round(STALL_TIME * STEP_RATE)}


def start_job(job: tuple[dict[str, Any], StartStatesConfig], models: tuple[Any, Any, Any]) -> dict[str, Any]:
    """A sweep's job: ``(start, config)`` -> the start's record."""
    start, config = job
    return drive_from(start, config, models)


def run_start_states(config: StartStatesConfig, models: tuple[Any, Any, Any], options: SweepOptions | None = None,
                     ) -> list[dict[str, Any]]:
    """The record of every start of ``config``, in the starts' order.

    ``options``: how the sweep runs (default: ``config.workers`` processes, no store).
    """
    opts = options or SweepOptions.for_workers(config.workers)
    starts = all_starts(config)
    jobs = [((s["track_seed"], s["index"]), (s, config)) for s in starts]
    runs = run_sweep(start_job, jobs, models, opts, config=config, desc="start states")
    return [runs[key] for key, _ in jobs]


# ------------------------------------------------------------------ the table
def summarise(records: list[dict[str, Any]]) -> dict[str, Any]:
    """The figures over ``records`` (one kind's or all): starts, blocked ones, drive-offs of the others, failures,
    stalls, goal met."""
    n = len(records)
    open_starts = [r for r in records if not r.get("blocked", False)]
    offs = [r for r in open_starts if r["drive_off"]]
    witnessed = [r for r in records if is_witnessed(r)]
    failures = sum(r["failure_step"] is not None for r in records)
    return {"starts": n, "blocked": n - len(open_starts), "open": len(open_starts), "drive_offs": len(offs),
            "witnessed": len(witnessed), "drive_offs_witnessed": sum(r["drive_off"] for r in witnessed),
            "failures": failures,
            "drive_off_median_s": float(np.median([r["drive_off_s"] for r in offs])) if offs else None,
            "stalls": sum(r["stalled"] for r in open_starts),
            "goal_met": bool(open_starts and len(offs) >= DRIVE_OFF_GOAL * len(open_starts) and failures == 0)}


def is_witnessed(record: dict[str, Any]) -> bool:
    """Whether the reference driver found a way off the record's start (:func:`reference_from`)."""
    return found_way_off(record.get("reference_drive_off", False), record.get("reference_failure_step"))


def start_states_table(records: list[dict[str, Any]]) -> str:
    """The summary table, per kind and in all."""
    lines = ["| Start kind | Starts | Blocked (no way ahead) | Drive off (≥ 10 u/s in 3 s), not blocked ↑ | "
             f"The {REFERENCE} drives off safely | Drive off where the {REFERENCE} does ↑ | "
             "Failures ↓ | Time to drive off, median (s) | Stalls (≥ 1 s), not blocked ↓ |",
             "|---|---|---|---|---|---|---|---|---|"]
    groups = [(k, [r for r in records if r["kind"] == k]) for k in KINDS]
    for name, rs in [*[(k, rs) for k, rs in groups if rs], ("**all**", records)]:
        s = summarise(rs)
        median = "–" if s["drive_off_median_s"] is None else f"{s['drive_off_median_s']:.1f}"
        lines.append(f"| {name} | {s['starts']} | {count_of(s['blocked'], s['starts'])} | "
                     f"{count_of(s['drive_offs'], s['open'])} | {count_of(s['witnessed'], s['starts'])} | "
                     f"{count_of(s['drive_offs_witnessed'], s['witnessed'])} | "
                     f"{count_of(s['failures'], s['starts'])} | {median} | {count_of(s['stalls'], s['open'])} |")
    return "\n".join(lines)


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    tmp.replace(path)


def write_start_states_report(out: Any, records: list[dict[str, Any]], config: StartStatesConfig,
                              wall_s: float) -> str:
    """Write ``start_states.json`` (config, summaries, records) and ``start_states.md`` into ``out``; the table."""
    import json

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    table = start_states_table(records)
    total = summarise(records)
    seeds = config.seeds()
    header = (f"`dsafe benchmark --start-states {config.starts}`: the copilot alone (`{METHOD}`) from "
              f"{len(records)} off-nominal standstill starts on {len(seeds)} track seeds ({seeds[0][0]}.."
              f"{seeds[-1][0]}), {config.steps} steps (10 Hz) each; {wall_s / 60:.1f} min. Goal: "
              f"≥ {100 * DRIVE_OFF_GOAL:.0f} % of the starts not blocked drive off, no failure: "
              f"{'met' if total['goal_met'] else 'not met'}.\n\n")
    body = {"config": config.to_dict(), "wall_s": round(wall_s, 1),
            "summary": {k: summarise([r for r in records if r["kind"] == k]) for k in KINDS} | {"all": total},
            "records": records}
    _write_atomic(out / "start_states.json", json.dumps(body, indent=1, default=str))
    _write_atomic(out / "start_states.md", header + table + "\n")
    return table
