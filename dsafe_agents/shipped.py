"""The files shipped with the package (``dsafe_agents/defaults``) and the shipped configuration.

``dsafe ship`` writes the folder: the evaluator and copilot checkpoints, the fitted surrogate
(``bicycle.json``), the recovery check's learned surrogate (``recovery_surrogate.pt``), ``config.json``
(the shared-autonomy configuration the shipped models were calibrated and measured with) and
``manifest.json`` (provenance, checksums, measured figures).

Every default of the shared-autonomy configuration tree is read from ``config.json`` through
:func:`shipped_field`; no default value is written anywhere else in the code.

Every shipped file is checked against the size and sha256 ``dsafe ship`` recorded for it in the
manifest before it is read (:func:`verify_shipped`). A file that passes is remembered by its path, size
and modification time, so loading the defaults again (a new wrapper) does not hash it again.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
from dataclasses import field
from pathlib import Path
from typing import Any

DEFAULTS_DIR = Path(__file__).parent / "defaults"
CONFIG_FILE = DEFAULTS_DIR / "config.json"


@functools.cache
def shipped_config() -> dict[str, Any]:
    """The shipped configuration tree (``dsafe_agents/defaults/config.json``), checked against the manifest and
    read once."""
    try:
        verify_shipped(CONFIG_FILE)
        doc = json.loads(CONFIG_FILE.read_text())
    except (OSError, ValueError) as e:
        raise RuntimeError(f"{CONFIG_FILE}: the shipped configuration is missing or unreadable ({e})") from e
    if not isinstance(doc, dict):
        raise RuntimeError(f"{CONFIG_FILE}: expected a JSON object, got {type(doc).__name__}")
    return doc


def shipped(name: str) -> Any:
    """The shipped value of the dotted field ``name`` (e.g. ``"authority.rho_min"``)."""
    node: Any = shipped_config()
    for part in name.split("."):
        if not isinstance(node, dict) or part not in node:
            raise RuntimeError(f"{CONFIG_FILE}: no value for {name!r} (missing {part!r})")
        node = node[part]
    return node


def shipped_field(name: str) -> Any:
    """A dataclass field whose default is the shipped value of ``name`` (read when an instance is made)."""
    return field(default_factory=functools.partial(shipped, name))


MANIFEST_NAME = "manifest.json"
_HASH_BLOCK = 1 << 20  # bytes read at a time
_verified: set[tuple[str, int, int, str]] = set()


def sha256(path: str | os.PathLike) -> str:
    """Hex sha256 of a file's bytes, read block by block."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(_HASH_BLOCK):
            h.update(block)
    return h.hexdigest()


def _manifest_entry(path: Path, manifest: Path) -> dict[str, Any]:
    try:
        doc = json.loads(manifest.read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: cannot check the shipped file, no readable manifest {manifest} ({e})") from e
    files = doc.get("files") if isinstance(doc, dict) else None
    entry = files.get(path.name) if isinstance(files, dict) else None
    if not isinstance(entry, dict) or not isinstance(entry.get("sha256"), str):
        listed = sorted(files) if isinstance(files, dict) else []
        raise ValueError(f"{path}: not listed with a sha256 in {manifest} (it lists {listed})")
    return entry


def verify_shipped(path: str | os.PathLike, manifest: str | os.PathLike | None = None) -> Path:
    """Check a shipped file against its manifest entry (keyed by the file's name); returns the path.

    ``manifest`` defaults to the ``manifest.json`` in the file's folder.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: naming the file and the manifest, when the manifest is missing or unreadable,
            does not list the file, or the file's size or sha256 differs (with the expected and
            the actual digest).
    """
    path = Path(path)
    manifest = path.parent / MANIFEST_NAME if manifest is None else Path(manifest)
    if not path.is_file():
        raise FileNotFoundError(f"shipped file not found: {path}")
    st = path.stat()
    entry = _manifest_entry(path, manifest)
    key = (str(path.resolve()), st.st_size, st.st_mtime_ns, entry["sha256"])
    if key in _verified:
        return path
    actual = sha256(path)
    if actual != entry["sha256"]:
        size = entry.get("bytes")
        sizes = f"; {st.st_size} bytes, the manifest says {size}" if size is not None and size != st.st_size else ""
        raise ValueError(f"{path}: the shipped file does not match {manifest}: sha256 expected {entry['sha256']}, "
                         f"got {actual}{sizes} (corrupt or replaced; reinstall the package or run `dsafe ship`)")
    _verified.add(key)
    return path
