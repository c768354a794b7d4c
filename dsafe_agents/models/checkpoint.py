"""Checkpoint files: atomic ``torch.save`` of plain dicts and a checked ``torch.load(weights_only=True)``.

Every checkpoint is a dict with ``format`` (which kind of file), ``format_version`` and
whatever tensors / plain config the model needs; no pickled classes.

Integrity: :func:`save_checkpoint` adds ``checkpoint_version`` (:data:`CHECKPOINT_VERSION`, 2)
and ``digest``, a sha256 per tensor (over its name, dtype, shape and bytes) and one over the
plain (non-tensor) content; :func:`load_checkpoint` recomputes them and refuses a file whose
content differs. A file without ``checkpoint_version`` is a version 1 checkpoint, written before
the digest existed: it loads without this check (a shipped file has the manifest's sha256 for
that, :func:`dsafe_agents.shipped.verify_shipped`). A version 2 file must carry a digest
that matches.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch

CHECKPOINT_VERSION = 2  # the container's version: 2 carries a digest; no field means 1 (no digest)
VERSION_KEY = "checkpoint_version"
DIGEST_KEY = "digest"
DIGEST_ALGORITHM = "sha256"
PLAIN = "<plain>"  # the digest entry of the non-tensor content (config, statistics lists, train_info)


def _walk(obj: Any, name: str = "") -> Iterator[tuple[str, Any]]:
    """``(name, leaf)`` over a payload in a fixed order; containers yield a ``(name, marker)`` of their shape."""
    if isinstance(obj, dict):
        yield name, ("dict", len(obj))
        for k, v in obj.items():
            yield from _walk(v, f"{name}/{k}" if name else str(k))
    elif isinstance(obj, (list, tuple)):
        yield name, (type(obj).__name__, len(obj))
        for i, v in enumerate(obj):
            yield from _walk(v, f"{name}[{i}]")
    else:
        yield name, obj


def tensor_sha256(t: torch.Tensor, name: str = "") -> str:
    """sha256 over a tensor's name, dtype, shape and bytes (row-major, on the CPU)."""
    h = hashlib.sha256()
    h.update(f"{name}|{t.dtype}|{tuple(t.shape)}|".encode())
    flat = t.detach().cpu().contiguous().reshape(-1)
    if flat.numel():
        h.update(flat.view(torch.uint8).numpy())
    return h.hexdigest()


def payload_digest(payload: dict[str, Any]) -> dict[str, Any]:
    """The digest of a payload: ``{"algorithm", "tensors": {name: sha256}, "plain": sha256}``.

    Tensor names are the paths of the tensors in the nested dict (``unet/final.1.weight``);
    the plain digest covers every other leaf (its path, type and ``repr``) and the containers' shapes.
    """
    tensors: dict[str, str] = {}
    plain = hashlib.sha256()
    for name, leaf in _walk({k: v for k, v in payload.items() if k not in (VERSION_KEY, DIGEST_KEY)}):
        if isinstance(leaf, torch.Tensor):
            tensors[name] = tensor_sha256(leaf, name)
        else:
            plain.update(f"{name}|{type(leaf).__name__}|{leaf!r}\n".encode())
    return {"algorithm": DIGEST_ALGORITHM, "tensors": tensors, "plain": plain.hexdigest()}


def save_checkpoint(payload: dict[str, Any], path: str | os.PathLike) -> Path:
    """Write ``payload`` with its digest to ``path`` atomically (temp file in the same folder, then rename).

    A ``digest`` already in ``payload`` (a loaded checkpoint saved again) is replaced by a fresh one.
    """
    path = Path(path)
    body = {k: v for k, v in payload.items() if k not in (VERSION_KEY, DIGEST_KEY)}
    body[VERSION_KEY] = CHECKPOINT_VERSION
    body[DIGEST_KEY] = payload_digest(body)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(body, f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; a checkpoint is an ordinary file
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def verify_digest(payload: dict[str, Any], path: str | os.PathLike = "<payload>") -> None:
    """Check a loaded version 2 payload against its ``digest``.

    Raises:
        ValueError: naming the file and the first tensor (in the file's order) whose content
            differs, is missing or is extra, or the plain content; or a missing / malformed digest.
    """
    stored = payload.get(DIGEST_KEY)
    if (not isinstance(stored, dict) or stored.get("algorithm") != DIGEST_ALGORITHM
            or not isinstance(stored.get("tensors"), dict) or not isinstance(stored.get("plain"), str)):
        raise ValueError(f"{path}: checkpoint version {CHECKPOINT_VERSION} without a valid {DIGEST_ALGORITHM} "
                         f"digest (corrupt file?)")
    actual = payload_digest(payload)
    want, have = stored["tensors"], actual["tensors"]
    for name in list(want) + [n for n in have if n not in want]:
        if name not in have:
            raise ValueError(f"{path}: corrupt checkpoint: tensor {name!r} of the digest is missing from the file")
        if name not in want:
            raise ValueError(f"{path}: corrupt checkpoint: tensor {name!r} is not in the file's digest")
        if want[name] != have[name]:
            raise ValueError(f"{path}: corrupt checkpoint: tensor {name!r} does not match its {DIGEST_ALGORITHM} "
                             f"digest (expected {want[name]}, got {have[name]})")
    if stored["plain"] != actual["plain"]:
        raise ValueError(f"{path}: corrupt checkpoint: the non-tensor content (config, statistics, train_info) "
                         f"does not match its {DIGEST_ALGORITHM} digest")


def load_checkpoint(path: str | os.PathLike, fmt: str, version: int) -> dict[str, Any]:
    """Load a checkpoint with ``weights_only=True``, verify its digest and check ``format`` / ``format_version``.

    Returns the payload as it was saved (without ``checkpoint_version`` and ``digest``).

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: naming the file, when it is truncated or unreadable, its content does not
            match its digest (naming the first tensor that differs), not a dsafe checkpoint,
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
    container = payload.get(VERSION_KEY, 1)
    if container == CHECKPOINT_VERSION:
        verify_digest(payload, path)
    elif container != 1:
        raise ValueError(f"{path}: checkpoint container version {container!r}, this code reads 1 and "
                         f"{CHECKPOINT_VERSION}")
    payload = {k: v for k, v in payload.items() if k not in (VERSION_KEY, DIGEST_KEY)}
    if payload["format"] != fmt:
        raise ValueError(f"{path}: is a {payload['format']!r} checkpoint, expected {fmt!r}")
    if payload.get("format_version") != version:
        raise ValueError(
            f"{path}: {fmt} checkpoint of format version {payload.get('format_version')!r}, "
            f"this code reads version {version}"
        )
    return payload
