"""Checkpoint files: atomic ``torch.save`` of plain dicts and a checked ``torch.load(weights_only=True)``.

Every checkpoint is a dict with ``format`` (which kind of file), ``format_version`` and
whatever tensors / plain config the model needs; no pickled classes.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

import torch


def save_checkpoint(payload: dict[str, Any], path: str | os.PathLike) -> Path:
    """Write ``payload`` to ``path`` atomically (temp file in the same folder, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(payload, f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; a checkpoint is an ordinary file
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def load_checkpoint(path: str | os.PathLike, fmt: str, version: int) -> dict[str, Any]:
    """Load a checkpoint with ``weights_only=True`` and check its ``format`` and ``format_version``.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: naming the file, when it is truncated or unreadable, not a dsafe checkpoint,
            a checkpoint of another kind (e.g. a copilot where an evaluator was expected), or of
            another format version.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # truncated zip, garbage, pickled classes, ...
        raise ValueError(f"{path}: not a readable checkpoint (truncated or corrupt?): {e}") from e
    if not isinstance(payload, dict) or "format" not in payload:
        raise ValueError(f"{path}: not a dsafe checkpoint (no 'format' field)")
    if payload["format"] != fmt:
        raise ValueError(f"{path}: is a {payload['format']!r} checkpoint, expected {fmt!r}")
    if payload.get("format_version") != version:
        raise ValueError(
            f"{path}: {fmt} checkpoint of format version {payload.get('format_version')!r}, "
            f"this code reads version {version}"
        )
    return payload
