"""The files shipped with the package (``dsafe_agents/defaults``) and the shipped configuration.

``dsafe ship`` writes the folder: the evaluator and copilot checkpoints, the fitted surrogate
(``bicycle.json``), ``config.json`` (the shared-autonomy configuration the shipped models were
calibrated and measured with) and ``manifest.json`` (provenance, checksums, measured figures).

Every default of the shared-autonomy configuration tree is read from ``config.json`` through
:func:`shipped_field`; no default value is written anywhere else in the code.
"""

from __future__ import annotations

import functools
import hashlib
import json
from dataclasses import field
from pathlib import Path
from typing import Any

DEFAULTS_DIR = Path(__file__).parent / "defaults"
CONFIG_FILE = DEFAULTS_DIR / "config.json"


@functools.cache
def shipped_config() -> dict[str, Any]:
    """The shipped configuration tree (``dsafe_agents/defaults/config.json``), read once."""
    try:
        doc = json.loads(CONFIG_FILE.read_text())
    except (OSError, ValueError) as e:
        raise RuntimeError(f"{CONFIG_FILE}: the shipped configuration is missing or unreadable ({e})") from e
    if not isinstance(doc, dict):
        raise RuntimeError(f"{CONFIG_FILE}: expected a JSON object, got {type(doc).__name__}")
    return doc


def shipped(name: str) -> Any:
    """The shipped value of the dotted field ``name`` (e.g. ``"trigger.threshold"``)."""
    node: Any = shipped_config()
    for part in name.split("."):
        if not isinstance(node, dict) or part not in node:
            raise RuntimeError(f"{CONFIG_FILE}: no value for {name!r} (missing {part!r})")
        node = node[part]
    return node


def shipped_field(name: str) -> Any:
    """A dataclass field whose default is the shipped value of ``name`` (read when an instance is made)."""
    return field(default_factory=functools.partial(shipped, name))


def sha256(path: str | Path) -> str:
    """Hex SHA-256 of a file's bytes."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()
