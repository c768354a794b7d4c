"""What the commands share: the configuration, model and executor flags, the driver lists and usage errors.

Every command that runs the shared-autonomy loop takes its configuration the same way:

* ``--config FILE``: a (partial) configuration tree in JSON, e.g. the ``config.json`` a run wrote (its
  ``assist`` tree) or the one ``dsafe calibrate-trigger`` writes; fields it omits keep the shipped defaults;
* ``--set NAME=VALUE`` (repeatable), applied after ``--config``: one field by its dotted name, the same
  name as in Python (``SharedAutonomyConfig().override({"trigger.recovery.lookahead": 4})``).

Every command spells a notion one way: drivers as ``--drivers SPEC,SPEC`` (a human preset is ``human:<preset>``,
:func:`driver_list`), a drive's length as ``--max-steps``, a count of drives as ``--episodes``, optimiser steps as
``--train-steps``, a size preset as ``--budget NAME``; ``--backend local`` runs one worker.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path
from typing import Any

ONE_WORKER = 1  # the commands whose jobs run in this process unless asked otherwise
HUMAN = "human:"  # the prefix of a human preset's driver spec
THREADS = 1  # torch threads of a command that trains or samples: one is the fastest for these small models
_ROLE = re.compile(r":(?:mod|class|func|data|meth|attr|exc|obj):`(~?)([^`<]*?)\s*(?:<([^`>]+)>)?`")
_LITERAL = re.compile(r"``(.+?)``", re.DOTALL)


def plain(text: str) -> str:
    """``text`` (a docstring or a help) without its reST markup: ``:class:`~a.B``` is ``B``, a double-backquoted
    literal loses its backquotes and a ``::`` that opens a literal block is a colon."""
    def role(m: re.Match[str]) -> str:
        tilde, name, target = m.groups()
        if target:
            return name
        return name.rsplit(".", 1)[-1] if tilde else name

    text = _LITERAL.sub(r"\1", _ROLE.sub(role, text))
    return re.sub(r"(\S)::$", r"\1:", text, flags=re.MULTILINE)


def driver_list(text: str) -> tuple[str, ...]:
    """The driver specs of a comma-separated ``--drivers`` value (an argparse type; '' is none).

    Every name is checked as :func:`~dsafe_agents.drivers.make_driver` spells it; a bare human preset is refused with
    its ``human:<preset>`` spelling."""
    from dsafe_agents.drivers.human import PRESETS
    from dsafe_agents.drivers.registry import driver_specs

    specs = tuple(s.strip() for s in text.split(",") if s.strip())
    known = driver_specs()
    for s in specs:
        if s in PRESETS:
            raise argparse.ArgumentTypeError(f"{s!r} is a human preset: spell it human:{s}")
        if s not in known and not (s.startswith("sb3:") and len(s) > len("sb3:")):
            raise argparse.ArgumentTypeError(
                f"unknown driver {s!r}; expected comma-separated names of {', '.join(known)} or sb3:PATH.zip")
    return specs


def usage_error(command: str, message: Any) -> SystemExit:
    """The exit of a usage error: status 2 and the message with the command's prefix (as argparse does)."""
    import sys

    print(f"dsafe {command}: error: {message}", file=sys.stderr)
    return SystemExit(2)


def human_specs(presets: tuple[str, ...]) -> tuple[str, ...]:
    """The driver specs of human presets: ``human:<preset>``."""
    return tuple(f"{HUMAN}{p}" for p in presets)


def human_presets(specs: tuple[str, ...], flag: str) -> tuple[str, ...]:
    """The presets of ``human:<preset>`` driver specs (ValueError naming ``flag`` and any other driver)."""
    from dsafe_agents.drivers.human import PRESETS

    other = [s for s in specs if not s.startswith(HUMAN)]
    if other:
        raise ValueError(f"{flag} takes human presets only ({', '.join(human_specs(tuple(PRESETS)))}), "
                         f"got {other[0]!r}")
    return tuple(s.removeprefix(HUMAN) for s in specs)


def add_subcommand(sub: Any, parent: argparse.ArgumentParser, name: str, summary: str,
                   description: str) -> argparse.ArgumentParser:
    """A nested subcommand (``dsafe train encoder``) with its one-line ``summary`` and a ``description``."""
    p = sub.add_parser(name, help=summary, description=f"{summary[0].upper()}{summary[1:]}.\n\n{description}",
                       formatter_class=parent.formatter_class, allow_abbrev=False)
    p.set_defaults(_parser=p)
    return p


