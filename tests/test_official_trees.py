"""The real-data path on synthetic scenes written in the official trees: the Map-free extraction
(train/val/test, portrait 540 x 720, zero-pose test queries, estimated-depth files) and 7-Scenes names
with a single-focal calibration drive ``datasets validate``, ``run --stages map,generate`` (Map-free
training scenes plus a 7-Scenes evaluation dataset) and ``localize --mapfree-submission``."""

from __future__ import annotations

import zipfile

import numpy as np
import pytest
import torch
import yaml

from marepo.ace.encoder import Encoder
from marepo.checkpoints import save_ace_encoder
from marepo.datasets import read_scene
from marepo.datasets.synth import SynthConfig
from marepo.datasets.synth.official import write_7scenes, write_mapfree_extraction
from orchestration.cli import main
from pipelines.store.manifest import read_manifest
from pipelines.store.shards import decode_batch
from pipelines.store.storage import Storage

pytestmark = pytest.mark.slow

MAPFREE = SynthConfig(scenes=1, frames_per_scan=3, objects=4)  # 540 x 720 portrait, as released
SEVEN = SynthConfig(scenes=1, frames_per_scan=3, width=64, height=48, objects=4, relight_query=False)


@pytest.fixture(scope="module")
def trees(tmp_path_factory):
    root = tmp_path_factory.mktemp("official")
    mapfree = write_mapfree_extraction(MAPFREE, root / "mapfree", {"train": [0, 1], "val": [2], "test": [3]})
    seven = write_7scenes(SEVEN, root / "ace_datasets", 0)
    torch.manual_seed(0)
    with open(root / "encoder.pt", "wb") as f:
        save_ace_encoder(Encoder(), f)
    return {"root": root, "mapfree": mapfree, "seven": seven.parent}


def test_the_official_trees_validate_and_read(trees, capsys):
    mapfree = trees["mapfree"]
    for folder in (mapfree / "train", mapfree / "val", mapfree / "test", trees["seven"]):
        assert main(["datasets", "validate", str(folder)]) == 0, capsys.readouterr()
    capsys.readouterr()
    # The extraction root: what was checked, per split, and the test split's note (queries left out).
    assert main(["datasets", "validate", str(mapfree)]) == 0
    said = capsys.readouterr().err.splitlines()
    checked = {line.split(":")[0]: line for line in said if "scene(s) checked" in line}
    assert sorted(checked) == ["test", "train", "val"] and " 0 seq1" in checked["test"]
    assert any(line.startswith("  note: ") and "s00003" in line and "all-zero poses" in line for line in said)
    assert said[-1] == f"{mapfree}: OK"
    test = read_scene(mapfree / "test" / "s00003", "mapfree")
    assert [len(s.frames) for s in test.scans] == [1, 0] and "3 seq1 frames have all-zero poses" in test.notes[0]
    val = read_scene(mapfree / "val" / "s00002", "mapfree")
    assert [len(s.frames) for s in val.scans] == [1, 3]
    assert np.allclose(val.scans[0].frames[0].pose_c2w_44, np.eye(4))  # the reference frame
    assert (val.scans[0].frames[0].width, val.scans[0].frames[0].height) == (540, 720)
    chess = read_scene(trees["seven"] / "7scenes_chess", "dsac")
    assert chess.scans[0].frames[0].frame_id == "seq-01-frame-000000"


def test_map_and_generate_on_the_extraction_and_localize_a_test_scene(trees, ray_cluster, tmp_path):
    root, mapfree = trees["root"], trees["mapfree"]
    preset = tmp_path / "official.yaml"
    preset.write_text(yaml.safe_dump({
        "base": "demo",
        "run": {"name": "official", "storage": str(tmp_path / "runs"), "dataset": str(mapfree / "train"),
                "layout": "mapfree", "eval_scenes": [],
                "eval_datasets": [{"name": "7scenes", "path": str(trees["seven"]), "layout": "dsac",
                                   "scenes": ["7scenes_chess"]}]},
        "preprocess": {"short_side": 48, "orientation": "landscape_ccw"},  # 540 x 720 turned, 64 x 48: the crop
        "encoder": {"path": str(root / "encoder.pt")},
        "head": {"width": 32, "num_blocks": 0},
        "mapping": {"buffer_size": 4096, "samples_per_image": 256, "batch_size": 512, "epochs": 2},
        "ransac": {"hypotheses": 16, "max_tries": 200},
        "map": {"num_cpus": 1, "holdout_every": 0},
        "train": {"val_scenes": []},  # the demo's validation room is not in this tree
        "generate": {"variants": 1, "crop_height": 48, "crop_width": 64, "batch_size": 4, "num_cpus": 1},
    }))
    assert main(["run", str(preset), "--stages", "map,generate"]) == 0
    run = Storage.from_uri(str(tmp_path / "runs")).child("official")
    heads = sorted(k for k in run.list("heads/") if k.endswith(".pt"))
    assert heads == ["heads/7scenes_chess/orig.pt", "heads/s00000/flip.pt", "heads/s00000/orig.pt",
                     "heads/s00001/flip.pt", "heads/s00001/orig.pt"]
    manifest = read_manifest(run, "generate")
    assert sorted(set(manifest.column("scene").to_pylist())) == ["s00000", "s00001"]
    table = run.read_parquet(manifest.column("key").to_pylist()[0])
    rows = decode_batch(table)
    assert rows["sc_b3hw"].shape[2:] == (6, 8)  # landscape 48 x 64 maps from portrait frames

    out, archive = tmp_path / "loc", tmp_path / "submission.zip"
    scene = mapfree / "test" / "s00003"
    rc = main(["localize", "--method", "ace", "--images", str(scene / "seq1"),
               "--head", str(tmp_path / "runs" / "official" / "heads" / "s00000" / "orig.pt"),
               "--intrinsics", str(scene / "intrinsics.txt"), "--out", str(out), "--short-side", "48",
               "--mapfree-submission", str(archive)])
    assert rc == 0
    with zipfile.ZipFile(archive) as z:
        assert z.namelist() == ["pose_s00003.txt"]
        lines = z.read("pose_s00003.txt").decode().splitlines()
    ace_lines = [line.split() for line in (out / "poses.txt").read_text().splitlines()]
    assert [fields[0] for fields in ace_lines] == [f"frame_0000{i}.jpg" for i in range(3)]  # no depth files
    # A frame without an estimate (ACE's inlier count 0) has no submission line.
    assert [line.split()[0] for line in lines] == [f"seq1/{f[0]}" for f in ace_lines if f[-1] != "0"]
    assert all(len(line.split()) == 9 for line in lines)
