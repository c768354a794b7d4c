"""The `dsafe` command line: --version, help text that shows each default once, usage errors with the prefix."""

import argparse
import re

import pytest

import dsafe_agents
from dsafe_agents.cli import HelpFormatter, build_parser, main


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
