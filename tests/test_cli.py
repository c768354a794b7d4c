"""The `dsafe` command line: --version, help text that shows each default once, usage errors with the prefix.

One CLI dialect: the same flag names and list syntax in every command, help without reST markup, flag defaults
read from the library, and the bad inputs a new user tries ending in a usage error (exit 2), never a traceback or
a store of idle data.
"""

from __future__ import annotations

import argparse
import ast
import json
import os
import re
from pathlib import Path

import pytest

import dsafe_agents
from dsafe_agents.cli import HelpFormatter, build_parser, main
from dsafe_agents.commands._common import driver_list, plain, workers_of


def _parsers():
    """``(name, parser)`` of ``dsafe`` and of every (nested) subcommand."""

    def walk(parser, name):
        yield name, parser
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for sub, p in action.choices.items():
                    yield from walk(p, f"{name} {sub}")

    return list(walk(build_parser(), "dsafe"))


def _flags(parser):
    return [a for a in parser._actions
            if not isinstance(a, (argparse._HelpAction, argparse._VersionAction, argparse._SubParsersAction))]


def test_version_prints_the_package_version(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0
    assert capsys.readouterr().out.strip() == f"dsafe {dsafe_agents.__version__}"


def test_every_flag_has_help_and_shows_its_default_once():
    parsers = _parsers()
    assert {"dsafe train encoder", "dsafe eval copilot", "dsafe pipeline", "dsafe collect"} <= {n for n, _ in parsers}
    for name, parser in parsers:
        text = parser.format_help()
        assert "(default: None)" not in text, name
        formatter = parser._get_formatter()
        for action in _flags(parser):
            flag = f"{name} {'/'.join(action.option_strings) or action.dest}"
            assert action.help, f"{flag} has no help"
            shown = formatter._expand_help(action)
            assert len(re.findall(r"\bdefault\b", shown, re.IGNORECASE)) <= 1, f"{flag}: {shown}"
            if action.required:
                assert "(default:" not in shown, f"{flag} is required: {shown}"


def test_the_formatter_appends_a_default_only_where_it_means_something():
    p = argparse.ArgumentParser(formatter_class=HelpFormatter)
    p.add_argument("--steps", type=int, default=0, help="optimiser steps")
    p.add_argument("--channels", type=int, nargs="+", default=[32, 64], help="channels")
    p.add_argument("--rates", default=(0.1, 0.5), help="comma-separated rates")
    p.add_argument("--out", required=True, help="run folder")
    p.add_argument("--model", default=None, help="a checkpoint (default: the shipped one)")
    p.add_argument("--fast", action="store_true", help="go fast")
    p.add_argument("--name", default="", help="a name")
    p.add_argument("--pct", type=float, default=5.0, help="share in %%")
    text = " ".join(p.format_help().split())
    assert "optimiser steps (default: 0)" in text  # a zero default is a default
    assert "channels (default: 32 64)" in text and "comma-separated rates (default: 0.1,0.5)" in text
    assert "run folder" in text and "the shipped one)" in text and text.count("default") == 5
    assert "share in % (default: 5.0)" in text


def test_help_lists_every_driver_name():
    from dsafe_agents.drivers.registry import driver_specs

    collect = dict(_parsers())["dsafe collect"]
    text = " ".join(collect.format_help().split())
    for name in driver_specs():
        assert name in text, name


@pytest.mark.parametrize("argv, message", [
    (["train", "encoder", "--data", "a.zarr", "--out", "{tmp}/o", "--threads", "0"], "--threads must be >= 1, got 0"),
    (["train", "copilot", "--data", "a.zarr", "--out", "{tmp}/o", "--no-vision", "--val-fraction", "1"],
     r"val_fraction must be in \[0, 1\), got 1.0"),
    (["eval", "evaluator", "--checkpoint", "{tmp}/no.pt", "--data", "a.zarr", "--samples", "0"],
     "samples must be an integer >= 1, got 0"),
    (["fit-dynamics", "--data", "a.zarr", "--out", "{tmp}/o.json", "--val-fraction", "1.5"],
     r"val_fraction must be in \(0, 1\), got 1.5"),
    (["collect", "--episodes", "0", "--out", "{tmp}/o.zarr"], "episodes must be an integer >= 1, got 0"),
    (["convert", "--zarr-format", "2", "{tmp}/missing.zarr", "{tmp}/o.zarr"], "missing.zarr"),
    (["map-from-photo", "{tmp}/photo.jpg", "--markers", "{tmp}/none.json", "--out", "{tmp}/o.npz"],
     "markers file .*none.json.* does not exist"),
    (["ship", "--out", "{tmp}/o"], "pass --run or --evaluator"),
    (["config", "--set", "trigger.no_such_field=1"], "no_such_field"),
    (["pipeline", "--out", "{tmp}/o", "--workers", "0"], "workers must be an integer >= 1, got 0"),
    (["ablate", "--out", "{tmp}/o", "--eval-data", "{tmp}/none.zarr"], "store not found: .*none.zarr"),
    (["benchmark", "--drivers", "", "--handover-drivers", "", "--start-states", "-1", "--out", "{tmp}/o"],
     "--start-states must be an integer >= 0"),
    (["train", "encoder", "--out", "{tmp}/o"], "the following arguments are required: --data"),  # argparse's own
])
def test_usage_errors_exit_2_with_the_command_prefix(tmp_path, usage_error, argv, message):
    err = usage_error([a.replace("{tmp}", str(tmp_path)) for a in argv])
    assert re.search(message, err), err
    assert list(tmp_path.iterdir()) == []  # nothing written


ROOT = Path(__file__).resolve().parent.parent
# flags with one name everywhere: a list of drivers is --drivers SPEC,SPEC; a drive length --max-steps; a count of
# drives --episodes; optimiser steps --train-steps; a preset size --budget NAME
RETIRED = ("--driver", "--humans", "--drive-steps", "--bench-steps", "--steps", "--seeds", "--batch", "--quick")
MARKUP = re.compile(r"``|:(mod|class|func|data|meth|attr|exc|obj):`")


def _flag(parser: argparse.ArgumentParser, name: str) -> argparse.Action | None:
    return next((a for a in parser._actions if name in a.option_strings), None)


def test_no_help_shows_rest_markup_and_every_subcommand_has_a_description():
    for name, parser in _parsers():
        text = parser.format_help()
        assert not MARKUP.search(text), f"{name}: {MARKUP.search(text).group(0)!r} in its --help"
        if name != "dsafe":
            assert parser.description, f"{name} has no description"


def test_plain_strips_roles_and_literals():
    assert plain(":class:`~dsafe_agents.a.B` and :func:`f <dsafe_agents.g>`") == "B and f"
    assert plain("``--config`` FILE, :data:`TRIGGERS`") == "--config FILE, TRIGGERS"
    assert plain("Examples::\n\n    dsafe x") == "Examples:\n\n    dsafe x"


def test_config_fields_have_no_markup_and_the_method_lists_its_names(capsys):
    from dsafe_agents.controller.methods import METHODS

    assert main(["config", "--fields"]) == 0
    text = capsys.readouterr().out
    assert not MARKUP.search(text), MARKUP.search(text).group(0)
    method = text[text.index("method (str)"):].splitlines()[1]
    assert all(name in method for name in METHODS), method


def test_every_command_spells_each_notion_one_way():
    drivers = []
    for name, parser in _parsers():
        for old in RETIRED:
            assert _flag(parser, old) is None, f"{name} still has {old}"
        assert not parser.allow_abbrev, f"{name} takes abbreviated flags"
        if (action := _flag(parser, "--drivers")) is not None:
            assert action.type is driver_list and action.nargs is None, f"{name} --drivers is not SPEC,SPEC"
            drivers.append(name)
    assert {"dsafe collect", "dsafe benchmark", "dsafe calibrate-trigger", "dsafe fit-recovery-surrogate"} <= set(
        drivers)


@pytest.mark.parametrize("argv, old", [
    (["collect", "--out", "{tmp}/o.zarr", "--driver", "expert"], "--driver"),
    (["collect", "--out", "{tmp}/o.zarr", "--drivers", "expert", "human:novice"], "human:novice"),  # space-separated
    (["benchmark", "--out", "{tmp}/o", "--humans", "distracted"], "--humans"),
    (["benchmark", "--out", "{tmp}/o", "--drive-steps", "40"], "--drive-steps"),
    (["demo", "--out", "{tmp}/o", "--bench-steps", "40"], "--bench-steps"),
    (["train", "encoder", "--data", "a.zarr", "--out", "{tmp}/o", "--steps", "5"], "--steps"),
    (["eval", "evaluator", "--checkpoint", "a.pt", "--data", "a.zarr", "--batch", "4"], "--batch"),
    (["pipeline", "--out", "{tmp}/o", "--quick"], "--quick"),
    (["fit-recovery-surrogate", "--out", "{tmp}/o.pt", "--seeds", "3"], "--seeds"),
    (["ablate", "--out", "{tmp}/o", "--steps", "2"], "--steps"),
])
def test_the_retired_spellings_are_refused_by_name(tmp_path, usage_error, argv, old):
    err = usage_error([a.replace("{tmp}", str(tmp_path)) for a in argv])  # "dsafe <command>: error: ..."
    assert f"unrecognized arguments: {old}" in err, err
    assert list(tmp_path.iterdir()) == []


SHORT_WINDOW = json.dumps({"render_mode": "human", "max_episode_steps": 5})


@pytest.mark.parametrize("argv, message", [
    (["collect", "--out", "{tmp}/o.zarr", "--drivers", "distracted"], "is a human preset: spell it human:distracted"),
    (["collect", "--out", "{tmp}/o.zarr", "--drivers", "expert,expret"], "unknown driver 'expret'"),
    (["collect", "--out", "{tmp}/o.zarr", "--drivers", "keyboard"], "a person drives it in a window"),
    (["collect", "--out", "{tmp}/o.zarr", "--drivers", "joystick"], "a person drives it in a window"),
    (["collect", "--out", "{tmp}/o.zarr", "--drivers", "joystick", "--env-kwargs", SHORT_WINDOW],
     "no joystick 0: 0 connected; connect a gamepad"),
    (["collect", "--out", "{tmp}/o.zarr", "--drivers", "keyboard", "--env-kwargs", SHORT_WINDOW, "--workers", "2"],
     "collect it with --backend local"),
    (["benchmark", "--out", "{tmp}/o", "--handover-drivers", "expert"], "takes human presets only"),
    (["benchmark", "--out", "{tmp}/o", "--handover-drivers", "aggressive"], "spell it human:aggressive"),
    (["benchmark", "--out", "{tmp}/o", "--backend", "local", "--workers", "2"], "--workers must be 1"),
    (["collect", "--out", "{tmp}/o.zarr", "--backend", "local", "--workers", "3"], "--workers must be 1"),
])
def test_bad_inputs_are_usage_errors_and_write_nothing(tmp_path, usage_error, argv, message):
    err = usage_error([a.replace("{tmp}", str(tmp_path)) for a in argv])
    assert message in err, err
    assert list(tmp_path.iterdir()) == []


def test_backend_local_runs_one_worker_without_workers_1():
    parser = build_parser()
    for command in (["benchmark"], ["calibrate-trigger", "--out", "o"], ["collect", "--out", "o.zarr"]):
        args = parser.parse_args([*command, "--backend", "local"])
        assert workers_of(args, command[0]) == 1, command
    assert workers_of(parser.parse_args(["benchmark"]), "benchmark") == 2  # the drives' workers otherwise


def _flag_defaults(path: Path) -> list[tuple[str, object]]:
    """``(flag, literal default)`` of every ``add_argument`` call in ``path`` whose default is a number."""
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Call) and getattr(node.func, "attr", "") == "add_argument" and node.args:
            for kw in node.keywords:
                if kw.arg == "default" and isinstance(kw.value, ast.Constant) \
                        and isinstance(kw.value.value, (int, float)) and not isinstance(kw.value.value, bool):
                    out.append((getattr(node.args[0], "value", "?"), kw.value.value))
    return out


