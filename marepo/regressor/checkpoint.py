"""Loading and saving regressor weights.

Two layouts are read:

* the released ``marepo.pt`` / ``marepo_s_<scene>.pt``: ``{'training_epoch', 'optimizer',
  'aceformer_head': state dict, 'scheduler': a pickled OneCycleLR / ReduceLROnPlateau object}``. The
  pickled scheduler makes the default ``torch.load`` refuse the file; instead of ``weights_only=False``
  (arbitrary code execution) it is loaded with ``weights_only=True`` plus an explicit allow-list for
  that one call: the two scheduler classes, AdamW, ``dict``, and two restricted stand-ins (the
  optimizer's ``defaultdict`` state becomes a plain dict; ``getattr`` only resolves a scheduler's
  annealing method, which torch < 2.2 pickled as a bound method).
* this project's own checkpoints: ``{'format': 'marepo-scale/regressor', 'version': 1, 'config': dict,
  'state_dict': ..., 'meta': dict}`` (plain tensors and YAML-safe values only).
"""

from __future__ import annotations

import os
import pickle
import re
from pathlib import Path
from typing import BinaryIO

import torch

from marepo.config import ConfigError, from_dict, to_dict
from marepo.regressor.model import MarepoRegressor, RegressorConfig

FORMAT = "marepo-scale/regressor"
VERSION = 1
# The RegressorConfig fields that shape the network (the rest are how it runs and trains).
ARCHITECTURE = ("d_model", "nhead", "nlayers", "groups", "nerf_bands", "num_resconv_blocks", "rotation")
_SCHEDULER_METHODS = ("_annealing_cos", "_annealing_linear")


def _optimizer_state_as_dict(default_factory=None, *items):
    """Stand-in for ``collections.defaultdict`` in a pickled optimizer (the weights-only unpickler only
    fills plain dicts); the state is read, never stepped."""
    return dict(*items)


def _scheduler_method(obj, name: str):
    """Stand-in for ``getattr`` that only resolves an LR scheduler's annealing function."""
    if not isinstance(obj, torch.optim.lr_scheduler.OneCycleLR) or name not in _SCHEDULER_METHODS:
        raise pickle.UnpicklingError(f"refusing getattr({type(obj).__name__}, {name!r}) in a checkpoint")
    return getattr(obj, name)


RELEASED_ALLOWLIST = [
    torch.optim.lr_scheduler.OneCycleLR,
    torch.optim.lr_scheduler.ReduceLROnPlateau,
    torch.optim.AdamW,
    dict,
    (_optimizer_state_as_dict, "collections.defaultdict"),
    (_scheduler_method, "builtins.getattr"),
]


def _describe(source) -> str:
    return str(source) if isinstance(source, (str, os.PathLike)) else getattr(source, "name", "<stream>")


