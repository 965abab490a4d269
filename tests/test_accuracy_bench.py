"""``benchmarks/accuracy.py`` at smoke scale: one tiny held-out scene in a hand-built run folder (a
random-weight encoder, a briefly mapped ``orig`` head and an untrained regressor stand in for a
pipeline run; no Ray). Checks the report and tables, the constant-pose baseline against an
independent computation, and one quality relation that holds at this scale: the mean mapping pose
is far closer in rotation than an untrained regressor. (ACE + RANSAC vs the constant pose needs a
converged head: minutes of mapping with the pretrained encoder, beyond this test's budget; the
benchmark run itself reports it.)"""

import io
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from marepo.ace.buffer import AugmentConfig
from marepo.ace.encoder import Encoder
from marepo.ace.head import HeadConfig
from marepo.ace.mapping import MappingConfig, train_head
from marepo.checkpoints import save_ace_encoder, save_ace_head
from marepo.config import from_dict
from marepo.datasets import read_scene
from marepo.datasets.synth import SynthConfig, generate_dataset
from marepo.geometry import rotation_angle_deg
from marepo.regressor import MarepoRegressor
from marepo.regressor.checkpoint import save_marepo_regressor
from pipelines import evaluate
from pipelines.config import PipelineConfig
from pipelines.generate import ENCODER_KEY, head_key
from pipelines.map_stage import report_key
from pipelines.storage import Storage

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import accuracy  # noqa: E402

SCENE = "s00000"


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    root = tmp_path_factory.mktemp("accworld")
    generate_dataset(SynthConfig(scenes=1, frames_per_scan=6, width=48, height=64, objects=4), "mapfree", root / "data")
    cfg = from_dict(PipelineConfig, {
        "run": {"name": "acc", "storage": str(root / "runs"), "dataset": str(root / "data"), "layout": "mapfree",
                "eval_scenes": [SCENE], "train_scenes": []},
        "preprocess": {"short_side": 48},
        "generate": {"variants": 1, "crop_height": 48, "crop_width": 64, "batch_size": 4, "device": "cpu"},
        "regressor": {"d_model": 32, "nhead": 4, "nlayers": 3, "groups": 3, "optim": {"batch_size": 4}},
        "evaluate": {"device": "cpu", "batch_size": 4},
        "finetune": {"device": "cpu", "shuffle_window": 8},
    })
    scene = read_scene(root / "data" / SCENE, "mapfree")
    torch.manual_seed(0)
    encoder = Encoder().eval()
    head, _ = train_head(scene.scans[0].frames, encoder, HeadConfig(width=32, num_blocks=0),
                         MappingConfig(buffer_size=4096, samples_per_image=256, batch_size=512, epochs=2,
                                       augment=AugmentConfig()), cfg.preprocess, 0, torch.device("cpu"))
    run_storage = Storage.from_uri(cfg.run.storage).child(cfg.run.name)
    for key, save, module in ((ENCODER_KEY, save_ace_encoder, encoder), (head_key(SCENE, "orig"), save_ace_head, head),
                              (evaluate.regressor_key(cfg.train.name), save_marepo_regressor, MarepoRegressor(cfg.regressor))):
        buf = io.BytesIO()
        save(module, buf)
        run_storage.write_bytes(key, buf.getvalue())
    run_storage.write_json(report_key(SCENE, "orig"), {"train_s": 12.5})
    report = accuracy.run_accuracy(cfg, run_storage, per_scene_epochs=2, noise_fractions=(0.0, 0.5, 1.0))
    return cfg, scene, run_storage, report


