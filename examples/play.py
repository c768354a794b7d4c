"""Drive DSafeCarRacing-v0 by hand (keyboard or Xbox-style gamepad) and record the runs into a demonstration store.

    .venv/bin/python examples/play.py --input keyboard --episodes 3 --out data/mine.zarr
    .venv/bin/python examples/play.py --input joystick --seed 100 --out data/mine.zarr
    .venv/bin/python examples/play.py --assist            # drive with the Diffusion-SAFE copilot watching
    .venv/bin/python examples/play.py --assist --scripted-keys --max-steps 300   # arrow keys pressed by a script

Keyboard: arrows steer / gas / brake; gamepad: left stick steers, right trigger
gas, left trigger brake (see dsafe_agents/drivers/manual.py). Escape or closing
the window stops driving; the episode in progress is kept only if
--keep-partial is given. Each finished episode is appended to --out (the same
store format as ``dsafe collect``) before the next starts.

With --assist the env is wrapped in SharedAutonomyWrapper (shipped models, or
--evaluator/--copilot checkpoints; the shipped SharedAutonomyConfig with any
--set NAME=VALUE overrides, e.g. --set trigger.recovery.lookahead=8): the window draws
the predicted human plan and its shadow car (orange) and the copilot plan
(blue) while assistance is active, and its title shows the phase, the risk
score and rho; an alert (dsafe_agents.alert) shows as an amber banner with the
predicted time to failure, with a beep where pygame's mixer works.
--scripted-keys presses the arrow keys from a script instead of a person (a
driver's command, by default the careful preset's, turned into key presses
posted as pygame key events to the same keyboard driver, with no gas above
--script-max-speed), so a keyboard drive can be repeated, alone or with
--assist; with --assist it prints the takeovers, the copilot's share of the
steps and the frame rate achieved.
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from dsafe_agents import SharedAutonomyConfig

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))


def build_parser() -> argparse.ArgumentParser:
    """The example's flags."""
    from dsafe_agents.controller.methods import METHODS

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--input", choices=["keyboard", "joystick"], default="keyboard", help="the human's device")
    p.add_argument("--episodes", type=int, default=1, help="episodes to drive")
    p.add_argument("--seed", type=int, default=0, help="seed of the first episode (then +1 each)")
    p.add_argument("--out", default=None, help="store to record into (none: just drive)")
    p.add_argument("--env-kwargs", default="{}", help="JSON dict of env arguments")
    p.add_argument("--keep-partial", action="store_true", help="also record an episode ended with Escape")
    p.add_argument("--max-steps", type=int, default=None, help="end each episode after this many steps")
    p.add_argument("--assist", action="store_true", help="drive under the SharedAutonomyWrapper")
    p.add_argument("--method", choices=list(METHODS), default=None,
                   help="handover method with --assist (default: the shipped configuration's)")
    p.add_argument("--evaluator", default=None, help="evaluator checkpoint for --assist (default: shipped)")
    p.add_argument("--copilot", default=None, help="copilot checkpoint for --assist (default: shipped)")
    p.add_argument("--scripted-keys", action="store_true",
                   help="with --input keyboard: arrow keys pressed by a script that follows --script-driver")
    p.add_argument("--script-driver", default="human:careful",
                   help="with --scripted-keys: the driver spec whose commands the keys follow")
    p.add_argument("--script-max-speed", type=float, default=20.0,
                   help="with --scripted-keys: no gas at or above this speed (world units/s; 0: no limit)")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", dest="overrides",
                   help="with --assist: override a SharedAutonomyConfig field by its dotted name (repeatable)")
    return p


