"""A hand-built run folder for the evaluation-side tests (no Ray): one tiny synthetic scene, a
random-weight encoder, a briefly mapped ``orig`` head and an untrained small regressor stand in for
the map, generate and train stages."""

from __future__ import annotations

import io
from pathlib import Path

import torch
import yaml

from marepo.ace.buffer import AugmentConfig
from marepo.ace.encoder import Encoder
from marepo.ace.head import HeadConfig
from marepo.ace.mapping import MappingConfig, train_head
from marepo.checkpoints import save_ace_encoder, save_ace_head
from marepo.config import from_dict, merge, to_dict
from marepo.datasets import read_scene
from marepo.datasets.synth import SynthConfig, generate_dataset
from marepo.image import orient_scene
from marepo.regressor import MarepoRegressor
from marepo.regressor.checkpoint import save_marepo_regressor
from pipelines.stages import evaluate
from pipelines.config import PipelineConfig
from pipelines.stages.generate import ENCODER_KEY, head_key
from pipelines.store.run_config import CONFIG_KEY
from pipelines.store.storage import Storage

SCENE = "s00000"


def tiny_eval_run(root: Path, name: str, overrides: dict):
    """Render the scene under ``root/data``, write the resolved config (as ``marepo run`` saves it),
    encoder, head and regressor into the run folder ``root/runs/<name>``; returns ``(cfg, scene,
    run_storage)``. ``overrides`` merge into the config."""
    generate_dataset(SynthConfig(scenes=1, frames_per_scan=6, width=48, height=64, objects=4), "mapfree", root / "data")
    cfg = from_dict(PipelineConfig, merge({
        "run": {"name": name, "storage": str(root / "runs"), "dataset": str(root / "data"), "layout": "mapfree",
                "eval_scenes": [SCENE], "train_scenes": []},
        "preprocess": {"short_side": 48},
        "generate": {"variants": 1, "crop_height": 48, "crop_width": 64, "batch_size": 4, "device": "cpu"},
        "regressor": {"d_model": 32, "nhead": 4, "nlayers": 3, "groups": 3},
        "evaluate": {"device": "cpu", "batch_size": 4},
        "finetune": {"device": "cpu", "shuffle_window": 8},
    }, overrides))
    scene = orient_scene(read_scene(root / "data" / SCENE, "mapfree"), cfg.preprocess)  # as the stages read it
    torch.manual_seed(0)
    encoder = Encoder().eval()
    head, _ = train_head(scene.scans[0].frames, encoder, HeadConfig(width=32, num_blocks=0),
                         MappingConfig(buffer_size=4096, samples_per_image=256, batch_size=512, epochs=2,
                                       augment=AugmentConfig()), cfg.preprocess, 0, torch.device("cpu"))
    run_storage = Storage.from_uri(cfg.run.storage).child(cfg.run.name)
    run_storage.write_bytes(CONFIG_KEY, yaml.safe_dump(to_dict(cfg), sort_keys=False).encode())
    for key, save, module in ((ENCODER_KEY, save_ace_encoder, encoder), (head_key(SCENE, "orig"), save_ace_head, head),
                              (evaluate.regressor_key(cfg.train.name), save_marepo_regressor,
                               MarepoRegressor(cfg.regressor))):
        buf = io.BytesIO()
        save(module, buf)
        run_storage.write_bytes(key, buf.getvalue())
    return cfg, scene, run_storage
