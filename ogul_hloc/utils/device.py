"""Where the torch models and similarities run: a ``device`` setting, CUDA when available."""

from __future__ import annotations

import torch


def default_device() -> str:
    """hloc's default: ``"cuda"`` when torch sees a GPU, else ``"cpu"``."""
    return "cuda" if torch.cuda.is_available() else "cpu"


def resolve_device(device: str | torch.device | None) -> torch.device:
    """A conf's ``device`` as a torch device (None: :func:`default_device`); checked."""
    if device is None:
        return torch.device(default_device())
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as e:
        raise ValueError(f"Unknown device {device!r} (expected 'cpu', 'cuda', 'cuda:N')") from e
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"Device {device!r} was asked for, but torch sees no CUDA GPU here")
    return dev
