"""The indoor world family (``synth.world: indoor``) and the courtyard family's output pinned unchanged."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from marepo.datasets import load_depth, read_scene
from marepo.datasets.synth import SynthConfig, generate_dataset
from marepo.datasets.synth.indoor import build_room
from marepo.datasets.synth.raycast import Lighting
from marepo.datasets.synth.trajectory import revisit_scan_poses
from pipelines.config import load_config
from test_synth import reproject

INDOOR = SynthConfig(world="indoor", scenes=1, frames_per_scan=8, width=90, height=120, objects=7, seed=3)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = generate_dataset(INDOOR, "mapfree", tmp_path_factory.mktemp("indoor"))
    return read_scene(root / "s00000", "mapfree")


def _room_and_scans(seed: int):
    """The room and scans of scene ``seed`` in the renderer's own frame (as the writer draws them)."""
    world_seed, path_seed, _, _ = np.random.SeedSequence([0, seed]).spawn(4)
    world = build_room(np.random.default_rng(world_seed), 7)
    return world, revisit_scan_poses(np.random.default_rng(path_seed), world, 40)


def test_indoor_frames_see_the_closed_room_and_agree_between_scans(scene):
    for scan in scene.scans:
        assert len(scan.frames) == 8
        for frame in scan.frames[::3]:
            depth = load_depth(frame.depth_path)
            assert depth.shape == (120, 90)
            # No sky in a room, no camera inside furniture, nothing beyond the room's diagonal.
            assert depth.min() > 0.2 and depth.max() < 8.0, (depth.min(), depth.max())
    results = [reproject(a, b) for a in scene.scans[0].frames[::2] for b in scene.scans[1].frames[::2]]
    assert max(c for _, c, visible, *_ in results if visible > 0.2) < 0.02
    assert max(agree * visible for agree, _, visible, *_ in results) > 0.5  # the query revisits the mapped area


@pytest.mark.parametrize("seed", range(12))
def test_cameras_stay_in_the_room_and_the_query_revisits_nearby(seed):
    world, (map_c2w, query_c2w) = _room_and_scans(seed)
    floor, ceiling = world.primitives[0], world.primitives[1]
    centres = np.concatenate([map_c2w, query_c2w])[:, :3, 3]
    assert (np.abs(centres[:, 0]) < floor.half_u).all() and (np.abs(centres[:, 1]) < floor.half_v).all()
    assert (centres[:, 2] > 0.5).all() and (centres[:, 2] < ceiling.centre[2]).all()
    r_xy = np.linalg.norm(centres[:, :2] - world.focus[:2], axis=1)
    assert (r_xy >= world.free_radius[0] - 1e-6).all() and (r_xy <= world.free_radius[1] + 1e-6).all()
    # Every query camera is near some mapping camera (7-Scenes test sequences revisit the mapped room).
    gaps = np.linalg.norm(query_c2w[:, None, :3, 3] - map_c2w[None, :, :3, 3], axis=-1).min(axis=1)
    assert gaps.max() < 0.6 and gaps.max() > 0.05, gaps.max()


@pytest.mark.parametrize("seed", range(4))
def test_no_texture_is_reused_within_a_room(seed):
    world, _ = _room_and_scans(seed)
    materials = [p.material for p in world.primitives]
    assert len(materials) >= 6 + 5  # shell, table (slab + legs) and more
    assert {m.kind for m in materials} == {"marks"}  # non-periodic: no bricks, tiles, stripes or checkers
    assert len({m.seed for m in materials}) == len(materials)


def test_indoor_revisit_changes_only_exposure_and_white_balance_mildly():
    rng = np.random.default_rng(0)
    for _ in range(20):
        first = Lighting.indoor(rng)
        second = Lighting.indoor(rng, like=first)
        assert np.array_equal(second.sun_dir, first.sun_dir)  # the same lamps
        assert (second.sun, second.ambient, second.gamma, second.vignette) == (
            first.sun, first.ambient, first.gamma, first.vignette)
        assert 0.9 <= second.gain / first.gain <= 1.1
        assert np.all(np.abs(second.white_balance / first.white_balance - 1) <= 0.03 + 1e-6)


