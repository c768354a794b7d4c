"""How early the held-command recoverability check can see a failure, replayed offline on unassisted drives.

Every driver drives ``--episodes`` validation track seeds alone. At every step, the number of held steps of
the driver's command after which no recovery manoeuvre is certified (``steps_to_unrecoverable``, the
shipped check: its surrogate, manoeuvres, margin and substeps) is computed up to ``--max-lookahead``. Each
lookahead ``L`` and persistence ``c`` is then replayed: the trigger would fire at the first step where the check
is unsafe within ``L`` for ``c`` replans in a row. Printed per (L, c): false alarms on the drives that never fail,
failures announced at least 0.5 s ahead, failures announced at all before they happen, and the median lead.

Usage: ``python benchmarks/recoverability_replay.py [--episodes 20] [--steps 400] [--max-lookahead 8]
[--set trigger.recovery.NAME=VALUE ...]``
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from tqdm import tqdm  # noqa: E402

import dsafe_env  # noqa: E402,F401
from dsafe_agents.configuration import parse_assignments  # noqa: E402
from dsafe_agents.controller import SharedAutonomyConfig  # noqa: E402
from dsafe_agents.drivers import make_driver  # noqa: E402
from dsafe_agents.evaluation.drives import LEAD_GOAL  # noqa: E402
from dsafe_agents.evaluation.trigger_calibration import CALIBRATION_DRIVERS  # noqa: E402
from dsafe_agents.learned_surrogate import LearnedSurrogate, wrap_angle  # noqa: E402
from dsafe_agents.policies import load_default_models  # noqa: E402
from dsafe_agents.recovery import steps_to_unrecoverable  # noqa: E402
from dsafe_agents.trigger import persistent_fire  # noqa: E402
from dsafe_env.kinematics import CONTROL_PERIOD  # noqa: E402

FIRST_SEED = 50_000  # the calibration's validation seeds
PERSISTENCE = (1, 2, 3)


def alone(driver: str, seed: int, steps: int) -> tuple[np.ndarray, np.ndarray, int | None, object]:
    """States ``(T, 5)``, commands ``(T, 2)``, the failure step (None: none) and the certificate of one drive."""
    env = gym.make("DSafeCarRacing-v0", max_episode_steps=steps)
    drv = make_driver(driver)
    obs, info = env.reset(seed=seed)
    drv.reset(env, seed=seed)
    states, actions, failure = [], [], None
    for t in range(steps):
        a = np.asarray(drv.act(obs, info), np.float32)
        states.append(obs["state"].copy())
        actions.append(a)
        obs, _, term, trunc, info = env.step(a)
        if info["sdf"] <= 0 or info["collision"]:
            failure = t
            break
        if term or trunc:
            break
    certificate = env.unwrapped.certificate
    env.close()
    return np.array(states), np.array(actions), failure, certificate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=20, help="validation track seeds per driver")
    parser.add_argument("--steps", type=int, default=400, help="steps of a drive")
    parser.add_argument("--max-lookahead", type=int, default=8, help="the largest lookahead L replayed")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", dest="overrides",
                        help="override a SharedAutonomyConfig field by its dotted name (repeatable)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    try:
        rec = SharedAutonomyConfig().override(parse_assignments(args.overrides)).trigger.recovery
    except ValueError as e:
        parser.error(str(e))
    manoeuvres, dynamics = rec.manoeuvres(), load_default_models()[2]
    drives = []
    for d in CALIBRATION_DRIVERS:
        for seed in tqdm(range(FIRST_SEED, FIRST_SEED + args.episodes), desc=d):
            s, a, failure, cert = alone(d, seed, args.steps)
            prev = np.concatenate([a[:1], a[:-1]])
            check = dynamics
            if rec.surrogate is not None:  # the learned surrogate, from each step's yaw rate
                yaws = np.r_[0.0, wrap_angle(np.diff(s[:, 2])) / CONTROL_PERIOD].reshape(-1, 1, 1)
                check = LearnedSurrogate.named(rec.surrogate).bind(cert, yaws)
            held = steps_to_unrecoverable(cert, check, s, a, manoeuvres, max_held=args.max_lookahead,
                                          margin=rec.margin, margin_per_unit=rec.margin_per_unit, prev_actions=prev,
                                          margin_per_speed=rec.margin_per_speed, margin_speed=rec.margin_speed,
                                          substeps=rec.substeps)
            drives.append((held, failure))
    fine = sum(f is None for _, f in drives)
    print(f"{len(drives)} drives, {len(drives) - fine} fail alone; recovery margin {rec.margin}, "
          f"{rec.margin_per_unit} per unit of path")
    print("| lookahead | persistence | false alarms | announced >= 0.5 s | announced before | lead, median (s) |")
    print("|---|---|---|---|---|---|")
    for lookahead in range(args.max_lookahead + 1):
        for c in PERSISTENCE:
            false_alarms, in_time, before, leads = 0, 0, 0, []
            for held, failure in drives:
                unsafe = (held >= 0) & (held <= lookahead)
                fire = persistent_fire(unsafe, np.arange(len(unsafe)), c, 0)
                first = int(np.argmax(fire)) if fire.any() else None
                if failure is None:
                    false_alarms += first is not None
                elif first is not None and first <= failure:
                    lead = (failure - first) * CONTROL_PERIOD
                    before, in_time = before + 1, in_time + (lead >= LEAD_GOAL - 1e-9)
                    leads.append(lead)
            n = len(drives) - fine
            med = f"{np.median(leads):.1f}" if leads else "–"
            print(f"| {lookahead} | {c} | {false_alarms}/{fine} | {in_time}/{n} | {before}/{n} | {med} |")


if __name__ == "__main__":
    main()
