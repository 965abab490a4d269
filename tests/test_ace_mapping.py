"""ACE mapping end to end on a demo-size synthetic scene: train, reload bit-identically, relocalise.

The scene is the demo preset's world (``configs/demo.yaml``: 180x240 frames, short side 180) and the
head, buffer and RANSAC settings are the demo preset's, with the committed pretrained encoder. The
relocalisation gate (THRESHOLDS) is set from measurements of this head; the same evaluation must fail
for an untrained head. The mapping trainer is also checked on its own, with oracle features.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from marepo.ace.buffer import TrainingBuffer, augment_view
from marepo.ace.head import HeadConfig
from marepo.ace.mapping import MappingConfig, camera_centre_mean, new_head, optimise_head, train_head
from marepo.ace.pretrain import cell_targets
from marepo.ace.quality import QualityThresholds, head_quality
from marepo.checkpoints import load_ace_encoder, load_ace_head, save_ace_head
from marepo.datasets import read_scene
from marepo.datasets.synth import generate_scene
from marepo.geometry import invert_pose
from marepo.image import load_frame_depth, load_frame_gray, orient_scene
from pipelines.config import load_config

# Every test here maps the demo scene (or trains on it): an end-to-end tier.
pytestmark = pytest.mark.slow

CPU = torch.device("cpu")
# Measured with the default encoder (benchmarks/ace_demo.py, demo scene s00000 of the indoor world,
# 2,048 mapping iterations in bf16 on a CPU with native bf16, every 2nd query frame; docs/benchmarks/ace.md):
# the demo head reaches 8.0 cm / 1.62 deg median with a 0.68 mapping inlier ratio on seed 0's room and
# 7.8 cm / 1.87 deg, 0.70 on the demo's own seed-2000 room (the courtyard-only encoder before it: 18.9
# cm / 5.4 deg, 0.38); an untrained head fails by far. The gate keeps a
# ~1.5x margin on each, room for fp32 heads on a CPU without native bf16 (a different training run:
# up to 20 % apart on one scene). It is far from ACE's published accuracy: the encoder is the
# project's own, pretrained on one CPU core for 7,300 + 22,000 steps on 16 + 48 synthetic scenes (the
# official one is not available).
THRESHOLDS = QualityThresholds(max_median_t_m=0.12, max_median_r_deg=2.5, min_inlier_ratio=0.45)


@pytest.fixture(scope="module")
def demo():
    cfg = load_config("demo")
    return cfg, load_ace_encoder(cfg.encoder.resolved_path())


@pytest.fixture(scope="module")
def scene(demo, tmp_path_factory):
    cfg, _ = demo
    root = tmp_path_factory.mktemp("ace_demo")
    scene = read_scene(generate_scene(dataclasses.replace(cfg.synth, scenes=1), "mapfree", root, 0), "mapfree")
    return orient_scene(scene, cfg.preprocess)  # as the map stage reads it


@pytest.fixture(scope="module")
def trained(demo, scene):
    cfg, encoder = demo
    # The session's torch threads (conftest.py: one per core, or each xdist worker's share); two forced
    # threads beside a second worker oversubscribe the cores (52 s alone; over 10 min so on a loaded host).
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
    # On the courtyard scene: 1.38 m / 110 deg, inlier ratio 0.0003 (a mean-centred untrained head still
    # places the camera near the map, so rotation and inliers are what separate it by far).
    assert report["median_r_deg"] > 3 * THRESHOLDS.max_median_r_deg
    assert report["inlier_ratio"] < 0.1 * THRESHOLDS.min_inlier_ratio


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


def oracle_buffer(frames, cfg, visits: int, gen: torch.Generator) -> TrainingBuffer:
    """A training buffer of augmented mapping views whose features are random Fourier features of each
    cell's true world point (from the rendered depth): what a perfect encoder could provide."""
    rng = np.random.default_rng(0)
    proj_3F = torch.randn(3, 256, generator=gen) * 1.5  # wavelengths ~0.7 m in a 4-6 m room
    feats, uvs, views, w2c, Ks, K_invs = [], [], [], [], [], []
    for k in range(visits):
        f = frames[k % len(frames)]
        view = augment_view(load_frame_gray(f), f.K_33, f.pose_c2w_44, cfg.preprocess, cfg.mapping.augment,
                            rng, depth_hw=load_frame_depth(f))
        h, w = -(-view.image_1hw.shape[1] // 8), -(-view.image_1hw.shape[2] // 8)
        X_n3, valid_n = cell_targets(view, h, w)
        idx = torch.multinomial(valid_n.float(), cfg.mapping.samples_per_image, replacement=True, generator=gen)
        z_nF = X_n3[idx] @ proj_3F
        feats.append(torch.cat([torch.sin(z_nF), torch.cos(z_nF)], dim=1))
        uvs.append(torch.stack([idx % w * 8 + 4, idx // w * 8 + 4], dim=1).float())
        views.append(torch.full((len(idx),), k))
        w2c.append(invert_pose(view.pose_c2w_44)[:3])
        Ks.append(view.K_33)
        K_invs.append(np.linalg.inv(view.K_33))

    def table(arrays):
        return torch.from_numpy(np.stack(arrays).astype(np.float32))

    return TrainingBuffer(torch.cat(feats), torch.cat(uvs), torch.cat(views), table(w2c), table(Ks), table(K_invs))


def buffer_inlier_fraction(head, buffer: TrainingBuffer, threshold_px: float = 10.0) -> float:
    """Fraction of buffer entries whose predicted point reprojects within ``threshold_px`` in its view."""
    with torch.no_grad():
        sc_n3 = head.forward_flat(buffer.features_nC)
        w2c = buffer.w2c_v34[buffer.view_n]
        c_n3 = (w2c[:, :, :3] @ sc_n3[:, :, None]).squeeze(2) + w2c[:, :, 3]
        p_n3 = (buffer.K_v33[buffer.view_n] @ c_n3[:, :, None]).squeeze(2)
        err_n = (p_n3[:, :2] / p_n3[:, 2:3].clamp(min=1e-3) - buffer.uv_n2).norm(dim=1)
    return float(((c_n3[:, 2] > 0) & (err_n < threshold_px)).float().mean())


def test_mapping_trainer_fits_a_scene_given_informative_features(demo, scene):
    """Isolates the trainer (loss, clamp schedule, optimiser, augmented K and pose, homogeneous output)
    from the encoder: with oracle features the demo head must explain its own mapping views."""
    cfg, _ = demo
    gen = torch.Generator().manual_seed(0)
    buffer = oracle_buffer(scene.scans[0].frames, cfg, visits=8, gen=gen)
    head = new_head(cfg.head, camera_centre_mean(scene.scans[0].frames), seed=0)
    before = buffer_inlier_fraction(head.eval(), buffer)
    mapping = dataclasses.replace(cfg.mapping, buffer_size=len(buffer), epochs=32)  # 256 iterations
    optimise_head(head, buffer, mapping, gen, CPU)
    after = buffer_inlier_fraction(head.eval(), buffer)
    print(f"oracle-feature buffer inliers: untrained {before:.3f}, trained {after:.3f}")
    assert before < 0.05
    assert after > 0.8
