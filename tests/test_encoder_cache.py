"""The run's encoder is read from storage once per worker process, not once per unit, by ``map`` and
``generate`` alike (one cache, :func:`pipelines.stages.generate.cached_encoder`), and still checked
against the hash the units were planned with. The units run in this process (as on one reused Ray
worker) against the real S3 server; every GET is counted by a hook on the process's boto3 client."""

from __future__ import annotations

import io

import pytest
import torch

from benchmarks.scale_probe import RequestCounter
from marepo.ace.encoder import Encoder
from marepo.checkpoints import save_ace_encoder
from marepo.datasets.synth import SynthConfig, generate_dataset
from pipelines.config import config_from_dict
from pipelines.stages import generate, map_stage
from pipelines.store import markers
from pipelines.store.dataset_source import RunDatasets
from pipelines.store.storage import Storage
from pipelines.store.units import resolve_scenes


@pytest.fixture
def run(tmp_path, s3_uri):
    generate_dataset(SynthConfig(scenes=1, frames_per_scan=4, width=48, height=64, objects=4), "mapfree",
                     tmp_path / "data")
    torch.manual_seed(0)
    with open(tmp_path / "encoder.pt", "wb") as f:
        save_ace_encoder(Encoder(), f)
    cfg = config_from_dict({
        "run": {"name": "enc", "storage": s3_uri, "dataset": str(tmp_path / "data"), "layout": "mapfree"},
        "preprocess": {"short_side": 48}, "encoder": {"path": str(tmp_path / "encoder.pt")},
        "head": {"width": 32, "num_blocks": 0},
        "mapping": {"buffer_size": 1024, "samples_per_image": 256, "batch_size": 512, "epochs": 1},
        "ransac": {"hypotheses": 16, "max_tries": 200}, "map": {"num_cpus": 1},
        "generate": {"variants": 1, "crop_height": 48, "crop_width": 64, "num_cpus": 1, "device": "cpu"}})
    storage = Storage.from_uri(s3_uri).child("enc")
    source = RunDatasets(cfg.run)
    train, _ = resolve_scenes(cfg.run, source)
    sha = map_stage.ensure_run_encoder(cfg, storage, force=False)
    generate._ENCODERS.clear()  # a fresh worker process
    return cfg, storage, source, train, sha


def _encoder_gets(counter: RequestCounter) -> int:
    return sum(n for what, n in counter.prefixes.items()
               if what.startswith("GetObject ") and what.endswith("/enc/encoder"))


def test_map_and_generate_units_of_one_worker_read_the_encoder_once(run):
    cfg, storage, source, train, sha = run
    counter = RequestCounter()
    with counter.watching(storage.client):
        units = map_stage.plan(cfg, train, [], sha, source)
        done = {u.name: markers.run_unit(map_stage.stage_def(cfg), u, storage)["marker"] for u in units}
        for unit in generate.plan(cfg, storage, train, done, source):
            assert markers.run_unit(generate.stage_def(cfg), unit, storage)["status"] == "done"
    assert len(units) == 2
    # Two heads and two generate units: one 'encoder/encoder.pt' GET (three before: one per head, one for generate).
    assert _encoder_gets(counter) == 1, counter.prefixes


def test_a_replaced_run_encoder_is_refused_not_used(run):
    cfg, storage, source, train, sha = run
    buffer = io.BytesIO()
    save_ace_encoder(Encoder(), buffer)  # other random weights under the run's encoder key
    storage.write_bytes(generate.ENCODER_KEY, buffer.getvalue())
    unit = map_stage.plan(cfg, train, [], sha, source)[0]
    with pytest.raises(RuntimeError, match="differs from the planned"):
        map_stage.run_map_unit(cfg, unit, storage, attempt=1)
