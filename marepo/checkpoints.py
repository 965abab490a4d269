"""Loading and saving network weights in the official file formats (docs/reference.md, 1.1-1.2).

* Encoder file: ``torch.save`` of the encoder ``state_dict`` (no prefix, fp32, 22 tensors).
* Head file: ``torch.save`` of the head ``state_dict`` with **every entry fp16, buffers included**,
  in the reference key order; width, number of blocks and homogeneous output are inferred from keys.

Files are plain tensor dicts and are read with ``torch.load(weights_only=True)``. Paths may also be
binary file objects (e.g. bytes read from object storage wrapped in ``io.BytesIO``).
"""

from __future__ import annotations

import os
import re
import tempfile
from collections import OrderedDict
from pathlib import Path
from typing import BinaryIO, Union

import torch

from marepo.ace.encoder import Encoder
from marepo.ace.head import Head, HeadConfig
from marepo.regressor.checkpoint import FORMAT as REGRESSOR_FORMAT
from marepo.regressor.checkpoint import load_marepo_regressor, save_marepo_regressor  # noqa: F401

PathOrFile = Union[str, os.PathLike, BinaryIO]


class CheckpointError(ValueError):
    """A weights file is missing, unreadable or not in the expected format (message names the file)."""


def _name(src: PathOrFile) -> str:
    return str(src) if isinstance(src, (str, os.PathLike)) else getattr(src, "name", "<file object>")


def _load_tensor_dict(src: PathOrFile, what: str) -> dict[str, torch.Tensor]:
    if isinstance(src, (str, os.PathLike)) and not Path(src).is_file():
        raise CheckpointError(f"{src}: no such {what} file")
    try:
        state = torch.load(src, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for corrupt / non-torch files
        raise CheckpointError(f"{_name(src)}: cannot read as a {what} file ({type(exc).__name__}: {exc})") from None
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise CheckpointError(f"{_name(src)}: not an {what} file: {_what_it_holds(state)} (an {what} file holds "
                              f"a dict of tensors, its state_dict)")
    return state


def _what_it_holds(state) -> str:
    """What a weights file that is not a plain tensor dict looks like, for the error message."""
    if not isinstance(state, dict):
        return f"it holds a {type(state).__name__}"
    if state.get("format") == REGRESSOR_FORMAT or "aceformer_head" in state:
        return "it looks like a marepo regressor checkpoint (`marepo localize` takes one as --regressor)"
    other = [str(k) for k, v in state.items() if not isinstance(v, torch.Tensor)]
    return f"it holds a dict with entries that are not tensors ({', '.join(other[:5])})"


def save_atomic(state: dict, dst: PathOrFile) -> None:
    """``torch.save`` of ``state`` to ``dst``; a path is written to a temporary file and renamed."""
    if not isinstance(dst, (str, os.PathLike)):
        torch.save(state, dst)
        return
    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    # Write-then-rename: a crashed writer never leaves a truncated weights file behind.
    fd, tmp = tempfile.mkstemp(dir=dst.parent, prefix=f".{dst.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            torch.save(state, fh)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp's 0600 would hide the file from other users
        os.replace(tmp, dst)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _load_strict(module: torch.nn.Module, state: dict, src: PathOrFile, what: str) -> None:
    try:
        module.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise CheckpointError(f"{_name(src)}: not an {what} in the reference key layout: {exc}") from None


def load_ace_encoder(src: PathOrFile) -> Encoder:
    """Encoder from an official-format file (e.g. ``ace_encoder_pretrained.pt``), fp32, eval mode."""
    state = _load_tensor_dict(src, "ACE encoder")
    encoder = Encoder()
    _load_strict(encoder, {k: v.float() for k, v in state.items()}, src, "ACE encoder")
    return encoder.eval()


def save_ace_encoder(encoder: Encoder, dst: PathOrFile) -> None:
    """Official encoder format: fp32 state_dict, no prefix."""
    save_atomic(OrderedDict((k, v.detach().float().cpu().clone()) for k, v in encoder.state_dict().items()), dst)


def head_config_from_state(state: dict[str, torch.Tensor], src: PathOrFile = "<state_dict>") -> tuple[HeadConfig, int]:
    """``(HeadConfig, in_channels)`` inferred from head keys, as the reference loader does."""
    for key in ("res3_conv1.weight", "fc3.weight", "mean"):
        if key not in state:
            raise CheckpointError(f"{_name(src)}: not an ACE head file (missing key {key!r})")
    num_blocks = sum(1 for k in state if re.fullmatch(r"\d+c0\.weight", k))
    out = state["fc3.weight"].shape[0]
    if out not in (3, 4):
        raise CheckpointError(f"{_name(src)}: fc3.weight has {out} outputs, expected 3 or 4")
    width, in_channels = state["res3_conv1.weight"].shape[:2]
    return HeadConfig(width=int(width), num_blocks=num_blocks, homogeneous=out == 4), int(in_channels)


def load_ace_head(src: PathOrFile) -> Head:
    """Head from an official-format file; fp32 module holding the stored (fp16-rounded) values, eval mode."""
    state = _load_tensor_dict(src, "ACE head")
    cfg, in_channels = head_config_from_state(state, src)
    head = Head(cfg, in_channels=in_channels)
    _load_strict(head, {k: v.float() for k, v in state.items()}, src, "ACE head")
    return head.eval()


def head_state_fp16(head: Head) -> "OrderedDict[str, torch.Tensor]":
    """The head's state_dict as the reference stores it: every entry fp16, buffers included."""
    return OrderedDict((k, v.detach().cpu().half().clone()) for k, v in head.state_dict().items())


def save_ace_head(head: Head, dst: PathOrFile) -> None:
    """Official head format (fp16, buffers included, reference key order)."""
    save_atomic(head_state_fp16(head), dst)

