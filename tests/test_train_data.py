"""The training data stream: each frame once per epoch as a random version, disjoint equal rank parts,
bounded shuffling, exact resume from a step; read from a local folder and from the real S3 server."""

from collections import Counter

import numpy as np
import pyarrow as pa
import pytest

from pipelines.stages import train_data
from pipelines.store.storage import Storage
from tests.train_helpers import write_dataset

SCENES = ["s00000", "s00001", "s00002"]
N_FRAMES, N_VARIANTS = 10, 3


@pytest.fixture(scope="module")
def local_dataset(tmp_path_factory):
    storage = Storage.from_uri(tmp_path_factory.mktemp("shards"))
    # 10 frames of 4 versions per head, in parts of 3 frames (the last part holds 1).
    table = write_dataset(storage, SCENES, N_FRAMES, N_VARIANTS, seed=3, frames_per_part=3)
    return storage, train_data.index_from_manifest(table)


def _frame_ids(index, plan):
    out = []
    for s, row in plan:
        for name, group in zip(index.group_names, index.frames):
            for f, versions in enumerate(group):
                if ((versions[:, 0] == s) & (versions[:, 1] == row)).any():
                    out.append((name, f))
    return out


def test_index_from_manifest_matches_the_shards(local_dataset):
    storage, index = local_dataset
    assert index.group_names == [f"{s}.orig" for s in SCENES]
    assert index.n_frames == len(SCENES) * N_FRAMES
    assert len(index.shard_keys) == len(SCENES) * 4
    for name, group in zip(index.group_names, index.frames):
        for f, versions in enumerate(group):
            assert list(versions[:, 2]) == [-1, 0, 1, 2]
            for s, row, variant in versions:
                stored = storage.read_parquet(index.shard_keys[s]).slice(row, 1).to_pydict()
                assert (stored["scene"][0], stored["frame"][0], stored["variant"][0]) == \
                    (name.split(".")[0], f"frame_{f:05d}", variant)


def test_epoch_plans_cover_every_frame_once_on_disjoint_equal_ranks(local_dataset):
    storage, index = local_dataset
    world = 2
    plans = [train_data.epoch_plan(index, seed=7, epoch=0, world_size=world, rank=r, shuffle_window=8)
             for r in range(world)]
    assert len(plans[0]) == len(plans[1]) == index.n_frames // world
    frames = [fr for p in plans for fr in _frame_ids(index, p)]
    assert len(frames) == len(set(frames)) == index.n_frames  # 30 frames split evenly, each once
    assert not set(plans[0]) & set(plans[1])
    # Same inputs -> same plan on every rank and after a restart.
    assert plans[0] == train_data.epoch_plan(index, seed=7, epoch=0, world_size=world, rank=0, shuffle_window=8)


def test_versions_are_drawn_anew_each_epoch(local_dataset):
    storage, index = local_dataset
    variant_of = {(int(v[i, 0]), int(v[i, 1])): int(v[i, 2]) for g in index.frames for v in g for i in range(len(v))}
    counts = Counter()
    chosen = []
    for epoch in range(8):
        plan = train_data.epoch_plan(index, seed=1, epoch=epoch, world_size=1, rank=0, shuffle_window=16)
        counts.update(variant_of[p] for p in plan)
        chosen.append(sorted(plan))
    assert len({tuple(c) for c in chosen}) == 8
    # 8 epochs x 30 frames over 4 equiprobable versions: each about 60 times; far from 0 or 240.
    assert set(counts) == {-1, 0, 1, 2} and min(counts.values()) > 30


def test_shuffle_window_bounds_how_far_samples_move(local_dataset):
    storage, index = local_dataset
    window = 5
    plan = train_data.epoch_plan(index, seed=2, epoch=3, world_size=1, rank=0, shuffle_window=window)
    unshuffled = train_data.epoch_plan(index, seed=2, epoch=3, world_size=1, rank=0, shuffle_window=1)
    for start in range(0, len(plan), window):
        assert sorted(plan[start:start + window]) == sorted(unshuffled[start:start + window])
    assert plan != unshuffled


def _read_all(storage, index, plan, batch, start_step=0):
    return list(train_data.iterate_batches(storage, index, plan, batch, start_step=start_step, prefetch_batches=2))


def test_batches_follow_the_plan_and_resume_exactly(local_dataset):
    storage, index = local_dataset
    plan = train_data.epoch_plan(index, seed=5, epoch=1, world_size=1, rank=0, shuffle_window=12)
    batches = _read_all(storage, index, plan, batch=4)
    assert len(batches) == train_data.steps_per_epoch(index, 1, 4) == 8  # 30 samples: 7 full + 1 partial
    assert batches[0]["sc_b3hw"].shape == (4, 3, 6, 8) and batches[-1]["sc_b3hw"].shape[0] == 2
    got = [(sc, fr, int(v)) for b in batches for sc, fr, v in zip(b["scene"], b["frame"], b["variant"])]
    expected = []
    for s, row in plan:
        table = storage.read_parquet(index.shard_keys[s]).slice(row, 1).to_pydict()
        expected.append((table["scene"][0], table["frame"][0], table["variant"][0]))
    assert got == expected
    resumed = _read_all(storage, index, plan, batch=4, start_step=5)
    assert len(resumed) == 3
    for a, b in zip(resumed, batches[5:]):
        np.testing.assert_array_equal(a["sc_b3hw"], b["sc_b3hw"])
        np.testing.assert_array_equal(a["pose_c2w_b44"], b["pose_c2w_b44"])


def test_originals_plan_validates_each_frame_once_without_augmentation(local_dataset):
    storage, index = local_dataset
    held_out = train_data.subset(index, {"s00001"}, keep=True)
    assert held_out.group_names == ["s00001.orig"]
    assert train_data.subset(index, {"s00001"}, keep=False).group_names == ["s00000.orig", "s00002.orig"]
    parts = [train_data.originals_plan(held_out, 2, r) for r in range(2)]
    batches = [b for p in parts for b in _read_all(storage, held_out, p, batch=3)]
    frames = [f for b in batches for f in b["frame"]]
    assert sorted(frames) == [f"frame_{i:05d}" for i in range(N_FRAMES)]
    assert all((b["variant"] == -1).all() for b in batches)


def test_stream_from_s3(s3_uri):
    storage = Storage.from_uri(s3_uri).child("train-data")
    index = train_data.index_from_manifest(write_dataset(storage, SCENES[:2], 6, 2, seed=4, frames_per_part=4))
    plan = train_data.epoch_plan(index, seed=0, epoch=0, world_size=1, rank=0, shuffle_window=4)
    batches = _read_all(storage, index, plan, batch=5)
    assert sum(len(b["frame"]) for b in batches) == 12
    assert np.isfinite(np.concatenate([b["sc_b3hw"] for b in batches])).all()


def test_inconsistent_manifest_is_named(local_dataset):
    storage, _ = local_dataset
    table = storage.read_parquet("generate/manifest.parquet")
    broken = table.set_column(table.column_names.index("variants_per_frame"), "variants_per_frame",
                              pa.array([3] * table.num_rows, pa.int16()))
    with pytest.raises(ValueError, match=r"shard shards/s00000/orig/part-00000.parquet: 3 frames x 3 versions"):
        train_data.index_from_manifest(broken)
    with pytest.raises(ValueError, match=r"not a generate manifest \(missing columns \['frame_row_start'"):
        train_data.index_from_manifest(table.drop_columns(["frame_row_start"]))
