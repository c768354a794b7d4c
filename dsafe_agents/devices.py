"""Which torch device training and the networks run on: ``auto``, ``cpu``, ``cuda`` or ``cuda:N``.

``auto`` is the GPU where torch sees one and the CPU otherwise. Checkpoints are always written from, and
read onto, the CPU (``map_location="cpu"``), so a model trained on a GPU loads on a machine without one.
"""

from __future__ import annotations

import re
from typing import Any

import torch

DEVICE_CHOICES = ("auto", "cpu", "cuda")
_DEVICE = re.compile(r"^(auto|cpu|cuda(:\d+)?)$")


def check_device(name: Any, what: str = "device") -> str:
    """``name`` if it is a device setting (``auto``, ``cpu``, ``cuda``, ``cuda:N``); ValueError naming it otherwise."""
    if not isinstance(name, str) or not _DEVICE.match(name):
        raise ValueError(f"{what} must be 'auto', 'cpu', 'cuda' or 'cuda:N', got {name!r}")
    return name


def resolve_device(name: str, what: str = "device") -> torch.device:
    """The torch device of a setting: ``auto`` is ``cuda`` when torch sees a GPU, else ``cpu``.

    Raises:
        ValueError: a bad setting, or ``cuda`` / ``cuda:N`` on a machine where torch sees no such GPU.
    """
    check_device(name, what)
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"{what} {name!r}: torch sees no CUDA GPU on this machine "
                             f"(torch {torch.__version__}, built for CUDA {torch.version.cuda}); use 'cpu' or 'auto'")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ValueError(f"{what} {name!r}: this machine has {torch.cuda.device_count()} CUDA GPU(s)")
    return device
