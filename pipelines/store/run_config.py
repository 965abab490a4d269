"""What identifies a run folder: the pipeline's stages and their folders, and the run's ``config.yaml``
(the fingerprint of its output-determining settings and the diff against the saved one)."""

from __future__ import annotations

import json
import logging
from hashlib import sha256
from typing import TYPE_CHECKING, Any

import yaml

from marepo.config import ConfigError, to_dict
from pipelines.store import placement

if TYPE_CHECKING:  # annotations only: pipelines.config imports every stage (torch), `marepo --help` imports this
    from pipelines.config import PipelineConfig

log = logging.getLogger(__name__)

STAGES: tuple[str, ...] = ("map", "generate", "train", "finetune", "evaluate")
# Folder of each stage in the run layout (docs/architecture.md); its ``_SUCCESS`` marks completion.
STAGE_FOLDER: dict[str, str] = {"map": "map", "generate": "generate", "train": "train",
                                "finetune": "finetune", "evaluate": "eval"}
CONFIG_KEY = "config.yaml"
# What a run folder holds before any stage produced something: its config, the driver's lease and MLflow
# record (_pipeline/), heartbeats and failure records.
BOOKKEEPING_PREFIXES: tuple[str, ...] = (CONFIG_KEY, "_pipeline/", "_running/", "_failures/")


def train_prefix(train_cfg) -> str:
    """Folder of one training (``train.name``) in the train stage's folder: checkpoints, model, MLflow record."""
    return f"{STAGE_FOLDER['train']}/{train_cfg.name}"


class RunConfigMismatch(ConfigError):
    """The run folder's ``config.yaml`` is unreadable or holds other output-determining settings."""


def output_config(cfg: PipelineConfig | dict) -> dict:
    """The resolved config without its placement settings (:mod:`pipelines.store.placement`): what determines
    the run's outputs."""
    return placement.without_placement(to_dict(cfg) if not isinstance(cfg, dict) else json.loads(json.dumps(cfg)))


def config_fingerprint(cfg: PipelineConfig | dict) -> str:
    """12 hex digits identifying the output-determining config (stable across key order)."""
    canonical = json.dumps(output_config(cfg), sort_keys=True, separators=(",", ":"))
    return sha256(canonical.encode()).hexdigest()[:12]


def _flatten(data: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(data, dict):
        out: dict[str, Any] = {}
        for key, value in data.items():
            out.update(_flatten(value, f"{prefix}{key}."))
        return out
    return {prefix[:-1]: data}


def config_diff(saved: dict, current: dict, defaults: dict | None = None) -> list[str]:
    """``key: saved -> current`` lines for every output-determining leaf that differs. A setting absent
    from ``saved`` whose current value is its default in ``defaults`` (the config's defaults as a dict) is
    no change: the run was made by a version without the setting, and a new setting's default is the
    behaviour from before it (so a run continues across an upgrade that adds one)."""
    old, new = _flatten(output_config(saved)), _flatten(output_config(current))
    default = _flatten(output_config(defaults)) if defaults is not None else {}
    lines = []
    for key in sorted(set(old) | set(new)):
        if key not in old and key in default and new.get(key) == default[key]:
            continue
        if old.get(key, "<absent>") != new.get(key, "<absent>"):
            lines.append(f"{key}: {old.get(key, '<absent>')!r} -> {new.get(key, '<absent>')!r}")
    return lines


def produced_anything(run_storage) -> bool:
    """Whether the run folder holds anything besides :data:`BOOKKEEPING_PREFIXES` (an output, a marker)."""
    return any(not key.startswith(BOOKKEEPING_PREFIXES) for key in run_storage.list(""))


def check_and_write_config(run_storage, cfg: PipelineConfig, force: bool, notes: dict[str, str] | None = None
                           ) -> list[str]:
    """Write the resolved config as the run's ``config.yaml``; refuse (:class:`RunConfigMismatch`) if the
    run was made with different output-determining settings, unless ``force`` or the run produced nothing
    yet (:func:`produced_anything`: a corrected config is then simply taken). Returns the differing keys.
    ``notes`` (name -> text) head the file as YAML comments: facts of this invocation, not settings."""
    current = to_dict(cfg)
    changed: list[str] = []
    if run_storage.exists(CONFIG_KEY):
        where = run_storage.uri_of(CONFIG_KEY)
        try:
            saved = yaml.safe_load(run_storage.read_bytes(CONFIG_KEY))
        except yaml.YAMLError as exc:
            raise RunConfigMismatch(f"{where}: not valid YAML ({exc}); fix or remove it") from None
        if not isinstance(saved, dict):
            raise RunConfigMismatch(f"{where}: expected a mapping of config sections")
        changed = config_diff(saved, current, to_dict(type(cfg)()))
        if changed and not force and not produced_anything(run_storage):
            log.info("run '%s' produced nothing yet: its config is replaced (%s)", cfg.run.name, "; ".join(changed))
        elif changed and not force:
            raise RunConfigMismatch(
                f"run '{cfg.run.name}' at {run_storage.uri_of('')} was made with a different config "
                f"({where}); changed output-determining settings:\n  " + "\n  ".join(changed) +
                "\nUse a new run name (--set run.name=...) or pass --force to continue this run with the "
                "new settings: every unit of the stages run whose fingerprint differs (settings, inputs or "
                "code) is then redone, so name only the stages the change is for (e.g. --stages "
                "train,finetune,evaluate) to keep the others' results as they are.")
        if changed:
            log.warning("--force: continuing run '%s' with changed settings: %s", cfg.run.name, "; ".join(changed))
    header = "".join(f"# {name}: {text}\n" for name, text in (notes or {}).items())
    run_storage.write_bytes(CONFIG_KEY, (header + yaml.safe_dump(current, sort_keys=False)).encode())
    return changed
