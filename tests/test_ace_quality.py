"""The head quality report's passes: each frame's scene coordinates computed once, in the precision asked for."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from marepo.ace import quality
from marepo.ace.encoder import Encoder
from marepo.ace.head import Head, HeadConfig
from marepo.ace.ransac import RansacConfig
from marepo.datasets.scene import Frame
from marepo.image import PreprocessConfig

CPU = torch.device("cpu")


def frames(folder: Path, n: int, prefix: str) -> list[Frame]:
    rng = np.random.default_rng(len(prefix) + n)
    out = []
    for i in range(n):
        path = folder / f"{prefix}{i}.png"
        cv2.imwrite(str(path), rng.integers(0, 255, (48, 64), dtype=np.uint8))
        K_33 = np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
        pose_c2w_44 = np.eye(4)
        pose_c2w_44[:3, 3] = [0.1 * i, 0.0, 0.0]
        out.append(Frame(f"{prefix}{i}", path, 64, 48, K_33, pose_c2w_44))
    return out


@pytest.fixture
def spy(monkeypatch):
    """Records (frame id, precision) of every scene-coordinate pass the report makes."""
    calls = []
    real = quality.frame_scene_coordinates

    def counting(encoder, head, frame, preprocess_cfg, device, precision="fp32"):
        calls.append((frame.frame_id, precision))
        return real(encoder, head, frame, preprocess_cfg, device, precision)

    monkeypatch.setattr(quality, "frame_scene_coordinates", counting)
    return calls


def report(mapping, held_out, precision="fp32"):
    torch.manual_seed(0)
    ransac = RansacConfig(hypotheses=8, max_tries=20)
    return quality.head_quality(Head(HeadConfig(width=16)), Encoder(), mapping, held_out,
                                PreprocessConfig(short_side=48, orientation="native"), ransac, CPU,
                                max_mapping_frames=3, precision=precision)


def test_without_held_out_frames_each_checked_frame_is_computed_once(tmp_path, spy):
    mapping = frames(tmp_path, 5, "m")
    out = report(mapping, [])
    assert out["relocalised_on"] == "mapping" and out["frames"] == 3 and out["mapping_frames_checked"] == 3
    ids = [frame_id for frame_id, _ in spy]
    assert ids == ["m0", "m2", "m4"]  # evenly spaced, each once, though both parts of the report use them


def test_held_out_frames_get_their_own_pass(tmp_path, spy):
    out = report(frames(tmp_path, 5, "m"), frames(tmp_path, 2, "h"))
    assert out["relocalised_on"] == "held_out" and out["frames"] == 2
    assert [frame_id for frame_id, _ in spy] == ["m0", "m2", "m4", "h0", "h1"]


def test_the_report_runs_in_the_precision_it_is_given(tmp_path, spy):
    mapping = frames(tmp_path, 3, "m")
    bf16 = report(mapping, [], precision="bf16")
    assert {p for _, p in spy} == {"bf16"}
    fp32 = report(mapping, [])
    assert {p for _, p in spy[3:]} == {"fp32"}
    assert bf16["mapping_frames_checked"] == fp32["mapping_frames_checked"] == 3
