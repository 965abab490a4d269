"""The pipeline's root config: one section per component, each a dataclass defined next to its code.

Presets are package data (``pipelines/presets/<name>.yaml``, so an installed wheel has them); a preset
may start with ``base: <other preset>`` to inherit. :func:`load_config` resolves a preset name, a path,
or the historical ``configs/<name>.yaml`` spelling (from any directory), applies ``--set`` overrides and
validates everything (unknown keys and wrong types are errors naming the dotted path).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from pathlib import Path

import torch
import yaml

from marepo.config import ConfigError, apply_overrides, from_dict, load_yaml, merge, require_at_least
from marepo.ace.encoder import EncoderConfig
from marepo.ace.head import HeadConfig
from marepo.ace.mapping import MappingConfig
from marepo.ace.pretrain import PretrainConfig
from marepo.ace.ransac import RansacConfig
from marepo.datasets.synth import SynthConfig
from marepo.device import describe_precision, pick_device
from marepo.image import PreprocessConfig
from marepo.regressor.model import RegressorConfig
from pipelines.stages.generate import GenerateConfig
from pipelines.stages.map_stage import MapStageConfig
from pipelines.stages.evaluate import EvaluateConfig
from pipelines.stages.finetune import FinetuneConfig
from pipelines.stages.train import TrainConfig

REPO_ROOT = Path(__file__).resolve().parents[1]
PRESET_DIR = Path(__file__).resolve().parent / "presets"
# Presets used to live in the repository's configs/ folder; `configs/<name>.yaml` still names them.
LEGACY_PRESET_FOLDER = "configs"


@dataclass
class EvalDataset:
    """An evaluation dataset besides ``run.dataset`` (the paper: 7-Scenes, Wayspots): its scenes are
    mapped (``orig`` heads, the run's encoder), fine-tuned and evaluated like ``run.eval_scenes``."""

    name: str = ""     # report label, e.g. 7scenes
    path: str = ""     # dataset root (local folder) holding the scene folders
    layout: str = "dsac"
    scenes: list[str] = field(default_factory=list)

    def validate(self) -> None:
        if not self.name or not self.path or not self.scenes:
            raise ValueError("eval_datasets: every entry needs a name, a path and its scenes")
        if self.layout not in ("mapfree", "dsac"):
            raise ValueError(f"eval_datasets {self.name}: layout: expected 'mapfree' or 'dsac', got {self.layout!r}")


@dataclass
class RunConfig:
    """Identity and location of one pipeline run."""

    name: str = "demo"
    # Root URI of all runs: a local folder, file://..., or s3://bucket/prefix. The run lives at <storage>/<name>.
    storage: str = "./runs"
    seed: int = 0
    # Dataset root in the layout below: a local folder (read in place), file://... or s3://bucket/prefix
    # (each unit fetches its scene into the node's cache); `marepo synth` writes one. See
    # marepo/datasets/discovery.py for the roots accepted, e.g. the official Map-free extraction root.
    dataset: str = "./data/demo"
    layout: str = "mapfree"
    # Split of a Map-free extraction root (train, val or test); "" for any other root (a split folder
    # such as mapfree/train, or scene folders). Required when the root has several splits.
    split: str = ""
    # Node-local cache of scenes fetched from object storage ("" = $MAREPO_DATASET_CACHE or
    # ~/.cache/marepo/datasets) and its size bound; placement settings.
    dataset_cache: str = ""
    dataset_cache_gb: float = 50.0
    # Scenes whose heads feed regressor training, and held-out scenes for evaluation only.
    # An empty list means "all scenes of the dataset not listed in the other list".
    train_scenes: list[str] = field(default_factory=list)
    eval_scenes: list[str] = field(default_factory=list)
    # Further evaluation datasets, each with its own root and layout (scene ids unique across the run).
    eval_datasets: list[EvalDataset] = field(default_factory=list)

    def all_eval_scenes(self) -> list[str]:
        """``eval_scenes`` of ``dataset``, then every ``eval_datasets`` scene."""
        return list(self.eval_scenes) + [s for d in self.eval_datasets for s in d.scenes]

    def validate(self) -> None:
        if self.layout not in ("mapfree", "dsac"):
            raise ValueError(f"layout: expected 'mapfree' or 'dsac', got {self.layout!r}")
        if self.split not in ("", "train", "val", "test"):
            raise ValueError(f"split: expected '', 'train', 'val' or 'test', got {self.split!r}")
        if self.dataset_cache_gb <= 0:
            raise ValueError(f"dataset_cache_gb: expected > 0, got {self.dataset_cache_gb}")
        overlap = set(self.train_scenes) & set(self.all_eval_scenes())
        if overlap:
            raise ValueError(f"scenes in both train_scenes and the evaluation scenes: {sorted(overlap)}")
        evals = self.all_eval_scenes()
        repeated = sorted({s for s in evals if evals.count(s) > 1})
        if repeated:
            raise ValueError(f"evaluation scenes named twice (eval_scenes / eval_datasets): {repeated}")


@dataclass
class RayConfig:
    """Where stages execute. Empty address = start a local Ray sized to this machine."""

    address: str = ""
    num_cpus: int = 0  # 0 = all cores of this machine (local Ray only)
    include_dashboard: bool = False
    object_store_memory_mb: int = 0  # 0 = Ray's default
    # The autoscaler's config (launcher YAML/JSON or a KubeRay RayCluster manifest) for preflight to see the
    # node groups at 0 nodes; empty = found on the cluster (orchestration.autoscaler).
    autoscaling_config: str = ""
    # A stage whose units all wait this long without one starting fails, and so does a start of the train
    # stage's worker group (sized for a cloud node's start).
    schedule_timeout_s: float = 900.0


@dataclass
class TrackingConfig:
    """MLflow. Empty tracking_uri = a local SQLite store under the run's storage (local) or ./mlflow."""

    tracking_uri: str = ""
    experiment: str = "marepo-scale"
    registered_model_name: str = "marepo-regressor"
    # How long preflight waits for a tracking server that does not answer yet (a pod still starting).
    wait_s: float = 60.0

    def validate(self) -> None:
        require_at_least(self, 0, "wait_s")


@dataclass
class PipelineConfig:
    run: RunConfig = field(default_factory=RunConfig)
    ray: RayConfig = field(default_factory=RayConfig)
    mlflow: TrackingConfig = field(default_factory=TrackingConfig)
    synth: SynthConfig = field(default_factory=SynthConfig)
    preprocess: PreprocessConfig = field(default_factory=PreprocessConfig)
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    head: HeadConfig = field(default_factory=HeadConfig)
    mapping: MappingConfig = field(default_factory=MappingConfig)
    ransac: RansacConfig = field(default_factory=RansacConfig)
    pretrain: PretrainConfig = field(default_factory=PretrainConfig)
    regressor: RegressorConfig = field(default_factory=RegressorConfig)
    map: MapStageConfig = field(default_factory=MapStageConfig)
    generate: GenerateConfig = field(default_factory=GenerateConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    finetune: FinetuneConfig = field(default_factory=FinetuneConfig)
    evaluate: EvaluateConfig = field(default_factory=EvaluateConfig)

    def validate(self) -> None:
        # train.scenes against the run's scenes as configured (an empty run.train_scenes is resolved from
        # the dataset's listing, so only the train stage can check those: pipelines.stages.train.training_scenes).
        named = set(self.train.scenes)
        if self.run.train_scenes and named - set(self.run.train_scenes):
            raise ValueError(f"train.scenes: {sorted(named - set(self.run.train_scenes))} are not in "
                             f"run.train_scenes {self.run.train_scenes}")
        if named & set(self.run.all_eval_scenes()):
            raise ValueError(f"train.scenes: {sorted(named & set(self.run.all_eval_scenes()))} are evaluation "
                             "scenes (run.eval_scenes / run.eval_datasets), never trained on")

    def resolved_precisions(self) -> dict[str, str]:
        """What each network component's ``precision`` means on this machine's device for it (``auto``
        depends on the CPU: :func:`marepo.device.resolve_precision`); units on other machines record their own."""
        return {"mapping": describe_precision(self.mapping.precision, _device_kind(self.map.device)),
                "generate": describe_precision(self.generate.precision, _device_kind(self.generate.device)),
                "regressor": describe_precision(self.regressor.precision, _device_kind("cuda" if self.train.use_gpu
                                                                                       else "cpu")),
                "evaluate": describe_precision(self.evaluate.precision, _device_kind(self.evaluate.device),
                                               cuda_auto="fp32")}


def _device_kind(name: str) -> torch.device:
    """The device a component's ``device`` setting names, without requiring it here: a driver without a GPU
    describes the precision of GPU workers too (``auto``: this machine's choice)."""
    return pick_device("auto") if name == "auto" else torch.device("cuda" if name.startswith("cuda") else "cpu")


def preset_path(name_or_path: str) -> Path:
    """An existing YAML file, else the packaged preset named ``name`` or ``configs/<name>.yaml``."""
    path = Path(name_or_path)
    if path.suffix in (".yaml", ".yml") and path.exists():
        return path
    legacy = path.suffix in (".yaml", ".yml") and path.parent.as_posix() == LEGACY_PRESET_FOLDER
    candidate = PRESET_DIR / (path.name if legacy else f"{name_or_path}.yaml")
    if candidate.exists():
        return candidate
    known = ", ".join(sorted(p.stem for p in PRESET_DIR.glob("*.yaml")))
    raise ConfigError(f"config {name_or_path!r}: no such file and no preset of that name (presets: {known})")


def _load_raw(path: Path, seen: tuple[Path, ...] = ()) -> dict:
    if path in seen:
        raise ConfigError(f"{path}: circular 'base:' chain {' -> '.join(map(str, seen + (path,)))}")
    try:
        data = load_yaml(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    base = data.pop("base", None)
    if base is not None:
        data = merge(_load_raw(preset_path(str(base)), seen + (path,)), data)
    return data


def load_config(name_or_path: str, overrides: list[str] | tuple[str, ...] = ()) -> PipelineConfig:
    """The preset (name or path) with ``--set`` overrides, validated. An error names the preset's file when
    the preset itself is wrong, else the ``--set`` items it comes from."""
    path = preset_path(name_or_path)
    raw = _load_raw(path)
    try:
        preset = from_dict(PipelineConfig, raw)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    if not overrides:
        return preset
    data = apply_overrides(copy.deepcopy(raw), list(overrides))
    try:
        return from_dict(PipelineConfig, data)
    except ConfigError as exc:
        raise ConfigError(f"{_blamed_overrides(overrides, str(exc))}: {exc}") from None


def _blamed_overrides(overrides: list[str] | tuple[str, ...], message: str) -> str:
    """``--set K=V`` for the overrides inside (or above) the dotted path an error message starts with;
    all of them where none is."""
    where = message.split(":", 1)[0].split("[", 1)[0]
    blamed = [item for item in overrides if _within(item.split("=", 1)[0].strip(), where)]
    return ", ".join(f"--set {item}" for item in blamed or overrides)


def _within(key: str, where: str) -> bool:
    return key == where or key.startswith(f"{where}.") or where.startswith(f"{key}.")


def config_from_dict(data: dict) -> PipelineConfig:
    """Rebuild a resolved config (e.g. the config.yaml saved with a run)."""
    return from_dict(PipelineConfig, data)
