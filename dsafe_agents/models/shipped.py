"""The shipped files checked against their manifest: ``manifest.json``'s size and sha256 of each file.

``dsafe ship`` records ``files[<name>] = {"source", "bytes", "sha256"}`` in the ``manifest.json``
next to the files it writes (``dsafe_agents/defaults``); :func:`verify_shipped` recomputes them
for one file before it is loaded. A file that passes is remembered by its path, size and
modification time, so loading the defaults again (a new wrapper) does not hash it again.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

MANIFEST_NAME = "manifest.json"
_HASH_BLOCK = 1 << 20  # bytes read at a time
_verified: set[tuple[str, int, int, str]] = set()


def file_sha256(path: str | os.PathLike) -> str:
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
    actual = file_sha256(path)
    if actual != entry["sha256"]:
        size = entry.get("bytes")
        sizes = f"; {st.st_size} bytes, the manifest says {size}" if size is not None and size != st.st_size else ""
        raise ValueError(f"{path}: the shipped file does not match {manifest}: sha256 expected {entry['sha256']}, "
                         f"got {actual}{sizes} (corrupt or replaced; reinstall the package or run `dsafe ship`)")
    _verified.add(key)
    return path
