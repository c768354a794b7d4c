"""Shared test set-up: headless pygame (set by the tests, never by the library), one torch thread, tiny models."""

import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")

import pytest  # noqa: E402
import torch  # noqa: E402

TINY_UNET = {"channels": (8, 16), "n_groups": 4}


def centerline_store(path, *, episodes: int, max_steps: int, seed: int = 0):
    """A demonstration store at ``path`` of ``episodes`` drives of the centreline driver (seeds ``seed``..), with
    images."""
    import gymnasium as gym

    import dsafe_env  # noqa: F401
    from dsafe_agents.data.rollout import run_episode
    from dsafe_agents.data.store import DemoWriter
    from dsafe_agents.drivers import CenterlineDriver

    env = gym.make("DSafeCarRacing-v0")
    w = DemoWriter.open(path, "DSafeCarRacing-v0", {})
    d, s = w.driver_index("centerline", {}), w.collection_index({"test": 1})
    for ep_seed in range(seed, seed + episodes):
        w.append(run_episode(env, CenterlineDriver(), ep_seed, record=True, max_steps=max_steps), d, s)
    env.close()
    return path


@pytest.fixture
def sigint_at_update(monkeypatch):
    """``arm(n)``: a Ctrl-C (SIGINT) right after the n-th EMA update of the training loop, inside step n;
    ``arm(None)`` restores the loop."""
    import signal

    from dsafe_agents.training import EMA

    orig, calls = EMA.update, [0]

    def update(self, model):
        orig(self, model)
        calls[0] += 1
        if calls[0] == at[0]:
            os.kill(os.getpid(), signal.SIGINT)

    at = [None]

    def arm(n):
        at[0], calls[0] = n, 0
        monkeypatch.setattr(EMA, "update", orig if n is None else update)

    return arm


@pytest.fixture(autouse=True, scope="session")
def _one_thread():
    """Small tensors on a shared 2-core machine: one torch thread is the fastest and the kindest."""
    prev = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(prev)


@pytest.fixture
def tiny_models():
    """``make(ev_t_pred=12, cp_t_pred=8, t_obs=4, steps=3)``: an untrained evaluator and copilot without vision,
    seeded, small enough for end-to-end runs of the commands."""
    from dsafe_agents.copilot import Copilot, CopilotConfig
    from dsafe_agents.diffusion.unet import UNetConfig
    from dsafe_agents.evaluator import Evaluator, EvaluatorConfig

    def make(ev_t_pred: int = 12, cp_t_pred: int = 8, t_obs: int = 4, steps: int = 3):
        torch.manual_seed(0)
        unet = UNetConfig(**TINY_UNET)
        ev = Evaluator(EvaluatorConfig(t_obs=t_obs, t_pred=ev_t_pred, use_vision=False, num_diffusion_steps=steps,
                                       unet=unet))
        cp = Copilot(CopilotConfig(t_obs=t_obs, t_pred=cp_t_pred, use_vision=False, num_diffusion_steps=steps,
                                   unet=unet))
        return ev.eval(), cp.eval()

    return make


@pytest.fixture
def usage_error(capsys):
    """``usage_error(argv) -> stderr``: runs ``dsafe *argv`` and checks it is a usage error: exit status 2 and
    ``dsafe <command>: error: `` (or ``dsafe <command> <subcommand>: error: ``) on stderr, raised as SystemExit
    or returned."""
    import re

    from dsafe_agents.cli import main

    def run(argv: list[str]) -> str:
        capsys.readouterr()
        try:
            rc = main(argv)
        except SystemExit as e:
            rc = e.code
        err = capsys.readouterr().err
        assert rc == 2, err
        assert re.search(rf"^dsafe {re.escape(argv[0])}( [a-z-]+)?: error: ", err, re.MULTILINE), err
        return err

    return run


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Tests marked ``slow`` run first, so that the other workers share the rest while they run."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)
