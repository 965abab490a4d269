"""Stage ``map``: one ACE head per (scene, direction), written in the official head format.

Unit ``map/<scene>.<direction>`` trains a head on the direction's mapping scan (``orig``: scan 0,
``flip``: scan 1) with the preset's ACE settings (:func:`marepo.ace.mapping.train_head`), computes
its quality report (:mod:`marepo.ace.quality`) and writes ``heads/<scene>/<direction>.pt``
(:func:`marepo.checkpoints.save_ace_head`: fp16, buffers included) and ``.json`` (report + training
stats). A head that misses the configured quality thresholds is quarantined (:class:`HeadQualityError`):
its scene direction gets no training data. Pure functions: Ray lives in ``orchestration/``.
"""

from __future__ import annotations

import hashlib
import io
import json
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Literal

import torch

from marepo.ace.mapping import train_head
from marepo.ace.quality import QualityThresholds, head_quality
from marepo.checkpoints import save_ace_head
from marepo.datasets import DatasetError
from marepo.device import describe_precision, pick_device
from pipelines.store import faults, markers
from pipelines.store import manifest as manifest_lib
from pipelines.store.dataset_source import RunDatasets, open_unit_scene
from pipelines.store.input_files import InputFileError, open_input_file
from pipelines.store.storage import file_blocks, sha256_of
from pipelines.stages.generate import ENCODER_KEY, cached_encoder, set_threads
from pipelines.store.units import (DIRECTIONS, check_custom_resources, Fingerprint, StageDef, Unit, UnitResult, code_version,
                             config_digest, map_scan_index)

STAGE = "map"
CODE_MODULES = ["pipelines.stages.map_stage", "marepo.ace.mapping", "marepo.ace.formulation", "marepo.ace.buffer",
                "marepo.ace.head", "marepo.timing",
                "marepo.ace.encoder", "marepo.ace.quality", "marepo.ace.ransac", "marepo.image",
                "marepo.checkpoints"]


class HeadQualityError(RuntimeError):
    """A trained head misses the quality thresholds of the ``map`` section (the scene is quarantined)."""


@dataclass
class MapStageConfig:
    """Placement, retries and quality gates of the mapping stage (ACE settings: ``mapping``, ``head``)."""

    num_cpus: float = 1.0
    num_gpus: float = 0.0  # fractional values pack several heads on one GPU
    # Custom Ray resources per unit (e.g. {marepo_map: 1}): only nodes that declare them take it, so
    # a node group runs only its own stages (infra/k8s/raycluster.yaml declares them per worker group).
    resources: dict[str, float] = field(default_factory=dict)
    max_retries: int = 2
    device: str = "auto"
    # Quality report on every k-th mapping frame, held out of training (0: no held-out slice, the
    # reference maps with every frame; the report then covers the mapping frames only).
    holdout_every: int = 0
    # Gates (0 disables): heads worse than this are quarantined instead of feeding `generate`.
    max_median_t_m: float = 0.0
    max_median_r_deg: float = 0.0
    min_inlier_ratio: float = 0.0
    verify: Literal["size", "checksum"] = "size"  # how finished units are checked on resume

    def validate(self) -> None:
        if self.num_cpus <= 0 or self.num_gpus < 0 or self.max_retries < 0:
            raise ValueError("num_cpus must be > 0, num_gpus and max_retries >= 0")
        check_custom_resources(self.resources)
        if self.holdout_every < 0 or self.holdout_every == 1:
            raise ValueError(f"holdout_every: expected 0 (off) or >= 2, got {self.holdout_every}")
        if min(self.max_median_t_m, self.max_median_r_deg, self.min_inlier_ratio) < 0:
            raise ValueError("quality thresholds must be >= 0 (0 disables a gate)")

    def output_settings(self) -> dict:
        return {"holdout_every": self.holdout_every}


def head_key(scene: str, direction: str) -> str:
    return f"heads/{scene}/{direction}.pt"


def report_key(scene: str, direction: str) -> str:
    return f"heads/{scene}/{direction}.json"


