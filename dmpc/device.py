"""Where tensors live: one function that turns a user's device string into a checked torch.device."""

from __future__ import annotations

import torch

from dmpc.errors import DmpcError


def resolve_device(device: str | torch.device = "auto") -> torch.device:
    """'auto' -> cuda if available else cpu; otherwise the named device (checked to exist)."""
    if isinstance(device, torch.device):
        dev = device
    elif device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    else:
        try:
            dev = torch.device(device)
        except (RuntimeError, TypeError):
            raise DmpcError(f"device: unknown device {device!r}; use 'auto', 'cpu', 'cuda' or 'cuda:N'") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise DmpcError(f"device: '{device}' requested but CUDA is not available")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise DmpcError(f"device: '{device}' requested but only {torch.cuda.device_count()} CUDA device(s)")
    return dev