def load_checkpoint_dict(source: str | os.PathLike | BinaryIO, map_location="cpu") -> dict:
    """``torch.load`` with ``weights_only=True`` and :data:`RELEASED_ALLOWLIST` for this call only."""
    try:
        with torch.serialization.safe_globals(RELEASED_ALLOWLIST):
            data = torch.load(source, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as exc:
        raise ValueError(f"{_describe(source)}: not a loadable regressor checkpoint: {exc}") from None
    if not isinstance(data, dict):
        raise ValueError(f"{_describe(source)}: expected a dict checkpoint, got {type(data).__name__}")
    return data


def config_from_state_dict(state_dict: dict[str, torch.Tensor], base: RegressorConfig | None = None
                           ) -> RegressorConfig:
    """The architecture implied by a state dict's shapes; ``nhead`` and ``groups`` are not visible in
    the weights and come from ``base`` (the paper's 8 and 3 by default)."""
    base = base or RegressorConfig()
    try:
        pe_w = state_dict["pos_encoding.pre_pe_dim_manipulator.weight"]
        rot_w = state_dict["fc_rot.weight"]
    except KeyError as exc:
        raise ValueError(f"state dict: missing {exc.args[0]!r}; not a marepo regressor") from None
    nlayers = len([k for k in state_dict if re.fullmatch(r"transformer\.layers\.\d+\.q_proj\.weight", k)])
    nres = len([k for k in state_dict if re.fullmatch(r"res_conv\.\d+\.res_conv1\.weight", k)])
    rotation = {6: "6d", 9: "9d"}.get(rot_w.shape[0])
    if rotation is None:
        raise ValueError(f"state dict: fc_rot.weight has {rot_w.shape[0]} outputs, expected 6 or 9")
    cfg = dict(to_dict(base), d_model=int(pe_w.shape[0]), nerf_bands=(int(pe_w.shape[1]) - 3) // 6,
               nlayers=nlayers, num_resconv_blocks=nres, rotation=rotation)
    return from_dict(RegressorConfig, cfg)


def _build(state_dict: dict, cfg: RegressorConfig, where: str) -> MarepoRegressor:
    model = MarepoRegressor(cfg)
    try:
        model.load_state_dict(state_dict, strict=True)
    except RuntimeError as exc:
        arch = {k: getattr(cfg, k) for k in ARCHITECTURE}
        raise ValueError(f"{where}: weights do not match the regressor architecture {arch}: {exc}") from None
    return model.eval()


def load_marepo_regressor(source: str | os.PathLike | BinaryIO, map_location="cpu",
                          base_cfg: RegressorConfig | None = None) -> MarepoRegressor:
    """A :class:`MarepoRegressor` (eval mode) from a released ``marepo*.pt`` or a project checkpoint.

    Released files carry no config: the architecture is read from the weight shapes, ``nhead`` and
    ``groups`` (and the training settings) come from ``base_cfg``. The map mean stored in the file is
    kept; set the scene's with :meth:`MarepoRegressor.set_map_mean` or pass ``map_mean_b3``.
    """
    where = _describe(source)
    data = load_checkpoint_dict(source, map_location)
    if "aceformer_head" in data:
        state_dict = data["aceformer_head"]
        return _build(state_dict, config_from_state_dict(state_dict, base_cfg), where)
    if data.get("format") == FORMAT:
        if data.get("version") != VERSION:
            raise ValueError(f"{where}: checkpoint version {data.get('version')!r}, this code reads {VERSION}")
        try:
            cfg = from_dict(RegressorConfig, data["config"], "config")
        except ConfigError as exc:
            raise ValueError(f"{where}: {exc}") from None
        return _build(data["state_dict"], cfg, where)
    raise ValueError(f"{where}: expected a released marepo file (key 'aceformer_head') or a "
                     f"'{FORMAT}' checkpoint; found keys {sorted(map(str, data))}")


def init_state_dict(source: str | os.PathLike | BinaryIO, cfg: RegressorConfig) -> dict[str, torch.Tensor]:
    """The weights of a released ``marepo*.pt`` or a project checkpoint to start training ``cfg``'s
    architecture from (``regressor.init``). A file that does not fit is a ValueError naming the file and
    the first differing setting (a project checkpoint's config) or key and shape."""
    where = _describe(source)
    data = load_checkpoint_dict(source)
    if "aceformer_head" in data:
        state_dict = data["aceformer_head"]
    elif data.get("format") == FORMAT:
        state_dict = data["state_dict"]
        stored = data.get("config", {})
        for key in ARCHITECTURE:
            if key in stored and stored[key] != getattr(cfg, key):
                raise ValueError(f"{where}: regressor.init was trained with {key}={stored[key]!r}, the config "
                                 f"has regressor.{key}={getattr(cfg, key)!r}")
    else:
        raise ValueError(f"{where}: regressor.init: expected a released marepo file (key 'aceformer_head') or a "
                         f"'{FORMAT}' checkpoint; found keys {sorted(map(str, data))}")
    expected = MarepoRegressor(cfg).state_dict()
    arch = ", ".join(f"{k}={getattr(cfg, k)}" for k in ARCHITECTURE)
    for key, tensor in expected.items():
        if key not in state_dict:
            raise ValueError(f"{where}: regressor.init has no {key!r}, which the configured regressor ({arch}) has")
        if tuple(state_dict[key].shape) != tuple(tensor.shape):
            raise ValueError(f"{where}: regressor.init's {key!r} has shape {tuple(state_dict[key].shape)}, the "
                             f"configured regressor ({arch}) {tuple(tensor.shape)}")
    extra = sorted(set(state_dict) - set(expected))
    if extra:
        raise ValueError(f"{where}: regressor.init holds {extra[:3]}, which the configured regressor ({arch}) "
                         f"does not have")
    return {k: v.to(expected[k].dtype) for k, v in state_dict.items()}


def checkpoint_meta(source: str | os.PathLike | BinaryIO) -> dict:
    """The ``meta`` of a project checkpoint (``{}`` for a released file)."""
    return dict(load_checkpoint_dict(source).get("meta") or {})


def save_marepo_regressor(model: MarepoRegressor, target: str | os.PathLike | BinaryIO,
                          meta: dict | None = None) -> None:
    """Self-describing checkpoint (config + fp32 state dict + ``meta`` of plain values)."""
    model = getattr(model, "module", model)  # a DDP wrapper saves its module
    payload = {"format": FORMAT, "version": VERSION, "config": to_dict(model.cfg),
               "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()}, "meta": meta or {}}
    if isinstance(target, (str, os.PathLike)):
        path = Path(target)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        torch.save(payload, tmp)
        os.replace(tmp, path)
    else:
        torch.save(payload, target)
