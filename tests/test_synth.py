"""The synthetic world: multi-view consistency through the readers, determinism, idempotency, CLI."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import yaml

from marepo.datasets import load_depth, read_scene
from marepo.datasets.synth import SynthConfig, generate_dataset
from marepo.geometry import backproject_depth, invert_pose, project_points, rotation_angle_deg
from marepo.image import load_gray
from orchestration.cli import main
from pipelines.config import load_config

CONSISTENCY = SynthConfig(scenes=1, frames_per_scan=8, width=180, height=240, seed=3)
TINY = SynthConfig(scenes=2, frames_per_scan=2, width=24, height=32, objects=3)


@pytest.fixture(scope="module", params=["mapfree", "dsac"])
def scene(request, tmp_path_factory):
    root = generate_dataset(CONSISTENCY, request.param, tmp_path_factory.mktemp(request.param))
    return read_scene(root / "s00000", request.param)


def reproject(frame_a, frame_b, pose_w2c_b_44=None):
    """Back-project a's depth and project into b.

    Returns the fractions of the points inside b's image whose depth agrees with b's rendered depth and
    that contradict it (b sees something farther away, or sky, where the point should hide it; a nearer
    surface in b is an occlusion, not a contradiction), the fraction inside b's image, and the pixel pairs
    that agree.
    """
    depth_a = load_depth(frame_a.depth_path)
    depth_b = load_depth(frame_b.depth_path)
    rows, cols = np.nonzero(depth_a > 0)
    uv_a = np.stack([cols + 0.5, rows + 0.5], axis=1)
    points_w = backproject_depth(depth_a[rows, cols], frame_a.K_33, frame_a.pose_c2w_44, uv_n2=uv_a)
    w2c = invert_pose(frame_b.pose_c2w_44) if pose_w2c_b_44 is None else pose_w2c_b_44
    uv_b, z_b = project_points(points_w, w2c, frame_b.K_33)
    ok = np.isfinite(uv_b).all(axis=1)
    ok[ok] &= (uv_b[ok, 0] >= 0) & (uv_b[ok, 0] < frame_b.width) & (uv_b[ok, 1] >= 0) & (uv_b[ok, 1] < frame_b.height)
    col_b = np.floor(uv_b[ok, 0]).astype(int)
    row_b = np.floor(uv_b[ok, 1]).astype(int)
    # The exact depth at a sub-pixel position lies between the depths of the 2x2 pixel centres around it.
    c0 = np.clip(np.floor(uv_b[ok, 0] - 0.5).astype(int), 0, frame_b.width - 2)
    r0 = np.clip(np.floor(uv_b[ok, 1] - 0.5).astype(int), 0, frame_b.height - 2)
    around = np.stack([depth_b[r0, c0], depth_b[r0, c0 + 1], depth_b[r0 + 1, c0], depth_b[r0 + 1, c0 + 1]], axis=1)
    z = z_b[ok]
    tol = 0.02 * z + 0.02
    valid = around > 0
    lo = np.where(valid, around, np.inf).min(axis=1)
    hi = np.where(valid, around, -np.inf).max(axis=1)
    agree = valid.any(axis=1) & (z > lo - tol) & (z < hi + tol)
    contradicted = ~valid.any(axis=1) | (lo > z + tol)
    src = (rows[ok][agree], cols[ok][agree])
    dst = (row_b[agree], col_b[agree])
    if not agree.size:
        return 0.0, 1.0, 0.0, src, dst
    return agree.mean(), contradicted.mean(), ok.mean(), src, dst


def test_depth_and_pixels_agree_between_frames_of_a_scan(scene):
    frames = scene.scans[0].frames
    a, b = frames[3], frames[4]
    agree, contradicted, visible, src, dst = reproject(a, b)
    # Frames 3 and 4 are ~20 degrees apart on the arc, so some points are occluded; none may be contradicted.
    assert visible > 0.5 and agree > 0.6 and contradicted < 0.02, (visible, agree, contradicted)
    gray_a, gray_b = load_gray(a.image_path).astype(float), load_gray(b.image_path).astype(float)
    diff = np.abs(gray_a[src] - gray_b[dst])
    shuffled = np.abs(gray_a[src] - np.random.default_rng(0).permutation(gray_b[dst]))
    assert np.median(diff) < 8 and np.median(diff) < 0.3 * np.median(shuffled), (np.median(diff), np.median(shuffled))
    # The same test fails for a wrong convention: reading the c2w pose as if it were w2c.
    wrong_agree, *_ = reproject(a, b, pose_w2c_b_44=b.pose_c2w_44)
    assert wrong_agree < 0.3


def test_depth_agrees_between_the_two_scans(scene):
    """Mapping and query scans see the same place from different paths (Map-free: via w2c quaternions)."""
    pairs = [(a, b) for a in scene.scans[0].frames[::2] for b in scene.scans[1].frames[::2]]
    results = [reproject(a, b) for a, b in pairs]
    # Every pair is consistent (occlusions allowed), and some pairs overlap well.
    worst = max(contradicted for _, contradicted, visible, *_ in results if visible > 0.2)
    best = max(agree * visible for agree, _, visible, *_ in results)
    assert worst < 0.02 and best > 0.4, (worst, best)
    centres = [np.array([f.pose_c2w_44[:3, 3] for f in s.frames]) for s in scene.scans]
    assert np.abs(np.concatenate(centres)).max() < 10.0  # metres from the first camera, like Map-free
    # Different paths: the query scan is not a copy of the mapping scan.
    gaps = np.linalg.norm(centres[0][:, None] - centres[1][None], axis=-1).min(axis=1)
    assert gaps.max() > 0.5


def test_relight_query_off_lights_both_scans_alike(tmp_path):
    """Off (7-Scenes-like): a surface point has the colour in the query scan that it has in the mapping
    scan (diffuse shading, same sun and exposure); on (the default, Map-free-like) it does not. The
    mapping scan and the geometry are the same either way."""
    relit_root = generate_dataset(CONSISTENCY, "mapfree", tmp_path / "relit")
    same_cfg = dataclasses.replace(CONSISTENCY, relight_query=False)
    same_root = generate_dataset(same_cfg, "mapfree", tmp_path / "same")
    assert same_cfg.scene_fingerprint("mapfree", 0) != CONSISTENCY.scene_fingerprint("mapfree", 0)
    relit, same = (read_scene(root / "s00000", "mapfree") for root in (relit_root, same_root))
    for a, b in zip(relit.scans[0].frames, same.scans[0].frames):
        assert a.image_path.read_bytes() == b.image_path.read_bytes()
    for a, b in zip(relit.scans[1].frames, same.scans[1].frames):
        assert np.array_equal(a.pose_c2w_44, b.pose_c2w_44)
        assert np.array_equal(load_depth(a.depth_path), load_depth(b.depth_path))

    def colour_gap(scene):
        """Median |grey level difference| of pixels that see the same surface point in both scans."""
        gaps = []
        for a in scene.scans[0].frames[::2]:
            for b in scene.scans[1].frames[::2]:
                agree, _, visible, src, dst = reproject(a, b)
                if agree * visible > 0.2:
                    gaps.append(np.abs(load_gray(a.image_path)[src].astype(float)
                                       - load_gray(b.image_path)[dst].astype(float)))
        assert gaps, "no overlapping frame pair"
        return float(np.median(np.concatenate(gaps)))

    same_gap, relit_gap = colour_gap(same), colour_gap(relit)
    assert same_gap < 0.5 * relit_gap, (same_gap, relit_gap)


def test_scans_are_smooth_hand_held_paths(scene):
    for scan in scene.scans:
        poses = np.array([f.pose_c2w_44 for f in scan.frames])
        steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
        turns = rotation_angle_deg(poses[1:, :3, :3], poses[:-1, :3, :3])
        assert steps.max() < 4 * np.median(steps) and turns.max() < 45


def test_same_seed_same_bytes_other_seed_other_images(tmp_path):
    first = generate_dataset(TINY, "mapfree", tmp_path / "a")
    second = generate_dataset(TINY, "mapfree", tmp_path / "b")
    files = sorted(p.relative_to(first) for p in first.rglob("*") if p.is_file())
    assert len(files) == 2 * (1 + 2 * 2 * 2 + 2)  # marker, jpg+depth per frame, poses+intrinsics
    assert all((first / f).read_bytes() == (second / f).read_bytes() for f in files)
    other = generate_dataset(dataclasses.replace(TINY, seed=1), "mapfree", tmp_path / "c")
    image = Path("s00000/seq0/frame_00001.jpg")
    assert (other / image).read_bytes() != (first / image).read_bytes()


def test_rerun_is_a_no_op_and_changed_settings_rerender(tmp_path):
    root = generate_dataset(TINY, "dsac", tmp_path)
    stamps = {p: p.stat().st_mtime_ns for p in root.rglob("*") if p.is_file()}
    generate_dataset(TINY, "dsac", tmp_path)
    assert {p: p.stat().st_mtime_ns for p in root.rglob("*") if p.is_file()} == stamps
    (root / "s00001" / ".synth.json").unlink()  # an interrupted scene is redone
    more = dataclasses.replace(TINY, frames_per_scan=3)
    generate_dataset(more, "dsac", tmp_path)
    scene = read_scene(root / "s00000")
    assert [len(s.frames) for s in scene.scans] == [3, 3]
    assert not list(tmp_path.glob(".tmp-*"))


def test_synth_cli_flag_form(tmp_path, capsys):
    out = tmp_path / "flags"
    assert main(["synth", "--layout", "dsac", "--scenes", "1", "--frames", "2", "--out", str(out),
                 "--size", "32x24", "--seed", "5", "--workers", "1"]) == 0
    frame = read_scene(out / "s00000").scans[1].frames[0]
    assert (frame.width, frame.height) == (32, 24)
    assert main(["synth", "--layout", "dsac", "--out", str(out)]) == 2
    assert "missing --scenes, --frames" in capsys.readouterr().err


def test_synth_cli_config_form_renders_the_preset_section(tmp_path, capsys):
    config = tmp_path / "tiny.yaml"
    config.write_text(yaml.safe_dump({"base": "demo", "run": {"dataset": str(tmp_path / "data"), "layout": "mapfree"},
                                      "synth": {"scenes": 1, "frames_per_scan": 2, "width": 24, "height": 32}}))
    assert main(["synth", str(config), "--workers", "2"]) == 0
    assert "(rendered 1, 0 already complete)" in capsys.readouterr().out
    assert main(["synth", str(config), "--set", "synth.scenes=2", "--workers", "2"]) == 0
    assert "(rendered 1, 1 already complete)" in capsys.readouterr().out
    assert sorted(p.name for p in (tmp_path / "data").iterdir()) == ["s00000", "s00001"]
    marker = tmp_path / "data" / "s00001" / ".synth.json"
    stamp = marker.stat().st_mtime_ns
    assert main(["synth", str(config), "--set", "synth.scenes=2"]) == 0
    assert marker.stat().st_mtime_ns == stamp
    assert "nothing rendered: every scene was already complete" in capsys.readouterr().out
    assert main(["synth", str(config), "--scenes", "3"]) == 2
    assert "not used with a CONFIG" in capsys.readouterr().err


def test_presets_carry_synth_and_preprocess_sections():
    demo = load_config("demo")
    assert demo.synth.width * demo.synth.height <= 240 * 320 and demo.synth.scenes <= 8
    paper = load_config("mapfree-paper")
    assert paper.preprocess.short_side == 480 and (paper.synth.width, paper.synth.height) == (540, 720)
    bench = load_config("synth-bench")
    assert 30 <= bench.synth.scenes <= 40
