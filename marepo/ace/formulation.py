"""Which of the head's two formulations a mapping run trains with: ``mapping.head_formulation``.

``flat`` (:meth:`Head.forward_flat`, matrix products on flat features) and ``conv`` (:meth:`Head.forward_conv`,
the ACE code's fake-image 1x1 convs) are the same map; their speed depends on the CPU and its BLAS /
oneDNN kernels (measured equal within noise on the AMD EPYCs so far: ratio 0.81-1.05 over 5 runs).

``auto`` measures, once per process and per (width, blocks, batch, precision, device, threads): a
forward + backward of the head on the run's own buffer entries, ``DEFAULT_REPEATS`` times per
formulation, interleaved, after one warm-up each. The rule: ``conv`` only if its slowest repeat beats
``flat``'s fastest (faster beyond the spread), else ``flat``: the flat form, batch-size free, is the
project's default, and a noisy machine never flips the choice on a difference it cannot resolve.
The measurement runs at ``min(batch, MEASURE_BATCH)`` entries (12 passes; a few seconds on 2 CPU
cores for the 512-wide head), so its cost is bounded whatever the batch. Without a measurement it
is ``flat``: on CUDA (not measured), and for a batch that is not a multiple of 512 (``conv`` cannot run).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Literal

import torch

from marepo.ace.head import FAKE_IMAGE_CELLS, Head
from marepo.device import Precision, autocast
from marepo.timing import DEFAULT_REPEATS, faster_beyond_spread, interleaved

log = logging.getLogger(__name__)

HeadFormulation = Literal["auto", "flat", "conv"]
HEAD_FORMULATIONS = ("auto", "flat", "conv")
MEASURE_BATCH = 2048  # entries per measured pass: 4 fake images of 512
_CHOICES: dict[tuple, dict] = {}  # per process: the measurement is paid once per worker


def head_step(head: Head, formulation: str) -> Callable[[torch.Tensor], torch.Tensor]:
    """The head's forward of ``formulation`` (``flat`` or ``conv``) on flat features ``[N, C]``."""
    if formulation == "flat":
        return head.forward_flat
    if formulation == "conv":
        return head.forward_conv
    raise ValueError(f"head formulation: expected flat or conv here, got {formulation!r}")


def measure(head: Head, features_nC: torch.Tensor, device: torch.device, precision: Precision,
            repeats: int = DEFAULT_REPEATS, **clocks) -> dict:
    """Interleaved forward + backward timings of both formulations (wall clock) and the rule's choice.
    ``clocks`` go to :func:`marepo.timing.interleaved` (tests drive them)."""
    def pass_of(formulation: str):
        forward = head_step(head, formulation)

        def run() -> None:
            with autocast(device, precision):
                sc_n3 = forward(features_nC)
            sc_n3.float().sum().backward()
            head.zero_grad(set_to_none=True)
        return run

    timings = interleaved({"flat": pass_of("flat"), "conv": pass_of("conv")}, repeats, **clocks)
    stats = {name: t.stats("wall") for name, t in timings.items()}
    choice = "conv" if faster_beyond_spread(stats["conv"], stats["flat"]) else "flat"
    return {"choice": choice, "entries": int(features_nC.shape[0]), "wall_s": stats}


def resolve(requested: HeadFormulation, head: Head, features_nC: torch.Tensor, batch_size: int,
            device: torch.device, precision: Precision) -> dict:
    """``{"choice": "flat" | "conv", "reason": ..., ["measured": {...}]}`` for a mapping run."""
    if requested not in HEAD_FORMULATIONS:
        raise ValueError(f"mapping.head_formulation: expected one of {HEAD_FORMULATIONS}, got {requested!r}")
    if requested != "auto":
        return {"choice": requested, "reason": "configured"}
    if device.type != "cpu":
        return {"choice": "flat", "reason": f"auto on {device.type}: not measured"}
    if batch_size % FAKE_IMAGE_CELLS:
        return {"choice": "flat", "reason": f"auto: batch {batch_size} is not a multiple of {FAKE_IMAGE_CELLS}"}
    entries = min(batch_size, MEASURE_BATCH, features_nC.shape[0] // FAKE_IMAGE_CELLS * FAKE_IMAGE_CELLS)
    if entries < FAKE_IMAGE_CELLS:
        return {"choice": "flat", "reason": f"auto: fewer than {FAKE_IMAGE_CELLS} buffer entries"}
    key = (head.cfg.width, head.cfg.num_blocks, head.in_channels, batch_size, precision, str(device),
           torch.get_num_threads())
    if key not in _CHOICES:
        measured = measure(head, features_nC[:entries].to(device), device, precision)
        _CHOICES[key] = measured
        log.info("head formulation: %s (forward + backward of %d entries, median wall ms flat %.1f, conv %.1f)",
                 measured["choice"], entries, measured["wall_s"]["flat"]["median"] * 1e3,
                 measured["wall_s"]["conv"]["median"] * 1e3)
    measured = _CHOICES[key]
    return {"choice": measured["choice"], "reason": "auto: measured (conv only if faster beyond the spread)",
            "measured": measured}