def add_threads_argument(parser: argparse.ArgumentParser) -> None:
    """``--threads N``: torch threads of this process."""
    parser.add_argument("--threads", type=int, default=THREADS,
                        help="torch threads (one is the fastest for these small models)")


def threads_of(args: argparse.Namespace, command: str) -> int:
    """``--threads``, or a usage error naming a count below one."""
    if args.threads < 1:
        raise usage_error(command, f"--threads must be >= 1, got {args.threads}")
    return args.threads


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """``--config FILE`` and ``--set NAME=VALUE`` (module docstring)."""
    parser.add_argument("--config", type=Path, default=None, metavar="FILE",
                        help="a (partial) shared-autonomy configuration tree in JSON; omitted fields are shipped")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="NAME=VALUE",
                        help="override one configuration field by its dotted name, e.g. "
                             "--set trigger.recovery.lookahead=4 (repeatable; `dsafe config --fields` lists them)")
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
        overrides = configuration.parse_assignments(
            [*args.overrides, *([f"runtime.device={device}"] if device is not None else [])])
        cfg = cfg.override(overrides)
        resolve_device(cfg.runtime.device, "runtime.device")  # a GPU that is not there is named before any run
        for name, why in cfg.unread(overrides).items():
            print(f"dsafe {command}: warning: --set {name} changes nothing: {why}", file=sys.stderr)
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


def add_executor_arguments(parser: argparse.ArgumentParser, *, workers: int, what: str = "episodes") -> None:
    """``--backend``, ``--address`` and ``--workers``: where the command's independent jobs run.

    ``--workers`` left out is ``workers``, or one with ``--backend local`` (:func:`workers_of`)."""
    from dsafe_agents.executors import EXECUTORS

    parser.add_argument("--backend", choices=list(EXECUTORS), default=None,
                        help=f"where the {what} run (default: this process for one worker, else processes)")
    parser.add_argument("--address", default=None,
                        help="--backend ray: 'auto' or 'ray://host:port' of a running cluster (default: a local one)")
    parser.add_argument("--workers", type=int, default=None,
                        help=f"worker processes (ray: workers of the cluster; default: {workers}, "
                             f"{ONE_WORKER} with --backend local)")
    parser.set_defaults(default_workers=workers)


def _workers(args: argparse.Namespace) -> int:
    if args.workers is not None:
        return args.workers
    return ONE_WORKER if args.backend == "local" else args.default_workers


def workers_of(args: argparse.Namespace, command: str) -> int:
    """``--workers`` as given; left out, one for ``--backend local`` and the command's default otherwise (a usage
    error for ``--backend local`` with more than one)."""
    workers = _workers(args)
    if args.backend == "local" and workers != ONE_WORKER:
        raise usage_error(command, f"--backend local runs the jobs in this process, one at a time: --workers must "
                                   f"be {ONE_WORKER} (or left out), got {workers}")
    return workers


def backend_of(args: argparse.Namespace) -> str:
    """``--backend``, or this process for one worker and a process pool for more."""
    return args.backend or ("local" if _workers(args) == ONE_WORKER else "processes")


def _options(args: argparse.Namespace, command: str, **kw: Any) -> tuple[Any, Any]:
    """The sweep options of ``--backend/--address/--workers`` and their executor (a usage error naming a bad
    option, before anything runs)."""
    from dsafe_agents.evaluation.sweeps import SweepOptions

    workers = workers_of(args, command)
    try:
        opts = SweepOptions(backend=backend_of(args), workers=workers, address=args.address, **kw)
        return opts, opts.executor()
    except ValueError as e:
        raise usage_error(command, e) from e


def executor_of(args: argparse.Namespace, command: str) -> Any:
    """The executor of ``--backend/--address/--workers`` (a usage error naming a bad option)."""
    return _options(args, command)[1]


def add_sweep_arguments(parser: argparse.ArgumentParser, *, workers: int) -> None:
    """:func:`add_executor_arguments`, ``--fresh`` and ``--no-progress``: how a sweep of episodes runs and resumes."""
    add_executor_arguments(parser, workers=workers)
    parser.add_argument("--fresh", action="store_true",
                        help="discard the finished episodes kept in --out/jobs instead of resuming from them")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def sweep_options(args: argparse.Namespace, command: str, part: str = "") -> Any:
    """The sweep options of the flags; finished episodes are kept in ``--out/jobs`` (resumed unless ``--fresh``)."""
    import shutil

    store = Path(args.out) / "jobs" / part if part else Path(args.out) / "jobs"
    opts = _options(args, command, store=store, progress=not args.no_progress)[0]  # a bad option deletes nothing
    if getattr(args, "fresh", False) and store.exists():
        shutil.rmtree(store)
    return opts
