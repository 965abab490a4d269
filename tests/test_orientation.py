"""Portrait frames turned to landscape when read: image, depth, K and pose stay consistent."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from marepo.ace.buffer import AugmentConfig
from marepo.ace.head import HeadConfig
from marepo.ace.mapping import MappingConfig, train_head
from marepo.checkpoints import load_ace_encoder, save_ace_head
from marepo.config import ConfigError, from_dict

from marepo.datasets import load_depth, read_scene
from marepo.datasets.synth import SynthConfig, generate_dataset, generate_scene
from marepo.geometry import (backproject_depth, invert_pose, make_K, make_pose, project_points,
                             quarter_turn_intrinsics, quarter_turn_pose, quat_wxyz_to_rotmat)
from marepo.image import (PreprocessConfig, load_frame_depth, load_frame_gray, load_gray, native_pose,
                          orient_image, orient_scene, stored_camera)
from marepo.orientation_check import check_orientation
from orchestration.cli import main as cli_main
from pipelines.config import load_config

SYNTH = SynthConfig(scenes=1, frames_per_scan=4, width=60, height=80, objects=4)
ORIENTATION_WORLD = SynthConfig(scenes=1, frames_per_scan=8, width=96, height=128, objects=6)
CW = PreprocessConfig(orientation="landscape_cw")


@pytest.fixture(scope="module")
def portrait_scene(tmp_path_factory):
    root = generate_dataset(SYNTH, "mapfree", tmp_path_factory.mktemp("portrait"))
    return read_scene(root / "s00000", "mapfree")


def test_every_frame_of_a_portrait_scan_projects_onto_its_turned_pixels(portrait_scene):
    """Depth-derived scene coordinates of the turned frame land on the same pixels of the turned image
    under the turned K and pose, and are the same world points as those of the stored frame."""
    turned = orient_scene(portrait_scene, CW)
    for stored_scan, scan in zip(portrait_scene.scans, turned.scans):
        for stored, frame in zip(stored_scan.frames, scan.frames):
            assert (stored.width, stored.height) == (60, 80) and (frame.width, frame.height) == (80, 60)
            gray, depth = load_frame_gray(frame), load_frame_depth(frame)
            assert gray.shape == depth.shape == (60, 80) and frame.quarter_turns == 1
            # One clockwise turn: the stored pixel (row r, col c) sits at (row c, col H - 1 - r).
            stored_gray, stored_depth = load_gray(stored.image_path), load_depth(stored.depth_path)
            assert np.array_equal(gray[:, ::-1].T, stored_gray) and np.array_equal(depth[:, ::-1].T, stored_depth)
            X_hw3 = backproject_depth(depth, frame.K_33, frame.pose_c2w_44)
            valid = depth > 0
            uv, z = project_points(X_hw3[valid], invert_pose(frame.pose_c2w_44), frame.K_33)
            v, u = np.nonzero(valid)
            assert np.allclose(uv, np.stack([u + 0.5, v + 0.5], axis=1), atol=1e-6) and (z > 0).all()
            X_stored_hw3 = backproject_depth(stored_depth, stored.K_33, stored.pose_c2w_44)
            assert np.allclose(X_hw3[:, ::-1].transpose(1, 0, 2), X_stored_hw3, atol=1e-9)
            assert np.allclose(frame.pose_c2w_44[:3, 3], stored.pose_c2w_44[:3, 3])  # same camera centre
            assert np.allclose(native_pose(frame.pose_c2w_44, frame.quarter_turns), stored.pose_c2w_44)


def test_native_keeps_frames_and_landscape_frames_are_never_turned(portrait_scene):
    native = orient_scene(portrait_scene, PreprocessConfig(orientation="native"))
    assert all(f.quarter_turns == 0 and (f.width, f.height) == (60, 80) for s in native.scans for f in s.frames)
    once = orient_scene(portrait_scene, CW)
    twice = orient_scene(once, PreprocessConfig())  # already landscape: unchanged, whichever direction
    assert all(a.quarter_turns == b.quarter_turns == 1 and np.array_equal(a.K_33, b.K_33)
               for sa, sb in zip(once.scans, twice.scans) for a, b in zip(sa.frames, sb.frames))


def test_loose_image_turn_matches_the_scene_turn(portrait_scene):
    stored = portrait_scene.scans[1].frames[2]
    for cfg, expected_turns in ((CW, 1), (PreprocessConfig(), -1)):
        frame = orient_scene(portrait_scene, cfg).scans[1].frames[2]
        gray, K_33, turns = orient_image(load_gray(stored.image_path), stored.K_33, cfg)
        assert turns == expected_turns and np.array_equal(gray, load_frame_gray(frame)) and np.allclose(K_33, frame.K_33)


def test_counter_clockwise_is_the_default_and_the_clockwise_frame_turned_half_way(portrait_scene):
    """landscape_ccw (the default) turns the top edge to the left: the stored pixel (row r, col c) sits
    at (row W - 1 - c, col r); it is the clockwise frame turned 180 degrees, K and pose alike."""
    assert PreprocessConfig().orientation == "landscape_ccw"
    stored = portrait_scene.scans[0].frames[1]
    ccw = orient_scene(portrait_scene, PreprocessConfig()).scans[0].frames[1]
    cw = orient_scene(portrait_scene, CW).scans[0].frames[1]
    assert ccw.quarter_turns == -1 and (ccw.width, ccw.height) == (80, 60)
    assert np.array_equal(load_frame_gray(ccw)[::-1].T, load_gray(stored.image_path))
    assert np.array_equal(load_frame_gray(ccw), load_frame_gray(cw)[::-1, ::-1])
    assert np.allclose(quarter_turn_pose(cw.pose_c2w_44, 2), ccw.pose_c2w_44)
    assert np.allclose(quarter_turn_intrinsics(cw.K_33, 80, 60, 2), ccw.K_33)
    assert np.allclose(native_pose(ccw.pose_c2w_44, ccw.quarter_turns), stored.pose_c2w_44)
    K, size = stored_camera(ccw)
    assert np.allclose(K, stored.K_33) and size == (60, 80)


def test_the_old_landscape_name_is_refused_with_the_choices():
    with pytest.raises(ConfigError, match="landscape_ccw"):
        from_dict(PreprocessConfig, {"orientation": "landscape"})


@pytest.mark.slow
def test_orientation_check_names_the_direction_a_head_was_mapped_with(tmp_path, capsys):
    """A head mapped on clockwise-turned frames: its coordinates agree with the poses only when the
    frames are read clockwise again, and the CLI says so."""
    cfg = load_config("demo")
    encoder = load_ace_encoder(cfg.encoder.resolved_path())
    scene_dir = generate_scene(ORIENTATION_WORLD, "mapfree", tmp_path / "data", 0)
    frames = orient_scene(read_scene(scene_dir, "mapfree"), dataclasses.replace(CW, short_side=96)).scans[0].frames
    torch.manual_seed(0)
    head, _ = train_head(frames, encoder, HeadConfig(width=64, num_blocks=1),
                         MappingConfig(buffer_size=8192, samples_per_image=512, batch_size=512, epochs=8,
                                       augment=AugmentConfig()),
                         dataclasses.replace(CW, short_side=96), 0, torch.device("cpu"))
    result = check_orientation(scene_dir, encoder, head, short_side=96, max_frames=8)
    others = [share for name, share in result.shares.items() if name != "landscape_cw"]
    assert result.trained_with == "landscape_cw" and result.shares["landscape_cw"] > 3 * max(others)
    with open(tmp_path / "head.pt", "wb") as f:
        save_ace_head(head, f)
    assert cli_main(["datasets", "orientation", "--head", str(tmp_path / "head.pt"), "--scene", str(scene_dir),
                     "--encoder", str(cfg.encoder.resolved_path()), "--short-side", "96", "--frames", "8",
                     "--device", "cpu"]) == 0
    assert capsys.readouterr().out.splitlines()[-1] == "the head was mapped with: landscape_cw (8 mapping frames)"


def test_quarter_turns_compose_and_invert():
    K = make_K(500.0, 510.0, 250.0, 370.0)
    once = quarter_turn_intrinsics(K, 540, 720, 1)
    assert np.allclose(once, make_K(510.0, 500.0, 720 - 370.0, 250.0))
    assert np.allclose(quarter_turn_intrinsics(once, 720, 540, -1), K)
    assert np.allclose(quarter_turn_intrinsics(K, 540, 720, 4), K)
    pose = make_pose(quat_wxyz_to_rotmat(np.array([0.9, 0.1, -0.3, 0.3]) / np.linalg.norm([0.9, 0.1, -0.3, 0.3])),
                     np.array([1.0, -2.0, 0.5]))
    assert np.allclose(quarter_turn_pose(quarter_turn_pose(pose, 1), -1), pose)
    assert np.allclose(quarter_turn_pose(pose, 4), pose)
    # The turned camera's x axis is the stored camera's -y axis (pixel (u, v) -> (H - v, u)).
    assert np.allclose(quarter_turn_pose(pose, 1)[:3, 0], -pose[:3, 1])