def main(argv: list[str] | None = None) -> int:
    import gymnasium as gym

    import dsafe_env  # noqa: F401
    from dsafe_agents.commands.collect import parse_env_kwargs
    from dsafe_agents.data.rollout import run_episode
    from dsafe_agents.data.store import DemoWriter

    p = build_parser()
    args = p.parse_args(argv)
    for flag, value in (("--episodes", args.episodes), ("--max-steps", args.max_steps)):
        if value is not None and value < 1:
            p.error(f"{flag} must be >= 1, got {value}")
    try:
        env_kwargs = parse_env_kwargs(args.env_kwargs)
        driver = human_device(args.input)
    except ValueError as e:
        p.error(str(e))
    if args.overrides and not args.assist:
        p.error("--set configures the shared autonomy of --assist")
    if args.script_max_speed < 0:
        p.error(f"--script-max-speed must be >= 0 (0: no limit), got {args.script_max_speed}")
    if args.scripted_keys and (args.input != "keyboard" or args.out):
        p.error("--scripted-keys presses the keyboard's keys: use it with --input keyboard and without --out")
    try:
        script = scripted_keys(args) if args.scripted_keys else None
    except ValueError as e:
        p.error(f"--script-driver: {e}")
    if args.assist:
        if args.out:
            p.error("--assist drives with the copilot's help; record unassisted runs without --assist")
        from dsafe_agents import SharedAutonomyConfig
        from dsafe_agents.configuration import parse_assignments

        try:
            config = SharedAutonomyConfig().override(parse_assignments(args.overrides))
        except ValueError as e:
            p.error(str(e))
        return play_assisted(args, env_kwargs, config, driver, script)
    if script is not None:
        driver = KeyedDriver(driver, script)
    env = gym.make("DSafeCarRacing-v0", render_mode="human", **env_kwargs)
    writer = DemoWriter.open(args.out, "DSafeCarRacing-v0", env_kwargs) if args.out else None
    if writer is not None:
        driver_id = writer.driver_index(driver.name, driver.params())
        segment = writer.collection_index({"drivers": [driver.name], "seed": args.seed, "only_safe": False,
                                           "source": "examples/play.py"})
    for k in range(args.episodes):
        seed = args.seed + k
        ep = run_episode(env, driver, seed, record=writer is not None, max_steps=args.max_steps,
                         stop=lambda: driver.quit_requested)
        print(f"seed {seed}: {ep.steps} steps, lap complete {ep.lap_complete}, progress {ep.progress:.0%}, "
              f"collision steps {ep.collision_steps}, off-road steps {ep.off_road_steps}")
        quit_now = driver.quit_requested
        if writer is not None and (not quit_now or args.keep_partial) and ep.steps > 0:
            writer.append(ep, driver=driver_id, segment=segment)
            print(f"  recorded into {args.out} ({writer.n_episodes} episodes)")
        if quit_now:
            break
    env.close()
    return 0


def human_device(kind: str):
    """The keyboard or the gamepad driver of ``--input``; ValueError when ``joystick`` finds no connected pad."""
    from dsafe_agents.drivers.manual import JoystickDriver, KeyboardDriver

    if kind == "keyboard":
        return KeyboardDriver()
    driver = JoystickDriver(require_device=True)
    try:
        driver.reset()
    except RuntimeError as e:
        raise ValueError(f"--input joystick: {e}; connect a gamepad or drive with --input keyboard") from e
    return driver


KEY_DEADBAND = 0.15  # |command| below which the script holds no key for that axis


class ScriptedKeys:
    """Arrow-key presses that follow a driver's command, posted as pygame key events, so the keyboard driver reads
    them as it reads a person.

    Each step it holds the steering key (Left, Right or none) that brings the keyboard's ramped steering closest
    to the driver's, and Up/Down while the driver's gas/brake is beyond the dead band (no Up at or above
    ``max_speed``, world units/s; None: no limit), as a person keeps to a pace they can steer at.
    """

    def __init__(self, driver_spec: str = "human:careful", *, max_speed: float | None = None) -> None:
        import pygame

        from dsafe_agents.drivers import make_driver

        self.driver, self.pg, self.held, self.max_speed = make_driver(driver_spec), pygame, set(), max_speed
        self.keys = {"left": pygame.K_LEFT, "right": pygame.K_RIGHT, "up": pygame.K_UP, "down": pygame.K_DOWN}

    def reset(self, env, seed: int) -> None:
        self.driver.reset(env, seed=seed)
        self.held = set()

    def press(self, obs, info, keyboard) -> None:
        """Post the key changes of this step's command; ``keyboard`` is the :class:`KeyboardDriver` they go to."""
        steer, longitudinal = self.driver.act(obs, info)
        reach = {name: keyboard.steer_towards(side) for name, side in (("none", 0), ("right", 1), ("left", -1))}
        # min keeps the first of a tie: no key
        steer_key = min(reach, key=lambda name: abs(reach[name] - steer))
        want = {steer_key} - {"none"}
        fast = self.max_speed is not None and info is not None and info.get("speed", 0.0) >= self.max_speed
        want |= {k for k, on in (("up", longitudinal > KEY_DEADBAND and not fast),
                                 ("down", longitudinal < -KEY_DEADBAND)) if on}
        for name in self.held - want:
            self.pg.event.post(self.pg.event.Event(self.pg.KEYUP, key=self.keys[name]))
        for name in want - self.held:
            self.pg.event.post(self.pg.event.Event(self.pg.KEYDOWN, key=self.keys[name]))
        self.held = want


def scripted_keys(args: argparse.Namespace) -> ScriptedKeys:
    """The key script of ``--script-driver`` and ``--script-max-speed``."""
    return ScriptedKeys(args.script_driver, max_speed=args.script_max_speed or None)