def test_world_is_validated_and_fingerprinted():
    with pytest.raises(ValueError, match="world: expected 'courtyard' or 'indoor', got 'garden'"):
        SynthConfig(world="garden").validate()
    courtyard = SynthConfig()
    assert courtyard.scene_fingerprint("mapfree", 0) != dataclasses.replace(
        courtyard, world="indoor").scene_fingerprint("mapfree", 0)


def test_courtyard_scenes_are_unchanged_by_the_indoor_family(tmp_path):
    """Fingerprints computed before the indoor family existed (commit 20e7516), and what the courtyard
    data holds: the data sets, their completion markers and every number measured on them stay valid.
    The files are compared by their numbers with tolerances, not by bytes: numpy's transcendental
    functions and the JPEG coder take other SIMD paths on other CPU types (this generator's bytes were
    identical to 20e7516's on an AVX2-only EPYC and differ on an AVX-512 Xeon), which moves last bits and
    the odd pixel level, not what the data shows. The values were read on that Xeon (2026-12-20)."""
    cfg = SynthConfig()
    assert cfg.scene_fingerprint("mapfree", 0) == "39aaf7a07d22a979"
    assert cfg.scene_fingerprint("dsac", 3) == "1a2cdf31a588d49b"
    assert dataclasses.replace(cfg, relight_query=False).scene_fingerprint("mapfree", 0) == "016dc205d0cebd5d"
    root = generate_dataset(SynthConfig(scenes=2, frames_per_scan=4, width=64, height=80, objects=7), "mapfree",
                            tmp_path)
    files = sorted(p for p in root.rglob("*") if p.is_file())
    numbers = np.array([float(v) for p in files if p.suffix == ".txt"
                        for line in p.read_text().splitlines() for v in line.split()[1:]])
    assert numbers.size == 208  # poses (7) and intrinsics (6) of 16 frames
    assert numbers.sum() == pytest.approx(5901.475341278871, rel=1e-9)
    assert np.abs(numbers).sum() == pytest.approx(5951.354682555626, rel=1e-9)
    images = np.stack([cv2.imread(str(p), cv2.IMREAD_UNCHANGED) for p in files if p.suffix == ".jpg"]).astype(float)
    depth_mm = np.stack([cv2.imread(str(p), cv2.IMREAD_UNCHANGED) for p in files if p.suffix == ".png"]).astype(float)
    assert images.shape == (16, 80, 64, 3) and depth_mm.shape == (16, 80, 64)
    assert (images.mean(), images.std()) == (pytest.approx(105.164, abs=0.05), pytest.approx(50.601, abs=0.05))
    assert (depth_mm.mean(), depth_mm.std()) == (pytest.approx(5571.898, abs=0.5), pytest.approx(4204.495, abs=0.5))


def test_presets_pick_the_families():
    assert load_config("demo").synth.world == "indoor"
    bench, courtyard = load_config("synth-bench"), load_config("synth-bench-courtyard")
    assert bench.synth.world == "indoor"
    # The courtyard table's settings are synth-bench's in all but the world, in their own folders, and
    # the training budget of its rows (25 epochs; synth-bench's is longer since 2026-12-21).
    assert courtyard.synth == dataclasses.replace(bench.synth, world="courtyard")
    assert courtyard.run.dataset != bench.run.dataset and courtyard.run.name != bench.run.name
    assert (courtyard.mapping, courtyard.pretrain) == (bench.mapping, bench.pretrain)
    assert courtyard.regressor.optim.epochs == 25 < bench.regressor.optim.epochs
    budget = dataclasses.replace(courtyard.regressor.optim, epochs=bench.regressor.optim.epochs)
    assert dataclasses.replace(courtyard.regressor, optim=budget) == bench.regressor
