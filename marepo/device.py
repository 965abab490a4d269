"""Run-time device choice and the project's one mixed-precision switch.

CPU runs are exact fp32. Mixed precision (fp16 autocast) is used only on CUDA and only when the caller's
config asks for it, so results computed on a CPU never depend on a precision setting.
"""

from __future__ import annotations

import contextlib

import torch


def pick_device(name: str = "auto") -> torch.device:
    """``"auto"`` = the first CUDA GPU if one is visible, else the CPU; otherwise ``torch.device(name)``."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError as exc:
        raise ValueError(f"device {name!r}: expected 'auto', 'cpu', 'cuda' or 'cuda:N' ({exc})") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {name!r}: CUDA was requested but no GPU is visible")
    return device


def mixed_precision(device: torch.device, enabled: bool) -> bool:
    """Whether fp16 autocast applies: only on CUDA and only when ``enabled``."""
    return bool(enabled) and torch.device(device).type == "cuda"


def autocast(device: torch.device, enabled: bool):
    """fp16 autocast context on CUDA when ``enabled``; a no-op (exact fp32) everywhere else."""
    if mixed_precision(device, enabled):
        return torch.autocast(device_type="cuda", dtype=torch.float16)
    return contextlib.nullcontext()