class KeyedDriver:
    """The keyboard driver with its keys pressed by a :class:`ScriptedKeys` before each command."""

    def __init__(self, driver, script: ScriptedKeys) -> None:
        self.driver, self.script = driver, script
        self.name = driver.name

    @property
    def quit_requested(self) -> bool:
        return self.driver.quit_requested

    def params(self) -> dict:
        return self.driver.params()

    def reset(self, env, seed: int | None = None) -> None:
        self.driver.reset(env, seed=seed)
        self.script.reset(env, seed=seed)

    def act(self, obs, info):
        self.script.press(obs, info, self.driver)
        return self.driver.act(obs, info)


class AlertHUD:
    """The alert on the window: an amber banner with the predicted time to failure and the alert's probability
    while one is raised, and a short beep when it is raised, where pygame's mixer works."""

    BEEP_HZ, BEEP_S, RATE = 880.0, 0.15, 22050

    def __init__(self, pygame) -> None:
        import numpy as np

        from dsafe_agents.evaluation.plots import ALERT_COLOUR, alert_text

        self.pg, self.raised, self.colour, self.text = pygame, False, ALERT_COLOUR, alert_text
        try:
            pygame.mixer.init(frequency=self.RATE, size=-16, channels=1)
            t = np.arange(int(self.RATE * self.BEEP_S)) / self.RATE
            wave = (0.3 * 32767 * np.sin(2 * np.pi * self.BEEP_HZ * t)).astype(np.int16)
            self.beep = pygame.mixer.Sound(buffer=wave.tobytes())
        except pygame.error:  # no audio device (e.g. headless): the banner alone
            self.beep = None
        pygame.font.init()
        self.font = pygame.font.Font(None, 28)

    def show(self, assist: dict) -> None:
        """Draw the banner for this step's ``info["assist"]`` and beep when the alert is newly raised."""
        raised = assist.get("alert") is not None
        if raised and not self.raised and self.beep is not None:
            self.beep.play()
        self.raised = raised
        surface = self.pg.display.get_surface()
        if not raised or surface is None:
            return
        text = self.font.render(self.text(assist), True, (0, 0, 0))
        rect = self.pg.Rect(0, 0, surface.get_width(), text.get_height() + 8)
        surface.fill(self.colour, rect)
        surface.blit(text, (8, 4))
        self.pg.display.update(rect)


def play_assisted(args: argparse.Namespace, env_kwargs: dict, config: SharedAutonomyConfig, driver,
                  script: ScriptedKeys | None = None) -> int:
    """Drive by hand (``driver``: the keyboard or the pad) under the shared-autonomy wrapper, with its plans drawn
    and its state in the title; ``script`` presses the keyboard's keys (``--scripted-keys``)."""
    import time

    import gymnasium as gym
    import pygame

    import dsafe_env  # noqa: F401
    from dsafe_agents import SharedAutonomyWrapper
    from dsafe_agents.copilot import Copilot
    from dsafe_agents.evaluation.plots import alert_text
    from dsafe_agents.evaluator import Evaluator

    if script is not None:
        driver = KeyedDriver(driver, script)
    ev = Evaluator.load(args.evaluator) if args.evaluator else None
    cp = Copilot.load(args.copilot) if args.copilot else None
    env = SharedAutonomyWrapper(gym.make("DSafeCarRacing-v0", render_mode="human", **env_kwargs), ev, cp,
                                method=args.method, config=config)
    alert = AlertHUD(pygame)
    for k in range(args.episodes):
        obs, info = env.reset(seed=args.seed + k)
        driver.reset(env, seed=args.seed + k)
        steps, done, takeovers, assisted, start = 0, False, 0, 0, time.perf_counter()
        assisted_time = 0.0  # seconds of the frames the copilot drove: its frame rate is the one that must hold
        while not done and not driver.quit_requested:
            frame_start = time.perf_counter()
            obs, _, term, trunc, info = env.step(driver.act(obs, info))
            a = info["assist"]
            takeovers, assisted = takeovers + bool(a["triggered"]), assisted + bool(a["active"])
            env.draw_plans(a)
            alert.show(a)
            pygame.display.set_caption(f"{a['phase']}  risk {a['risk']:.2f}  rho {a['rho']:.2f}  {alert_text(a)}")
            steps += 1
            assisted_time += (time.perf_counter() - frame_start) if a["active"] else 0.0
            done = term or trunc or (args.max_steps is not None and steps >= args.max_steps)
        fps = steps / (time.perf_counter() - start)
        copilot_fps = f", {assisted / assisted_time:.1f} while the copilot drives" if assisted else ""
        print(f"seed {args.seed + k}: {steps} steps, progress {info['progress']:.0%}, takeovers {takeovers}, "
              f"copilot share {assisted / max(steps, 1):.1%}, {fps:.1f} frames/s{copilot_fps}")
        if driver.quit_requested:
            break
    env.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
