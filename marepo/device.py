"""Run-time device choice and the project's one precision switch.

Every component that runs a network has a ``precision`` setting:

* ``fp32``: exact float32 (the default of regressor training and generation);
* ``bf16``: bfloat16 autocast on CPU or CUDA, parameters stay float32 (master weights), no loss scaling;
* ``fp16``: float16 autocast with a GradScaler where it trains; CUDA only;
* ``auto`` (:func:`resolve_precision`): on a CPU, bf16 where it has native bf16 matrix units and fp32
  elsewhere; on CUDA, the reference's own choice for the component (fp16 AMP for ACE mapping and encoder
  pretraining; fp32 for inference in evaluate and localize, whose reduced-precision cost on a GPU is not
  measured yet). The default of ACE mapping, encoder pretraining, evaluation and localisation; bf16 there
  was measured harmless on the demo scenes (docs/benchmarks/regressor.md, "precision auto").

bf16 is fast only where the CPU has native bf16 matrix units (AMX-BF16 or AVX512-BF16); elsewhere oneDNN
emulates it, several times slower than fp32: :func:`native_bf16` tells which, and the benchmarks print it.
"""

from __future__ import annotations

import contextlib
import functools
import logging
from pathlib import Path
from typing import Literal

import torch

log = logging.getLogger(__name__)

Precision = Literal["auto", "fp32", "bf16", "fp16"]
_DTYPES = {"bf16": torch.bfloat16, "fp16": torch.float16}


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


def resolve_precision(precision: Precision, device: torch.device, cuda_auto: Precision = "fp16") -> Precision:
    """The concrete precision (fp32, bf16 or fp16) that ``precision`` means on ``device``: ``auto`` is
    ``cuda_auto`` on CUDA, bf16 on a CPU with native bf16 (:func:`native_bf16`) and fp32 on other CPUs."""
    if precision != "auto":
        return precision
    if torch.device(device).type == "cuda":
        return cuda_auto
    return "bf16" if native_bf16()["native"] else "fp32"


def describe_precision(precision: Precision, device: torch.device, cuda_auto: Precision = "fp16") -> str:
    """One line saying what ``precision`` resolves to on ``device`` and why (for logs and records)."""
    resolved = resolve_precision(precision, device, cuda_auto)
    if precision != "auto":
        return f"{resolved} (as configured)"
    if torch.device(device).type == "cuda":
        return f"{resolved} (auto on CUDA)"
    units = native_bf16()["cpu_flags"]
    why = "native bf16: " + ", ".join(u for u in units if "bf16" in u) if resolved == "bf16" else "no native bf16"
    return f"{resolved} (auto on this CPU, {why})"


def autocast_dtype(device: torch.device, precision: Precision) -> torch.dtype | None:
    """The autocast dtype of ``precision`` on ``device`` (None = exact fp32; ``auto`` as
    :func:`resolve_precision` with its CUDA default); fp16 on a CPU is an error."""
    device = torch.device(device)
    precision = resolve_precision(precision, device)
    if precision == "fp32":
        return None
    if precision not in _DTYPES:
        raise ValueError(f"precision: expected one of auto, fp32, bf16, fp16, got {precision!r}")
    if precision == "fp16" and device.type != "cuda":
        raise ValueError(f"precision fp16: CUDA only (device is {device}); use bf16 or fp32 on a CPU")
    return _DTYPES[precision]


def uses_grad_scaler(device: torch.device, precision: Precision) -> bool:
    """Whether training at ``precision`` needs loss scaling (fp16 only; bf16 has fp32's range)."""
    return autocast_dtype(device, precision) == torch.float16


def autocast(device: torch.device, precision: Precision):
    """Autocast context of ``precision`` on ``device``; a no-op (exact fp32) for fp32."""
    dtype = autocast_dtype(device, precision)
    if dtype is None:
        return contextlib.nullcontext()
    device_type = torch.device(device).type
    if device_type == "cpu" and not native_bf16()["native"]:
        _warn_emulated_bf16()
    return torch.autocast(device_type=device_type, dtype=dtype)


@functools.cache
def _warn_emulated_bf16() -> None:
    log.warning("precision bf16 on a CPU without AMX-BF16 or AVX512-BF16 (torch dispatches %s): bf16 products "
                "are emulated and slower than fp32 here", torch.backends.cpu.get_cpu_capability())


@functools.cache
def native_bf16() -> dict:
    """Whether this CPU runs bf16 matrix products natively: its flags (Linux ``/proc/cpuinfo``) and the
    SIMD level torch dispatches to."""
    flags: set[str] = set()
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():
        for line in cpuinfo.read_text().splitlines():
            if line.startswith("flags"):
                flags = set(line.split(":", 1)[1].split())
                break
    units = sorted(flags & {"amx_bf16", "amx_tile", "avx512_bf16", "avx512f"})
    return {"native": bool(flags & {"amx_bf16", "avx512_bf16"}), "cpu_flags": units,
            "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "mkldnn_bf16_supported": bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())}