def test_report_and_tables_have_every_method_and_noise_level(bench):
    cfg, scene, run_storage, report = bench
    assert report["scenes"] == [SCENE] and report["per_scene_epochs"] == 2
    # No finetune stage ran in this folder: marepo_S is absent, every other method present.
    assert list(report["methods"]) == ["ace", "marepo", "per_scene", "constant"]
    n_query = len(scene.scans[1].frames)
    for method, result in report["methods"].items():
        (entry,) = result["scenes"]
        assert entry["n_frames"] == n_query
        assert result["average"]["median_t_m"] == entry["median_t_m"]
        assert set(accuracy.TABLE_THRESHOLDS) <= set(entry["pct"])
    assert report["methods"]["ace"]["average"]["mapping_s"] == 12.5
    assert report["methods"]["per_scene"]["average"]["mapping_s"] > 12.5  # head + its own training
    assert report["methods"]["constant"]["average"]["fps"] is None
    assert report["methods"]["marepo"]["average"]["fps"] > 0
    assert run_storage.exists(accuracy.per_scene_key(SCENE, 2))
    assert [row["fraction"] for row in report["noise"]["rows"]] == [0.0, 0.5, 1.0]

    table = accuracy.markdown(report)
    rows = [line for line in table.splitlines() if line.startswith("| ")]
    for method, result in report["methods"].items():
        assert f"| {accuracy.METHODS[method]} | {accuracy._cm_deg(result['scenes'][0])} |" in table
    assert "| 50% |" in table and "| 100% |" in table
    assert len(rows) == 3 + 2 * len(report["methods"]) + len(report["noise"]["rows"])  # + 3 header rows


def test_constant_pose_matches_its_definition_and_beats_an_untrained_regressor(bench):
    _, scene, _, report = bench
    avg = {m: r["average"] for m, r in report["methods"].items()}
    mean_c2w = accuracy.mean_pose_c2w(np.stack([f.pose_c2w_44 for f in scene.scans[0].frames]))
    assert np.allclose(mean_c2w[:3, :3] @ mean_c2w[:3, :3].T, np.eye(3)) and np.linalg.det(mean_c2w[:3, :3]) > 0
    truth = np.stack([f.pose_c2w_44 for f in scene.scans[1].frames])
    t_err = np.linalg.norm(truth[:, :3, 3] - mean_c2w[:3, 3], axis=1)
    r_err = rotation_angle_deg(np.broadcast_to(mean_c2w[:3, :3], truth[:, :3, :3].shape), truth[:, :3, :3])
    assert avg["constant"]["median_t_m"] == pytest.approx(float(np.median(t_err)), rel=1e-9)
    assert avg["constant"]["median_r_deg"] == pytest.approx(float(np.median(r_err)), rel=1e-9)
    # Measured: constant pose ~20 deg (the scans look the same way on average), untrained ~130 deg.
    assert avg["constant"]["median_r_deg"] < 0.5 * avg["marepo"]["median_r_deg"]
    noise = report["noise"]["rows"]
    assert noise[0]["average"]["median_t_m"] == pytest.approx(avg["marepo"]["median_t_m"], abs=1e-9)
    assert noise[-1]["average"]["median_t_m"] != noise[0]["average"]["median_t_m"]


def test_noisy_coordinates_touch_the_requested_fraction():
    class Identity(torch.nn.Module):
        mean = torch.zeros(3)

        def forward(self, x):
            return x

    sc_b3hw = torch.zeros(2, 3, 40, 50)
    noisy = accuracy.NoisyCoordinates(Identity(), 0.4, 0.1, seed=3)(sc_b3hw)
    moved = (noisy != 0).any(dim=1)
    assert abs(moved.float().mean().item() - 0.4) < 0.03
    assert noisy.abs().max().item() <= 0.1
    again = accuracy.NoisyCoordinates(Identity(), 0.4, 0.1, seed=3)(sc_b3hw)
    assert torch.equal(noisy, again)
    with pytest.raises(ValueError, match="fraction"):
        accuracy.NoisyCoordinates(Identity(), 1.5, 0.1, seed=0)


def test_rerun_reproduces_every_error_and_reuses_the_per_scene_model(bench):
    cfg, _, run_storage, report = bench
    model_bytes = run_storage.read_bytes(accuracy.per_scene_key(SCENE, 2))
    again = accuracy.run_accuracy(cfg, run_storage, per_scene_epochs=2, noise_fractions=(0.0, 0.5, 1.0))
    assert run_storage.read_bytes(accuracy.per_scene_key(SCENE, 2)) == model_bytes

    def errors(r):
        rows = [(m, s["median_t_m"], s["median_r_deg"], s["pct"]) for m, v in r["methods"].items() for s in v["scenes"]]
        return rows + [(row["fraction"], row["average"]["median_t_m"], row["average"]["median_r_deg"])
                       for row in r["noise"]["rows"]]

    assert errors(again) == errors(report)
