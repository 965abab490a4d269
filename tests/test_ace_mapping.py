"""ACE mapping end to end on a demo-size synthetic scene: train, reload bit-identically, relocalise.

The scene is the demo preset's world (``configs/demo.yaml``: 180x240 frames, short side 180) and the
head, buffer and RANSAC settings are the demo preset's, with the committed pretrained encoder. The
thresholds below come from measurements on this scene (docs/benchmarks/ace.md) with margin; the same
evaluation must fail for an untrained head.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from marepo.ace.head import HeadConfig
from marepo.ace.mapping import MappingConfig, camera_centre_mean, new_head, train_head
from marepo.ace.quality import QualityThresholds, head_quality
from marepo.checkpoints import load_ace_encoder, load_ace_head, save_ace_head
from marepo.datasets import read_scene
from marepo.datasets.synth import generate_scene
from pipelines.config import load_config

CPU = torch.device("cpu")
# Measured on the demo scene (see module docstring); a head must meet all of them.
THRESHOLDS = QualityThresholds(max_median_t_m=0.30, max_median_r_deg=5.0, min_inlier_ratio=0.2)


@pytest.fixture(scope="module")
def demo():
    cfg = load_config("demo")
    return cfg, load_ace_encoder(cfg.encoder.resolved_path())


@pytest.fixture(scope="module")
def scene(demo, tmp_path_factory):
    cfg, _ = demo
    root = tmp_path_factory.mktemp("ace_demo")
    return read_scene(generate_scene(dataclasses.replace(cfg.synth, scenes=1), "mapfree", root, 0), "mapfree")


@pytest.fixture(scope="module")
def trained(demo, scene):
    cfg, encoder = demo
    torch.set_num_threads(2)
    return train_head(scene.scans[0].frames, encoder, cfg.head, cfg.mapping, cfg.preprocess, 0, CPU)


def query_report(head, encoder, scene, cfg, every=2):
    queries = scene.scans[1].frames[::every]
    return head_quality(head, encoder, scene.scans[0].frames, queries, cfg.preprocess, cfg.ransac, CPU, THRESHOLDS)


def test_demo_head_relocalises_query_scan(demo, scene, trained):
    cfg, encoder = demo
    head, stats = trained
    report = query_report(head, encoder, scene, cfg)
    print("trained demo head:", report, stats["buffer"], stats["train"])
    assert report["passed"], report["problems"]
    assert report["relocalised_on"] == "held_out" and report["frames"] == len(scene.scans[1].frames[::2])


def test_untrained_head_fails_the_same_gate(demo, scene):
    cfg, encoder = demo
    head = new_head(cfg.head, camera_centre_mean(scene.scans[0].frames), seed=0).eval()
    report = query_report(head, encoder, scene, cfg, every=5)  # a hopeless map costs the full RANSAC budget
    print("untrained head:", report)
    assert not report["passed"]
    assert report["median_t_m"] > 3 * THRESHOLDS.max_median_t_m


def test_trained_head_reloads_bit_identically(demo, scene, trained, tmp_path):
    _, encoder = demo
    head, stats = trained
    path = tmp_path / "head.pt"
    save_ace_head(head, path)
    loaded = load_ace_head(path)
    assert list(loaded.state_dict()) == list(head.state_dict())
    assert all(torch.equal(a, b) for a, b in zip(loaded.state_dict().values(), head.state_dict().values()))
    feats = torch.randn(1, 512, 4, 5)
    with torch.no_grad():
        assert torch.equal(loaded(feats), head(feats))
    # The map mean is the mean mapping camera centre, rounded to fp16 as the file stores it.
    mean = camera_centre_mean(scene.scans[0].frames)
    assert np.allclose(stats["mean_fp32"], mean)
    assert stats["mean_fp16"] == torch.tensor(mean).half().float().tolist()


def test_train_head_is_deterministic_under_a_seed(demo, scene):
    _, encoder = demo
    frames = scene.scans[0].frames[:6]
    tiny = MappingConfig(buffer_size=2048, samples_per_image=256, batch_size=512, epochs=2)
    cfg = load_config("demo")
    runs = [train_head(frames, encoder, HeadConfig(width=32), tiny, cfg.preprocess, seed, CPU)[0].state_dict()
            for seed in (5, 5, 6)]
    assert all(torch.equal(runs[0][k], runs[1][k]) for k in runs[0])
    assert not torch.equal(runs[0]["fc3.weight"], runs[2]["fc3.weight"])
