"""Real people at the wheel: the keyboard (arrow keys) and an Xbox-style gamepad, through pygame.

Both drivers read pygame's event queue at every ``act`` (so they also work
with synthetic events posted by tests) and never block. ``Escape`` or closing
the window sets ``quit_requested``; ``examples/play.py`` stops on it.

Keyboard (``KeyboardDriver``), documented mapping:

* Left / Right arrow held: the steering moves towards ``-steer_max`` / ``+steer_max``
  by ``steer_rate`` per step (``a_s = +1`` steers right); released, back to 0 at the same rate.
* Up arrow held: ``a_v = +throttle`` (gas); Down arrow held: ``a_v = -1`` (full brake, which the env
  scales to 0.8); both or neither: ``a_v = 0``.

Gamepad (``JoystickDriver``), SDL's Xbox mapping by default:

* left stick horizontal (axis 0): ``a_s`` = the stick's value past a dead zone, times ``steer_max``;
* right trigger (axis 5) throttle, left trigger (axis 4) brake; triggers rest at -1 and read
  ``(v + 1) / 2`` in ``[0, 1]``; ``a_v = throttle - brake``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


def _pygame():
    import pygame

    # only the video (event queue) system: pygame.init() would also open audio
    if not pygame.display.get_init():
        pygame.display.init()
    return pygame


@dataclass
class KeyboardDriver:
    """Arrow keys to ``[a_s, a_v]`` (see the module docstring for the mapping).

    Attributes:
        steer_max: steering at full left / right (in (0, 1]).
        steer_rate: steering change per step while a key is held or after release (in (0, 2]).
        throttle: gas while Up is held (in (0, 1]).
    """

    steer_max: float = 0.6
    steer_rate: float = 0.25
    throttle: float = 1.0
    name: str = "keyboard"

    def __post_init__(self) -> None:
        for attr, hi in (("steer_max", 1.0), ("steer_rate", 2.0), ("throttle", 1.0)):
            v = getattr(self, attr)
            if not 0 < v <= hi:
                raise ValueError(f"KeyboardDriver.{attr} must be in (0, {hi}], got {v!r}")
        self._held: set[str] = set()
        self._steer = 0.0
        self.quit_requested = False

    def params(self) -> dict:
        return {"steer_max": self.steer_max, "steer_rate": self.steer_rate, "throttle": self.throttle}

    def reset(self, env: Any = None, seed: int | None = None) -> None:
        _pygame()
        self._held.clear()
        self._steer = 0.0
        self.quit_requested = False

    def steer_towards(self, side: float) -> float:
        """The steering after one more step with Right (``side`` 1), Left (-1) or neither (0) held: it ramps
        towards ``side * steer_max`` by at most ``steer_rate``."""
        return self._steer + float(np.clip(side * self.steer_max - self._steer, -self.steer_rate, self.steer_rate))

    def handle(self, event: Any) -> None:
        """Update the held keys from one pygame event."""
        pg = _pygame()
        keys = {pg.K_LEFT: "left", pg.K_RIGHT: "right", pg.K_UP: "up", pg.K_DOWN: "down"}
        if event.type == pg.QUIT or (event.type == pg.KEYDOWN and event.key == pg.K_ESCAPE):
            self.quit_requested = True
        elif event.type == pg.KEYDOWN and event.key in keys:
            self._held.add(keys[event.key])
        elif event.type == pg.KEYUP and event.key in keys:
            self._held.discard(keys[event.key])

    def act(self, obs: dict | None = None, info: dict | None = None) -> np.ndarray:
        pg = _pygame()
        for event in pg.event.get():
            self.handle(event)
        self._steer = self.steer_towards(("right" in self._held) - ("left" in self._held))
        up, down = "up" in self._held, "down" in self._held
        a_v = 0.0 if up == down else (self.throttle if up else -1.0)
        return np.array([self._steer, a_v], dtype=np.float32)


@dataclass
class JoystickDriver:
    """An Xbox-style gamepad to ``[a_s, a_v]`` (see the module docstring for the mapping).

    Attributes:
        index: which joystick (pygame's device index).
        steer_axis, throttle_axis, brake_axis: axis numbers (SDL Xbox mapping by default).
        dead_zone: stick values with ``|v|`` below this read 0 (in [0, 1)).
        steer_max: steering at full stick (in (0, 1]).
        require_device: raise in ``reset`` if no joystick is connected (``False`` for event-only use).
    """

    index: int = 0
    steer_axis: int = 0
    throttle_axis: int = 5
    brake_axis: int = 4
    dead_zone: float = 0.08
    steer_max: float = 1.0
    require_device: bool = False
    name: str = "joystick"

    def __post_init__(self) -> None:
        if not 0 <= self.dead_zone < 1:
            raise ValueError(f"JoystickDriver.dead_zone must be in [0, 1), got {self.dead_zone!r}")
        if not 0 < self.steer_max <= 1:
            raise ValueError(f"JoystickDriver.steer_max must be in (0, 1], got {self.steer_max!r}")
        self._axes: dict[int, float] = {}
        self.joystick = None
        self.quit_requested = False

    def params(self) -> dict:
        return {"steer_axis": self.steer_axis, "throttle_axis": self.throttle_axis, "brake_axis": self.brake_axis,
                "dead_zone": self.dead_zone, "steer_max": self.steer_max}

    def reset(self, env: Any = None, seed: int | None = None) -> None:
        pg = _pygame()
        pg.joystick.init()
        if self.joystick is None and pg.joystick.get_count() > self.index:
            self.joystick = pg.joystick.Joystick(self.index)
        if self.joystick is None and self.require_device:
            raise RuntimeError(f"no joystick {self.index}: {pg.joystick.get_count()} connected")
        self._axes = {self.throttle_axis: -1.0, self.brake_axis: -1.0}  # triggers at rest
        self.quit_requested = False

    def handle(self, event: Any) -> None:
        """Update the axes from one pygame event."""
        pg = _pygame()
        if event.type == pg.QUIT or (event.type == pg.KEYDOWN and event.key == pg.K_ESCAPE):
            self.quit_requested = True
        elif event.type == pg.JOYAXISMOTION and getattr(event, "joy", self.index) == self.index:
            self._axes[int(event.axis)] = float(event.value)

    def act(self, obs: dict | None = None, info: dict | None = None) -> np.ndarray:
        pg = _pygame()
        for event in pg.event.get():
            self.handle(event)
        x = self._axes.get(self.steer_axis, 0.0)
        x = 0.0 if abs(x) < self.dead_zone else np.sign(x) * (abs(x) - self.dead_zone) / (1 - self.dead_zone)
        gas = (self._axes.get(self.throttle_axis, -1.0) + 1.0) / 2.0
        brake = (self._axes.get(self.brake_axis, -1.0) + 1.0) / 2.0
        a = np.array([self.steer_max * x, gas - brake], dtype=np.float32)
        return np.clip(a, -1.0, 1.0)