def unit_seed(seed: int, scene: str, direction: str) -> int:
    """Per-head seed: heads differ from each other but each is reproducible from the run seed."""
    return int.from_bytes(hashlib.sha256(f"{seed}/{scene}/{direction}".encode()).digest()[:4], "little")


def split_mapping_frames(frames, holdout_every: int):
    """``(train, held_out)``: every ``holdout_every``-th frame (from the ``holdout_every//2``-th) held out."""
    if holdout_every == 0:
        return list(frames), []
    held = set(range(holdout_every // 2, len(frames), holdout_every))
    return [f for i, f in enumerate(frames) if i not in held], [f for i, f in enumerate(frames) if i in held]


def run_map_unit(cfg, unit: Unit, storage, attempt: int) -> UnitResult:
    """Train, assess and write one head (``cfg``: the PipelineConfig) from the scene the unit fetched."""
    with open_unit_scene(unit.payload, cfg.preprocess) as (scene, fetch):
        return _map_scene(cfg, unit, storage, attempt, scene, fetch)


def _map_scene(cfg, unit: Unit, storage, attempt: int, scene, fetch: dict) -> UnitResult:
    frames = scene.scans[map_scan_index(unit.direction)].frames
    train_frames, held_out = split_mapping_frames(frames, cfg.map.holdout_every)
    set_threads(cfg.map.num_cpus)
    device = pick_device(cfg.map.device)
    # Once per worker process, not per unit (a 22 MB GET each): workers are reused across tasks.
    encoder = cached_encoder(storage, unit.fingerprint.parts["encoder"], device)
    precision = describe_precision(cfg.mapping.precision, device)
    t0 = time.perf_counter()
    head, stats = train_head(train_frames, encoder, cfg.head, cfg.mapping, cfg.preprocess,
                             unit_seed(unit.payload["seed"], unit.scene, unit.direction), device)
    train_s = time.perf_counter() - t0
    faults.unit_point(unit, attempt, "after_training")
    gates = QualityThresholds(cfg.map.max_median_t_m, cfg.map.max_median_r_deg, cfg.map.min_inlier_ratio)
    quality = head_quality(head, encoder, train_frames, held_out, cfg.preprocess, cfg.ransac, device, gates,
                           precision=cfg.mapping.precision)
    if not quality["passed"]:
        raise HeadQualityError(f"{unit.key}: head below the quality gates: {'; '.join(quality['problems'])}")
    buffer = io.BytesIO()
    save_ace_head(head, buffer)
    report = {"unit": unit.key, "scene": unit.scene, "direction": unit.direction,
              "mapping_scan": scene.scans[map_scan_index(unit.direction)].name,
              "mapping_frames": len(train_frames), "held_out_frames": len(held_out),
              "quality": quality, "training": stats, "train_s": train_s, "precision": precision,
              "torch": torch.__version__}
    objects = [markers.put(storage, head_key(unit.scene, unit.direction), buffer.getvalue()),
               markers.put(storage, report_key(unit.scene, unit.direction),
                           (json.dumps(report, indent=2, sort_keys=True, default=float) + "\n").encode())]
    return UnitResult(objects=objects, rows=1, info={"quality": quality, "train_s": train_s, "precision": precision,
                                                        "dataset_fetch": fetch})


def ensure_run_encoder(cfg, storage, force: bool) -> str:
    """Copy the configured encoder into the run (``encoder/encoder.pt``) once; returns its sha256.

    A run keeps the encoder it started with: a different file at ``encoder.path`` is a fingerprint
    change of every unit and is refused unless ``force``. Both files are hashed in blocks (not read whole:
    every stage's planning checks them).
    """
    sha = encoder_sha256(cfg)
    if storage.exists(ENCODER_KEY):
        if storage.sha256(ENCODER_KEY) == sha:
            return sha
        if not force:
            path = cfg.encoder.location()
            raise markers.FingerprintMismatch([(ENCODER_KEY, [f"encoder ({path} differs from the run's copy)"])])
    data = read_encoder_bytes(cfg)
    storage.write_bytes(ENCODER_KEY, data)
    return hashlib.sha256(data).hexdigest()  # of what was copied, should the file have changed meanwhile


@contextmanager
def _encoder_file(cfg) -> Iterator[Path]:
    """The configured encoder's local path (``encoder.path``: a file, or an ``s3://`` object fetched into
    the node's cache); a missing one is a FileNotFoundError naming the setting and what to do."""
    try:
        with open_input_file(cfg.encoder.location(), cfg.run.dataset_cache, cfg.run.dataset_cache_gb) as path:
            yield path
    except InputFileError as exc:
        raise InputFileError(f"encoder.path: {exc} (train one with `marepo pretrain-encoder` or point "
                             "encoder.path at ace_encoder_pretrained.pt, or at an s3:// copy of it)") from None


def read_encoder_bytes(cfg) -> bytes:
    """The bytes of the configured encoder (:func:`_encoder_file`)."""
    with _encoder_file(cfg) as path:
        return path.read_bytes()


def encoder_sha256(cfg) -> str:
    """The sha256 of the configured encoder (:func:`_encoder_file`), read in blocks."""
    with _encoder_file(cfg) as path:
        return sha256_of(file_blocks(path))


def plan(cfg, train_scenes: list[str], eval_scenes: list[str], encoder_sha: str,
         source: RunDatasets | None = None) -> list[Unit]:
    """Both directions of every training scene (their heads feed ``generate``) and ``orig`` of every
    evaluation scene (its head relocalises the query scan in ``evaluate``), from the dataset's listing
    alone (no scene file is opened). A scene that cannot be read still gets its units: running them
    raises the DatasetError, which quarantines them."""
    code = code_version(CODE_MODULES)
    conf = config_digest(cfg.mapping, cfg.head, cfg.preprocess, cfg.ransac, cfg.map.output_settings())
    wanted = [(s, d) for s in train_scenes for d in DIRECTIONS] + [(s, "orig") for s in eval_scenes]
    source = source or RunDatasets(cfg.run)
    units = []
    for scene_id, direction in wanted:
        parts = {"config": conf, "code": code, "encoder": encoder_sha, "seed": str(cfg.run.seed),
                 "inputs": source.scan_digest(scene_id, map_scan_index(direction))}
        units.append(Unit(STAGE, scene_id, direction, Fingerprint(parts),
                          {**source.unit_payload(cfg.run, scene_id), "seed": cfg.run.seed}))
    return units


def scenes_read_by_heads(cfg, storage, scenes: list[str], source: RunDatasets) -> set[str]:
    """The scenes of ``scenes`` whose every scan a finished head read as it is listed now: both
    directions of the scene are in the finished map stage's manifest (``map/_SUCCESS``) with the
    fingerprint this config, code, encoder (``encoder.path``'s file) and the scans' current listing
    give (the "inputs" part hashes each scan's files: names, sizes, versions). Their files parsed then
    and have not changed since. Two or three requests (the ``_SUCCESS`` HEAD, the manifest's two
    columns), none per scene; an empty set when the stage has not finished or anything cannot be read
    (then nothing is vouched for)."""
    try:
        if not storage.exists(manifest_lib.success_key(STAGE)):
            return set()
        encoder_sha = encoder_sha256(cfg)
        rows = manifest_lib.read_manifest(storage, STAGE).select(["unit", "fingerprint"]).to_pylist()
    except Exception:  # noqa: BLE001 - a check that cannot vouch for a scene leaves it to be read
        return set()
    finished = {(row["unit"], row["fingerprint"]) for row in rows}
    changed = {u.scene for u in plan(cfg, scenes, [], encoder_sha, source)
               if (u.key, u.fingerprint.value) not in finished}
    return set(scenes) - changed


def stage_def(cfg) -> StageDef:
    return StageDef(name=STAGE, run=partial(run_map_unit, cfg),
                    outputs=lambda unit: [head_key(unit.scene, unit.direction), report_key(unit.scene, unit.direction)],
                    num_cpus=cfg.map.num_cpus, num_gpus=cfg.map.num_gpus, resources=cfg.map.resources,
                    max_retries=cfg.map.max_retries,
                    quarantine_on=(DatasetError, HeadQualityError))

