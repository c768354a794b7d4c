"""What the commands share: the configuration flags, the models' flags and usage errors.

Every command that runs the shared-autonomy loop takes its configuration the same way:

* ``--config FILE``: a (partial) configuration tree in JSON, e.g. the ``config.json`` a run wrote (its
  ``assist`` tree) or the one ``dsafe calibrate-trigger`` writes; fields it omits keep the shipped defaults;
* ``--set NAME=VALUE`` (repeatable), applied after ``--config``: one field by its dotted name, the same
  name as in Python (``SharedAutonomyConfig().override({"trigger.risk.threshold": 0.5})``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any


def usage_error(command: str, message: Any) -> SystemExit:
    """The exit of a usage error: status 2 and the message with the command's prefix (as argparse does)."""
    import sys

    print(f"dsafe {command}: error: {message}", file=sys.stderr)
    return SystemExit(2)


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """``--config FILE`` and ``--set NAME=VALUE`` (module docstring)."""
    parser.add_argument("--config", type=Path, default=None, metavar="FILE",
                        help="a (partial) shared-autonomy configuration tree in JSON; omitted fields are shipped")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="NAME=VALUE",
                        help="override one configuration field by its dotted name, e.g. "
                             "--set trigger.risk.threshold=0.5 (repeatable; `dsafe config --fields` lists them)")
    parser.add_argument("--device", default=None, metavar="{auto,cpu,cuda,cuda:N}",
                        help="where the networks of a decision run: --set runtime.device=DEVICE (default: shipped)")


def resolve_config(args: argparse.Namespace, command: str) -> Any:
    """The shared-autonomy configuration of ``--config`` and ``--set``, or a usage error naming the bad value."""
    from dsafe_agents import configuration
    from dsafe_agents.controller import SharedAutonomyConfig
    from dsafe_agents.devices import resolve_device

    try:
        cfg = SharedAutonomyConfig()
        if args.config is not None:
            try:
                data = json.loads(Path(args.config).read_text())
            except (OSError, ValueError) as e:
                raise ValueError(f"--config {args.config}: not a readable JSON file ({e})") from e
            if isinstance(data, dict) and isinstance(data.get("assist"), dict):
                data = data["assist"]  # the config.json of a benchmark or calibration run
            cfg = SharedAutonomyConfig.from_dict(data)
        device = getattr(args, "device", None)
        cfg = cfg.override(configuration.parse_assignments(
            [*args.overrides, *([f"runtime.device={device}"] if device is not None else [])]))
        resolve_device(cfg.runtime.device, "runtime.device")  # a GPU that is not there is named before any run
        return cfg
    except ValueError as e:
        raise usage_error(command, e) from e


def add_model_arguments(parser: argparse.ArgumentParser, *, copilot: bool = True) -> None:
    """``--evaluator``, ``--copilot`` and ``--dynamics`` (each defaults to the shipped file)."""
    parser.add_argument("--evaluator", type=Path, default=None, help="evaluator checkpoint (default: the shipped one)")
    if copilot:
        parser.add_argument("--copilot", type=Path, default=None, help="copilot checkpoint (default: the shipped one)")
    parser.add_argument("--dynamics", type=Path, default=None,
                        help="fitted surrogate JSON of `dsafe fit-dynamics` (default: the shipped one)")


def load_models(args: argparse.Namespace, config: Any) -> tuple[Any, Any, Any]:
    """The evaluator, copilot and surrogate of the model flags; where a flag is unset, the shipped ones that the
    shared-autonomy ``config``'s ``models`` section names."""
    from dsafe_agents.copilot import Copilot
    from dsafe_agents.evaluator import Evaluator
    from dsafe_agents.surrogate import BicycleModel

    ev_path, cp_path = args.evaluator, getattr(args, "copilot", None)
    ev, cp, dyn = config.models.load() if ev_path is None or cp_path is None else (None, None, None)
    ev = Evaluator.load(ev_path) if ev_path else ev
    cp = Copilot.load(cp_path) if cp_path else cp
    dyn = BicycleModel.load(args.dynamics) if args.dynamics else (dyn or BicycleModel.default())
    return ev, cp, dyn


def write_config(out: Path, config: Any, name: str = "config.json") -> Path:
    """Write the resolved configuration a run used (atomically)."""
    from dsafe_agents import configuration

    out.mkdir(parents=True, exist_ok=True)
    path = out / name
    tmp = path.with_name(f".{name}.tmp")
    tmp.write_text(json.dumps(configuration.to_dict(config), indent=1) + "\n")
    tmp.replace(path)
    return path


def add_executor_arguments(parser: argparse.ArgumentParser, workers: int = 2, what: str = "episodes") -> None:
    """``--backend``, ``--address`` and ``--workers``: where the command's independent jobs run."""
    from dsafe_agents.executors import EXECUTORS

    parser.add_argument("--backend", choices=list(EXECUTORS), default=None,
                        help=f"where the {what} run (default: this process for one worker, else processes)")
    parser.add_argument("--address", default=None,
                        help="--backend ray: 'auto' or 'ray://host:port' of a running cluster (default: a local one)")
    parser.add_argument("--workers", type=int, default=workers, help="worker processes (ray: workers of the cluster)")


def backend_of(args: argparse.Namespace) -> str:
    """``--backend``, or this process for one worker and a process pool for more."""
    return args.backend or ("local" if args.workers == 1 else "processes")


def executor_of(args: argparse.Namespace, command: str) -> Any:
    """The executor of ``--backend/--address/--workers`` (a usage error naming a bad option)."""
    from dsafe_agents.evaluation.sweeps import SweepOptions

    try:
        return SweepOptions(backend=backend_of(args), workers=args.workers, address=args.address).executor()
    except ValueError as e:
        raise usage_error(command, e) from e


def add_sweep_arguments(parser: argparse.ArgumentParser, workers: int = 2) -> None:
    """:func:`add_executor_arguments`, ``--fresh`` and ``--no-progress``: how a sweep of episodes runs and resumes."""
    add_executor_arguments(parser, workers)
    parser.add_argument("--fresh", action="store_true",
                        help="discard the finished episodes kept in --out/jobs instead of resuming from them")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def sweep_options(args: argparse.Namespace, command: str, part: str = "") -> Any:
    """The sweep options of the flags; finished episodes are kept in ``--out/jobs`` (resumed unless ``--fresh``)."""
    import shutil

    from dsafe_agents.evaluation.sweeps import SweepOptions

    store = Path(args.out) / "jobs" / part if part else Path(args.out) / "jobs"
    if getattr(args, "fresh", False) and store.exists():
        shutil.rmtree(store)
    try:
        opts = SweepOptions(backend=backend_of(args), workers=args.workers, address=args.address, store=store,
                            progress=not args.no_progress)
        opts.executor()  # a bad backend option is named before anything runs
    except ValueError as e:
        raise usage_error(command, e) from e
    return opts