# a number a flag may default to in the command itself: 0 (the part is off) and the flags whose value no library
# function has a default for
OWN_DEFAULTS = {("map_from_photo.py", "--resolution")}


def test_no_command_repeats_a_library_default():
    repeated = [f"{p.name} {flag}={value}" for p in sorted((ROOT / "dsafe_agents" / "commands").glob("*.py"))
                for flag, value in _flag_defaults(p) if value != 0 and (p.name, flag) not in OWN_DEFAULTS]
    assert not repeated, f"flags whose default is a literal, not the library's: {repeated}"


def test_flag_defaults_are_the_library_defaults():
    from dsafe_agents.baselines import BETConfig, LSTMGMMConfig
    from dsafe_agents.copilot import CopilotConfig
    from dsafe_agents.evaluation.benchmark import BenchmarkConfig
    from dsafe_agents.evaluation.drives import DrivesConfig
    from dsafe_agents.evaluator import EvaluatorConfig
    from dsafe_agents.training import TrainConfig

    parser = build_parser()
    bench = parser.parse_args(["benchmark"])
    assert (bench.seed, bench.max_steps, bench.episodes) == (DrivesConfig.seed, DrivesConfig.max_steps,
                                                             DrivesConfig.episodes)
    assert bench.handover_max_steps == BenchmarkConfig.max_steps
    assert bench.handover_drivers == tuple(f"human:{h}" for h in BenchmarkConfig.humans)
    for role, cfg in (("evaluator", EvaluatorConfig), ("copilot", CopilotConfig)):
        args = parser.parse_args(["train", role, "--data", "a.zarr", "--out", "o"])
        assert (args.t_obs, args.t_pred) == (cfg.t_obs, cfg.t_pred), role
        assert (args.warmup_steps, args.val_every) == (TrainConfig.warmup_steps, TrainConfig.val_every)
        assert (args.num_bins, args.num_modes) == (BETConfig.num_bins, LSTMGMMConfig.num_modes)


