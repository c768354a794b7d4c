"""Print the shared-autonomy configuration: the shipped defaults with ``--config`` and ``--set`` applied.

``dsafe config`` prints the resolved tree as JSON (what a run writes as ``config.json``);
``dsafe config --fields`` lists every field by its dotted name, with its type, its value and its
documentation, the names ``--set NAME=VALUE`` takes.
"""

from __future__ import annotations

import argparse

from dsafe_agents.commands._common import add_config_arguments, resolve_config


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
    for name, annotation, _ in leaves(cfg):
        kind = getattr(annotation, "__name__", str(annotation))
        print(f"{name} ({kind}) = {json.dumps(get_field(cfg, name))}")
        if docs.get(name):
            print(f"    {docs[name]}")
    return 0
