"""Print the shared-autonomy configuration: the shipped defaults with ``--config`` and ``--set`` applied.

``dsafe config`` prints the resolved tree as JSON (what a run writes as ``config.json``);
``dsafe config --fields`` lists every field by its dotted name, with its type, its value and its
documentation, the names ``--set NAME=VALUE`` takes. A field whose documentation names a
registry (the handover methods, the triggers) lists the registry's names.
"""

from __future__ import annotations

import argparse
import importlib
import re
from typing import Any

from dsafe_agents.commands._common import add_config_arguments, plain, resolve_config

_DATA = re.compile(r":data:`~?([\w.]+)`")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_arguments(parser)
    parser.add_argument("--fields", action="store_true", help="list every field with its type, value and meaning")


def run(args: argparse.Namespace) -> int:
    import json

    from dsafe_agents.configuration import field_docs, get_field, leaves

    cfg = resolve_config(args, "config")
    if not args.fields:
        print(json.dumps(cfg.to_dict(), indent=1))
        return 0
    docs = field_docs(type(cfg))
    modules = _config_modules(type(cfg))
    for name, annotation, _ in leaves(cfg):
        kind = getattr(annotation, "__name__", str(annotation))
        print(f"{name} ({kind}) = {json.dumps(get_field(cfg, name))}")
        if docs.get(name):
            print(f"    {plain(with_names(docs[name], modules))}")
    return 0


def _config_modules(cls: type) -> list[str]:
    """The modules of ``cls`` and of every config class in its tree, where an unqualified ``:data:`` name lives."""
    import dataclasses
    import typing

    out = [cls.__module__]
    for hint in typing.get_type_hints(cls).values():
        if isinstance(hint, type) and dataclasses.is_dataclass(hint):
            out += [m for m in _config_modules(hint) if m not in out]
    return out


def with_names(doc: str, modules: list[str]) -> str:
    """``doc`` with each ``:data:`` registry of names (a dict or a sequence of strings) followed by its names."""
    def names(m: re.Match[str]) -> str:
        target = m.group(1)
        value = _lookup(target, modules)
        if isinstance(value, (dict, list, tuple, frozenset, set)) and value and all(isinstance(k, str) for k in value):
            return f"{target.rsplit('.', 1)[-1]} ({', '.join(value)})"
        return m.group(0)

    return _DATA.sub(names, doc)


def _lookup(target: str, modules: list[str]) -> Any:
    """The value of the dotted ``target`` (``pkg.mod.NAME``), or of ``NAME`` in the first of ``modules`` having it."""
    module, _, attr = target.rpartition(".")
    for candidate in ([module] if module else modules):
        try:
            mod = importlib.import_module(candidate)
        except ImportError:
            continue
        if hasattr(mod, attr):
            return getattr(mod, attr)
    return None