def _play():
    import importlib.util

    spec = importlib.util.spec_from_file_location("play", ROOT / "examples" / "play.py")
    play = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(play)
    return play


@pytest.mark.parametrize("argv, message", [
    (["--input", "joystick"], "--input joystick: no joystick 0: 0 connected"),
    (["--assist", "--method", "bogus"], "invalid choice: 'bogus'"),
    (["--episodes", "0"], "--episodes must be >= 1, got 0"),
    (["--env-kwargs", "{bad"], "--env-kwargs must be a JSON object"),
])
def test_play_example_bad_inputs_are_usage_errors(capsys, argv, message):
    assert os.environ.get("SDL_VIDEODRIVER") == "dummy"  # no window, no pad
    with pytest.raises(SystemExit) as e:
        _play().main(argv)
    err = capsys.readouterr().err
    assert e.value.code == 2 and message in err, err


def test_a_set_the_resolved_loop_never_reads_warns_by_name(capsys):
    assert main(["config", "--set", "trigger.risk.threshold=0.5", "--set", "margin.clearance=0.4"]) == 0
    err = capsys.readouterr().err
    assert "--set trigger.risk.threshold changes nothing" in err and "recoverability" in err
    assert "margin.clearance" not in err
    assert main(["config", "--set", "trigger.kind=risk", "--set", "trigger.risk.threshold=0.5"]) == 0
    assert "warning" not in capsys.readouterr().err
