"""The ``dsafe`` command line.

Every module in :mod:`dsafe_agents.commands` is one subcommand (``fit_dynamics.py``
is ``dsafe fit-dynamics``). A command module defines ``add_arguments(parser)``
and ``run(args) -> int``, and its docstring's first line is the help text. A flag is taken only as spelled in full
(no abbreviations), so every spelling of an option is the one its help shows.
Command modules import their heavy dependencies (torch, zarr, ...) inside
``run`` so that ``dsafe --help`` stays fast. Every flag's help shows its default once
(:class:`HelpFormatter`); ``dsafe --version`` prints the package version.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys

import dsafe_agents.commands as _commands
from dsafe_agents import __version__
from dsafe_agents.commands._common import plain


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Keeps the description's lines (a command's docstring, its reST markup stripped by :func:`plain`) and appends
    ``(default: ...)`` to a flag's help, once: not when the help already names its default, and not for a required
    flag, a switch or a default of ``None``."""

    def _format_text(self, text: str) -> str:
        return super()._format_text(plain(text))

    def _get_help_string(self, action: argparse.Action) -> str:
        text = plain(action.help or "")
        d = action.default
        if "default" in text.lower() or action.required or d is None or d is False or d is argparse.SUPPRESS \
                or (isinstance(d, (str, list, tuple)) and not d):
            return text
        if not action.option_strings and action.nargs not in (argparse.OPTIONAL, argparse.ZERO_OR_MORE):
            return text  # a required positional
        return f"{text} (default: {_shown(action)})"


def _shown(action: argparse.Action) -> str:
    """The default as it is typed: the items of a list space-separated for a flag of several values, and
    comma-separated for a flag of one comma-separated value."""
    d = action.default
    if isinstance(d, (list, tuple)):
        sep = " " if action.nargs in (argparse.ONE_OR_MORE, argparse.ZERO_OR_MORE) else ","
        return sep.join(str(x) for x in d).replace("%", "%%")
    return str(d).replace("%", "%%")


def _command_modules() -> dict[str, object]:
    mods = {}
    for info in sorted(pkgutil.iter_modules(_commands.__path__), key=lambda m: m.name):
        if info.name.startswith("_"):
            continue
        mods[info.name.replace("_", "-")] = importlib.import_module(f"{_commands.__name__}.{info.name}")
    return mods


def build_parser() -> argparse.ArgumentParser:
    """The ``dsafe`` parser with one subparser per command module."""
    parser = argparse.ArgumentParser(
        prog="dsafe",
        description="Diffusion-SAFE: shared-autonomy driving with diffusion models (paper reproduction).",
        allow_abbrev=False,
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}",
                        help="print the package version and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, mod in _command_modules().items():
        doc = (mod.__doc__ or "").strip().splitlines()
        p = sub.add_parser(
            name,
            help=plain(doc[0]) if doc else name,
            description=plain((mod.__doc__ or "").strip()),
            formatter_class=HelpFormatter,
            allow_abbrev=False,
        )
        p.set_defaults(_parser=p)  # a nested subcommand sets its own (add_subcommand)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``dsafe`` console script."""
    parser = build_parser()
    args, unknown = parser.parse_known_args(argv)
    if unknown:  # named by the (sub)command that was given them, with its usage
        getattr(args, "_parser", parser).error(f"unrecognized arguments: {' '.join(unknown)}")
    if getattr(args, "_run", None) is None:
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
