"""Stage ``finetune`` (marepo_S): the trained regressor fine-tuned on one evaluation scene's mapping scan.

Per evaluation scene (docs/reference.md, 2.3): the scene's ``orig`` head (mapped on scan 0) gives correspondences
for its own mapping frames, the original plus the generate section's augmented variants, produced by
the generate stage's unit function (:func:`pipelines.stages.generate.run_generate_unit`, asked for scan 0) so
the data are made exactly as the training data are; they go to ``finetune/<scene>/data/``.

Training starts from ``train/<name>/regressor.pt`` with marepo_S's schedule (``regressor.optim``:
constant ``finetune_lr``, ``finetune_epochs``, ``finetune_batch_size``; jitter as in training) in one
process, and writes ``finetune/<scene>/regressor.pt``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import logging
import time
from dataclasses import dataclass, field

import pyarrow as pa

from marepo.device import pick_device
from marepo.regressor.checkpoint import load_marepo_regressor, save_marepo_regressor
from marepo.regressor.optim import for_finetuning
from pipelines.store import manifest as manifest_lib
from pipelines.store.dataset_source import RunDatasets
from pipelines.stages.generate import ENCODER_KEY, head_key, run_generate_unit
from pipelines.stages.train import TrainConfig, WorkerEnv, train_worker
from pipelines.stages.train_data import DatasetIndex, index_from_manifest, steps_per_epoch
from pipelines.stages.train_progress import TrainProgress
from pipelines.store.units import Fingerprint, Unit, resolve_scenes

log = logging.getLogger(__name__)

STAGE = "finetune"


@dataclass
class FinetuneConfig:
    """marepo_S fine-tuning (its hyper-parameters are ``regressor.optim.finetune_*``)."""

    # Evaluation scenes to fine-tune on; empty = all of run.eval_scenes.
    scenes: list[str] = field(default_factory=list)
    device: str = "auto"
    seed: int = 0
    shuffle_window: int = 2048

    def validate(self) -> None:
        if self.shuffle_window < 1:
            raise ValueError(f"shuffle_window: expected >= 1, got {self.shuffle_window}")


def scene_prefix(scene: str) -> str:
    return f"{STAGE}/{scene}"


def model_key(scene: str) -> str:
    return f"{scene_prefix(scene)}/regressor.pt"


def mapping_correspondences(cfg, run_storage, scene: str, source: RunDatasets | None = None
                            ) -> tuple[object, DatasetIndex]:
    """Write the scene's mapping-scan shards (see the module docstring); returns the scene's data
    storage and their index. Rerunning rewrites the same deterministic objects."""
    data = run_storage.child(f"{scene_prefix(scene)}/data")
    encoder_bytes = run_storage.read_bytes(ENCODER_KEY)
    head_bytes = run_storage.read_bytes(head_key(scene, "orig"))
    source = source or RunDatasets(cfg.run)
    payload = {**source.unit_payload(cfg.run, scene), "seed": cfg.run.seed, "query_scan": 0,
               "encoder_sha256": hashlib.sha256(encoder_bytes).hexdigest(),
               "head_sha256": hashlib.sha256(head_bytes).hexdigest()}
    unit = Unit(STAGE, scene, "orig", Fingerprint({"head": payload["head_sha256"]}), payload)
    result = run_generate_unit(cfg.generate, cfg.preprocess, unit, run_storage, attempt=1, out=data)
    return data, write_unit_manifest(data, unit, result)


def write_unit_manifest(data, unit: Unit, result) -> DatasetIndex:
    """``manifest.parquet`` in ``data`` for one unit's shards (a :class:`pipelines.store.units.UnitResult`)
    and the trainer's index of them."""
    rows = {name: [] for name in manifest_lib.MANIFEST_SCHEMA.names}
    manifest_lib.add_object_rows(rows, unit, unit.fingerprint.value, result.objects)
    table = pa.Table.from_pydict(rows, schema=manifest_lib.MANIFEST_SCHEMA)
    data.write_parquet("manifest.parquet", table)
    return index_from_manifest(table, where=data.uri_of("manifest.parquet"))


def finetune_scene(cfg, run_storage, scene: str, base_model_bytes: bytes, source: RunDatasets | None = None) -> dict:
    """Fine-tune the regressor in ``base_model_bytes`` on ``scene``'s mapping frames; writes
    ``finetune/<scene>/regressor.pt`` and returns facts for the stage summary."""
    t0 = time.perf_counter()
    data, index = mapping_correspondences(cfg, run_storage, scene, source)
    t_data = time.perf_counter() - t0
    base = load_marepo_regressor(io.BytesIO(base_model_bytes))
    regressor_cfg = dataclasses.replace(base.cfg, optim=for_finetuning(cfg.regressor.optim))
    train_cfg = TrainConfig(name=f"finetune-{scene}", num_workers=1, use_gpu=False, seed=cfg.finetune.seed,
                            shuffle_window=cfg.finetune.shuffle_window)
    steps = steps_per_epoch(index, 1, regressor_cfg.optim.batch_size)
    with TrainProgress(f"finetune {scene}", steps, regressor_cfg.optim.epochs, log) as progress:
        env = WorkerEnv(device=pick_device(cfg.finetune.device), log_metrics=progress.observe)
        model, _ = train_worker(regressor_cfg, train_cfg, data, index, env, init_weights=base.state_dict())
    buf = io.BytesIO()
    save_marepo_regressor(model.cpu().eval(), buf, meta={"scene": scene, "frames": index.n_frames})
    run_storage.write_bytes(model_key(scene), buf.getvalue())
    return {"scene": scene, "frames": index.n_frames, "samples": sum(len(v) for g in index.frames for v in g),
            "data_s": t_data, "train_s": time.perf_counter() - t0 - t_data, "model": model_key(scene)}


def run(cfg, run_storage, base_model_key: str, source: RunDatasets | None = None) -> dict:
    """Fine-tune every configured evaluation scene that has no model yet; writes ``finetune/manifest.parquet``
    (each scene's regressor) and ``finetune/_SUCCESS`` and returns its summary. Idempotent per scene."""
    success = f"{STAGE}/_SUCCESS"
    if run_storage.exists(success):
        return run_storage.read_json(success)
    source = source or RunDatasets(cfg.run)
    _, eval_scenes = resolve_scenes(cfg.run, source)
    scenes = cfg.finetune.scenes or eval_scenes
    unknown = sorted(set(scenes) - set(eval_scenes))
    if unknown:
        raise ValueError(f"finetune.scenes: {unknown} are not evaluation scenes (run.eval_scenes: {eval_scenes})")
    base = run_storage.read_bytes(base_model_key)
    done = []
    for scene in scenes:
        if run_storage.exists(model_key(scene)):
            log.info("finetune %s: already done", scene)
            done.append({"scene": scene, "model": model_key(scene), "skipped": True})
            continue
        done.append(finetune_scene(cfg, run_storage, scene, base, source))
        log.info("finetune %s: %s", scene, done[-1])
    summary = {"stage": STAGE, "base_model": base_model_key, "scenes": done, "created": time.time()}
    outputs = [(scene, manifest_lib.object_record(run_storage, model_key(scene))) for scene in scenes]
    return manifest_lib.write_outputs_manifest(run_storage, STAGE, outputs, summary)
