"""SharedAutonomyWrapper: any agent or script becomes the "human" of Diffusion-SAFE (paper Sec. II-A, II-E).

```python
env = SharedAutonomyWrapper(gym.make("DSafeCarRacing-v0"))     # the package's shipped models
obs, info = env.reset(seed=0)
obs, reward, terminated, truncated, info = env.step(human_action)
info["executed_action"], info["assist"]["phase"], info["assist"]["rho"]
```

A thin :class:`gymnasium.Wrapper` over :class:`~dsafe_agents.controller.SharedAutonomyController`: its
actions are the human's, the controller decides what is executed, and ``info`` reports it
(``human_action``, ``executed_action``, ``assist``). Spaces are the env's. The env must have the DSafe
contract: a ``Dict`` observation with ``image`` and ``state``, a 2-D ``Box`` action and a safety
certificate at ``env.unwrapped.certificate`` (``DSafeCarRacing-v0``, ``DSafeMapTrack-v0``).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch

from dsafe_agents.controller import SharedAutonomyConfig, SharedAutonomyController
from dsafe_agents.surrogate import BicycleModel

PLAN_COLOURS = {"copilot plan": (40, 120, 255), "human plan": (255, 140, 0)}


def check_dsafe_contract(env: gym.Env) -> None:
    """TypeError saying what is missing when ``env`` lacks the DSafe contract (module docstring)."""
    problems = []
    obs = env.observation_space
    if not isinstance(obs, gym.spaces.Dict) or not {"image", "state"} <= set(obs.spaces):
        problems.append(f"a Dict observation space with 'image' and 'state' (got {obs})")
    act = env.action_space
    if not isinstance(act, gym.spaces.Box) or act.shape != (2,):
        problems.append(f"a Box action space of shape (2,) = [steer, longitudinal] (got {act})")
    if not hasattr(env.unwrapped, "certificate"):
        problems.append(f"a safety certificate at env.unwrapped.certificate ({type(env.unwrapped).__name__} has none)")
    if problems:
        raise TypeError("SharedAutonomyWrapper needs an env with the DSafe contract (e.g. "
                        "gym.make('DSafeCarRacing-v0')): it lacks " + "; ".join(problems))


class SharedAutonomyWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Diffusion-SAFE shared autonomy around an env with the DSafe contract (module docstring).

    Args:
        env: the env (``gym.make("DSafeCarRacing-v0")`` or ``DSafeMapTrack-v0``).
        evaluator: human-intent model; default the shipped one.
        copilot: the diffusion copilot; default the shipped one.
        dynamics: the surrogate ``F_hat``; default the shipped fitted one.
        method: shortcut for ``config.method``.
        config: :class:`~dsafe_agents.controller.SharedAutonomyConfig` (default: the shipped one).
    """

    def __init__(self, env: gym.Env, evaluator: Any = None, copilot: Any = None, dynamics: Any = None,
                 method: str | None = None, config: SharedAutonomyConfig | None = None) -> None:
        gym.utils.RecordConstructorArgs.__init__(
            self, evaluator=evaluator, copilot=copilot, dynamics=dynamics, method=method, config=config
        )
        gym.Wrapper.__init__(self, env)
        check_dsafe_contract(env)
        cfg = config or SharedAutonomyConfig()
        if method is not None:
            cfg = cfg.override({"method": method})
        if evaluator is None or copilot is None:
            d_ev, d_cp, d_dyn = cfg.models.load()
            evaluator = evaluator if evaluator is not None else d_ev
            copilot = copilot if copilot is not None else d_cp
            dynamics = dynamics if dynamics is not None else d_dyn
        if dynamics is None:
            dynamics = BicycleModel.default()
        self.controller = SharedAutonomyController(evaluator, copilot, dynamics, config=cfg)
        self._obs: dict[str, np.ndarray] | None = None

    @property
    def config(self) -> SharedAutonomyConfig:
        return self.controller.config

    @property
    def fallbacks(self) -> int:
        """Steps at which a model failure made the controller fall back (continue a plan or brake)."""
        return self.controller.fallbacks

    def request_takeover(self) -> None:
        """Start assistance at the next replanning instant, whatever the risk (ignored while already assisting)."""
        self.controller.request_takeover()

    def decision_context(self) -> dict[str, Any]:
        """What the next replan would see (:meth:`SharedAutonomyController.context`)."""
        return self.controller.context()

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self.controller.reset(certificate=self.env.unwrapped.certificate, seed=seed)
        self.controller.observe(obs)
        self._obs = obs
        info = dict(info)
        info["assist"] = self.controller.assist_info().to_dict()
        return obs, info

    def step(self, human_action: Any):
        if self._obs is None:
            raise RuntimeError("SharedAutonomyWrapper.step() called before reset()")
        decision = self.controller.decide(human_action)
        obs, reward, terminated, truncated, info = self.env.step(decision.action)
        self.controller.observe(obs)
        self._obs = obs
        info = dict(info)
        info["human_action"] = decision.human_action
        info["executed_action"] = decision.action
        info["assist"] = decision.assist.to_dict()
        return obs, reward, terminated, truncated, info

    def draw_plans(self, assist: dict[str, Any] | None = None) -> None:
        """Overlay the copilot plan (blue), the human-intent plan (orange) and its end pose as a shadow car.

        Plans are rolled out from the car's state through ``F_hat``; they show only while assistance is
        active. Pass ``info["assist"]`` of the last step (default: the controller's current plans).
        """
        u = self.env.unwrapped
        a = assist if assist is not None else self.controller.assist_info().to_dict()
        state = torch.as_tensor(u.car_state(), dtype=torch.float32)
        for name, key in (("copilot plan", "plan"), ("human plan", "human_plan")):
            plan = a[key]
            if plan is None or not a["active"]:
                u.set_overlay(name, None)
                if name == "human plan":
                    u.set_overlay("shadow car", None)
                continue
            with torch.no_grad():
                poses = self.controller.dynamics.rollout(state, torch.as_tensor(plan, dtype=torch.float32)).numpy()
            u.set_overlay(name, poses[:, :2], color=PLAN_COLOURS[name], width=2)
            if name == "human plan":
                u.set_overlay("shadow car", poses[-1], kind="car", color=PLAN_COLOURS[name], width=1)
