"""``benchmarks/study.py``, the data x capacity study: the grid's parsing, the world's rooms, the read-back
of a finished point, and (slow) a tiny grid end to end through the pipeline, then read back without
mapping or training again."""

import argparse
import json
import math
import sys
from pathlib import Path

import pytest

from pipelines.store.storage import Storage

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import study  # noqa: E402


def test_rooms_parse_sorted_and_refuse_bad_counts():
    assert study.parse_rooms("26,4,26") == (4, 26)
    for bad in ("", "4,x", "0,4"):
        with pytest.raises(argparse.ArgumentTypeError, match="--rooms"):
            study.parse_rooms(bad)


def test_capacities_pair_nhead_as_the_paper_and_refuse_bad_items():
    caps = study.parse_capacities("64x6,256x12,128x12x8")
    assert [(c.d_model, c.nlayers, c.nhead) for c in caps] == [(64, 6, 4), (256, 12, 8), (128, 12, 8)]
    assert caps[0].label == "d64x6" and study.point_name(26, caps[0], 13000) == "r26-d64x6-s13000"
    for bad, message in (("64", "expected DxL"), ("64x6x5", "does not divide"), ("ax6", "expected DxL")):
        with pytest.raises(argparse.ArgumentTypeError, match=message):
            study.parse_capacities(bad)


def test_the_world_keeps_synth_bench_held_out_rooms_at_every_size():
    held, val = ["s00028", "s00029", "s00030", "s00031"], ["s00026", "s00027"]
    n, rooms = study.world_rooms(held, val, 26)
    assert n == 32 and rooms == [f"s{i:05d}" for i in range(26)]  # synth-bench's 26 training rooms
    n, rooms = study.world_rooms(held, val, 120)
    assert n == 126 and rooms[:26] == [f"s{i:05d}" for i in range(26)] and rooms[26] == "s00032"
    assert len(rooms) == 120 and not set(rooms) & set(held + val)
    assert study.second_world_scenes(126, 2) == ["s00126", "s00127"]
    with pytest.raises(ValueError, match="run.eval_scenes: 'room1' is not a synthetic scene id"):
        study.world_rooms(["room1"], [], 4)


def test_a_later_invocation_keeps_the_run_folders_world(tmp_path):
    run_storage = Storage.from_uri(tmp_path)
    assert study.saved_world(run_storage, ["s00002"]) is None
    run_storage.write_bytes("config.yaml", b"# a note\nsynth: {scenes: 5}\n"
                                           b"run: {train_scenes: [s00000, s00001, s00002, s00004]}\n")
    assert study.saved_world(run_storage, ["s00002"]) == (5, ["s00000", "s00001", "s00004"],
                                                          ["s00000", "s00001", "s00002", "s00004"])
    # A run folder of `marepo run synth-bench` itself: run.train_scenes [] is every scene not held out.
    run_storage.write_bytes("config.yaml", b"synth: {scenes: 6}\nrun: {train_scenes: [], eval_scenes: [s00005]}\n")
    assert study.saved_world(run_storage, ["s00004"]) == (6, [f"s0000{i}" for i in range(4)], [])


def test_a_finished_point_is_read_back_and_refused_with_other_settings(tmp_path):
    folder = Storage.from_uri(tmp_path)
    folder.write_json("result.json", {"name": "r4-d64x6-s20", "overrides": ["a=1"]})
    assert study.read_back(folder, ["a=1"])["name"] == "r4-d64x6-s20"
    with pytest.raises(RuntimeError, match=r"result.json: made with \['a=1'\], this grid gives \['a=2'\]"):
        study.read_back(folder, ["a=2"])


def test_wall_clock_adds_up_over_sessions_and_counts_a_failed_one(tmp_path):
    folder = Storage.from_uri(tmp_path)
    assert study.timed(folder, "train_s", lambda: None) >= 0

    def interrupted():
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        study.timed(folder, "train_s", interrupted)
    first = folder.read_json("wall.json")["train_s"]
    assert study.timed(folder, "train_s", lambda: None) >= first


# The synth-bench preset at smoke size: 8-frame scans at 120x160, one mapping epoch, batch 4, no
# validation room (select last), 4 query frames; one held-out room (s00002), 1 and 2 training rooms.
TINY = ["synth.frames_per_scan=8", "synth.width=120", "synth.height=160", "preprocess.short_side=120",
        "mapping.buffer_size=4096", "mapping.batch_size=512", "mapping.epochs=1", "head.width=64",
        "mapping.head_formulation=flat", "ransac.hypotheses=16", "generate.variants=1", "generate.crop_height=120",
        "generate.crop_width=160", "regressor.optim.batch_size=4", "train.val_scenes=[]",
        "run.eval_scenes=[s00002]", "evaluate.max_frames=4", "train.health_check_interval_s=0.5",
        "train.system_metrics_interval_s=0"]


@pytest.mark.slow
def test_a_tiny_grid_runs_end_to_end_and_a_rerun_reads_it_back(tmp_path, monkeypatch):
    out = tmp_path / "study.json"
    # Two points on the data axis (each a Ray Train run: its start dominates the test); the capacity axis's
    # names and overrides are the fast tests above.
    argv = ["synth-bench", "--rooms", "1,2", "--capacities", "16x3", "--steps", "20", "--second-world-rooms",
            "1", "--nice", "0", "--storage", str(tmp_path / "runs"), "--out", str(out),
            *[a for s in [*TINY, f"run.dataset={tmp_path / 'world'}"] for a in ("--set", s)]]
    assert study.main(argv) == 0
    report = json.loads(out.read_text())
    names = [p["name"] for p in report["points"]]
    assert names == ["r1-d16x3-s20", "r2-d16x3-s20"]
    assert report["second_world"] == {"seed": 1, "scenes": ["s00003"]}
    for p in report["points"]:
        assert list(p["datasets"]) == ["world", "seed1"]
        numbers = [p["train_loss"][k] for k in ("loss", "t_m", "r_rad")] + [
            row[m][k] for row in p["datasets"].values() for m in ("marepo", "constant")
            for k in ("median_t_m", "median_r_deg")] + [p["train_s"], p["core_h"]]
        assert all(math.isfinite(x) for x in numbers), p
        assert p["steps"] == p["epochs"] * p["steps_per_epoch"] and p["samples"] == p["steps"] * 4
        assert f"--points {p['name']}" in p["command"]
    # The data axis trains on subsets of one run's shards: 2 rooms give twice the steps per epoch of 1.
    per_epoch = {p["rooms"]: p["steps_per_epoch"] for p in report["points"]}
    assert per_epoch[2] == 2 * per_epoch[1]
    table = out.with_suffix(".md").read_text()
    assert all(f"| {name} |" in table for name in names) and "budget 20 steps per point" in table
    assert out.with_suffix(".png").read_bytes()[:4] == b"\x89PNG"

    # A rerun reads every point back: neither the pipeline nor a training runs.
    def refused(*_args, **_kwargs):
        raise AssertionError("a finished study ran the pipeline or a training again")

    monkeypatch.setattr(study, "marepo_main", refused)
    monkeypatch.setattr(study, "run_train", refused)
    assert study.main(argv) == 0
    assert json.loads(out.read_text())["points"] == report["points"]
