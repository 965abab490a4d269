"""How the training loader reads shards: the next window in parallel while this one trains, only the
version a sample uses, later epochs from the node-local cache (a corrupt entry fetched again), old
shard layouts read and unknown ones refused by name. A recording storage wrapper observes the reads
(which keys, how many at once, which bytes); nothing here depends on timing."""

from __future__ import annotations

import io
import threading
import time

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from marepo.regressor.synthetic import random_correspondences
from pipelines.stages import train_data
from pipelines.stages.train import TrainConfig
from pipelines.store import shards
from pipelines.store.shard_cache import CacheChecksumError, ShardCache
from pipelines.store.storage import Storage
from tests.train_helpers import write_dataset, write_tables

DEADLINE_S = 60.0


class _CountingFile:
    """A file object that records the byte ranges read from it."""

    def __init__(self, data: bytes, ranges: list):
        self._buf, self._ranges = io.BytesIO(data), ranges
        self.size = len(data)

    def read(self, n=-1):
        start = self._buf.tell()
        out = self._buf.read(n)
        self._ranges.append((start, len(out)))
        return out

    def seek(self, pos, whence=0):
        return self._buf.seek(pos, whence)

    def tell(self):
        return self._buf.tell()

    def seekable(self):
        return True

    def readable(self):
        return True

    def close(self):
        pass

    @property
    def closed(self):
        return False


class RecordingStorage:
    """A storage whose reads are recorded: every open/read of a key (in order), the most reads in
    flight at once, the byte ranges read per key; ``meet`` makes the first that many reads wait for
    each other (a serial reader then fails with ``BrokenBarrierError`` instead of passing)."""

    def __init__(self, inner: Storage, meet: int = 0):
        self.inner = inner
        self.opened: list[str] = []
        self.ranges: dict[str, list] = {}
        self.in_flight = self.max_in_flight = 0
        self._lock = threading.Lock()
        self._barrier = threading.Barrier(meet, timeout=DEADLINE_S) if meet > 1 else None
        self._met = 0

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def _start(self, key: str) -> None:
        with self._lock:
            self.opened.append(key)
            self.in_flight += 1
            self.max_in_flight = max(self.max_in_flight, self.in_flight)
            wait = self._barrier is not None and self._met < self._barrier.parties
            self._met += 1
        if wait:
            self._barrier.wait()

    def _end(self) -> None:
        with self._lock:
            self.in_flight -= 1

    def open_input_file(self, key: str):
        self._start(key)
        data = self.inner.read_bytes(key)
        ranges = self.ranges.setdefault(key, [])
        storage = self

        class _File(pa.PythonFile):
            def close(self):
                storage._end()
                super().close()

        return _File(_CountingFile(data, ranges), mode="r")

    def read_bytes(self, key: str) -> bytes:
        self._start(key)
        try:
            data = self.inner.read_bytes(key)
            self.ranges.setdefault(key, []).append((0, len(data)))
            return data
        finally:
            self._end()


def _poll(condition, what: str) -> None:
    deadline = time.monotonic() + DEADLINE_S
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"not within {DEADLINE_S} s: {what}")
        time.sleep(0.01)


@pytest.fixture
def dataset(tmp_path):
    storage = Storage.from_uri(tmp_path / "data")
    # 4 heads x 16 frames in parts of 4 frames: a window of 32 samples is exactly two heads (8 shards).
    table = write_dataset(storage, [f"s{k:05d}" for k in range(4)], 16, 1, seed=5, frames_per_part=4)
    return storage, train_data.index_from_manifest(table)


def _samples(batches) -> list[tuple]:
    return [(str(sc), str(fr), int(v)) for b in batches for sc, fr, v in zip(b["scene"], b["frame"], b["variant"])]


def test_the_next_window_is_read_in_parallel_while_this_one_trains(dataset):
    storage, index = dataset
    plan = train_data.epoch_plan(index, seed=1, epoch=0, world_size=1, rank=0, shuffle_window=32)
    first = {index.shard_keys[s] for s, _ in plan[:32]}
    second = {index.shard_keys[s] for s, _ in plan[32:]} - first
    assert len(first) == 8 and len(second) == 8
    recording = RecordingStorage(storage, meet=2)  # the first two reads must be in flight together
    batches = train_data.iterate_batches(recording, index, plan, 4, prefetch_batches=1, window=32)
    try:
        got = [next(batches)]  # one batch of the first window's eight consumed, the trainer busy
        _poll(lambda: second & set(recording.opened), "a read of the next window began")
        got.extend(batches)
    finally:
        batches.close()
    assert recording.max_in_flight >= 2
    assert len(_samples(got)) == 64


def test_a_sample_reads_only_its_own_version(tmp_path):
    """60x80 maps, 16 variants: the row groups read are exactly those of the planned samples."""
    storage = Storage.from_uri(tmp_path / "data")
    rng = np.random.default_rng(0)
    versions, frames = 17, 4
    tables = {}
    for scene in ("s00000", "s00001"):
        b = random_correspondences(rng, frames * versions, 60, 80, rot_deg=180.0)
        names = [f"frame_{f:05d}" for f in range(frames) for _ in range(versions)]
        tables[scene] = shards.encode_rows(scene, "orig", names, np.tile(np.arange(versions) - 1, frames),
                                           b["sc_b3hw"], b["mask_b1hw"], b["K_b33"], b["pose_c2w_b44"],
                                           np.zeros(3), "test")
    index = train_data.index_from_manifest(write_tables(storage, tables, versions))
    plan = train_data.epoch_plan(index, seed=0, epoch=0, world_size=1, rank=0, shuffle_window=8)
    recording = RecordingStorage(storage)
    assert len(_samples(train_data.iterate_batches(recording, index, plan, 4))) == 8
    for s, key in enumerate(index.shard_keys):
        data = storage.read_bytes(key)
        meta = pq.read_metadata(io.BytesIO(data))
        footer_start = len(data) - 8 - int.from_bytes(data[-8:-4], "little")
        used = {row for t, row in plan if t == s}
        group_bytes = [sum(meta.row_group(g).column(c).total_compressed_size for c in range(meta.num_columns))
                       for g in range(meta.num_row_groups)]
        # The footer is read with the file's tail (a reader's first, speculative read); the rest are samples.
        tail = [(start, n) for start, n in recording.ranges[key] if start + n == len(data)]
        assert len(tail) == 1 and tail[0][0] <= footer_start
        read = sum(n for start, n in recording.ranges[key] if start + n < len(data) and start < footer_start)
        assert read == sum(group_bytes[row] for row in used)  # nothing of the other 16 versions
        assert read <= 1.2 * len(used) * (footer_start / meta.num_rows)


def test_epoch_two_reads_only_the_cache(dataset, tmp_path):
    storage, index = dataset
    cache = ShardCache(tmp_path / "cache", 10**9, keep=index.shard_sha256)
    recording = RecordingStorage(storage)
    epochs = []
    for epoch in (0, 1):
        plan = train_data.epoch_plan(index, seed=3, epoch=epoch, world_size=1, rank=0, shuffle_window=32)
        epochs.append(_samples(train_data.iterate_batches(recording, index, plan, 4, window=32, cache=cache)))
        if epoch == 0:
            assert sorted(set(recording.opened)) == sorted(index.shard_keys)  # each shard fetched once, whole
            assert len(recording.opened) == len(index.shard_keys)
            recording.opened.clear()
    assert recording.opened == []  # epoch 2 from local disk only
    assert cache.stats.fetched == len(index.shard_keys) and cache.stats.hits >= len(index.shard_keys)
    uncached = [_samples(train_data.iterate_batches(storage, index, train_data.epoch_plan(
        index, seed=3, epoch=e, world_size=1, rank=0, shuffle_window=32), 4, window=32)) for e in (0, 1)]
    assert epochs == uncached
    # The same arrays from the cache (whole files) as from storage (only the planned row groups).
    plan = train_data.epoch_plan(index, seed=3, epoch=1, world_size=1, rank=0, shuffle_window=32)
    for a, b in zip(train_data.iterate_batches(storage, index, plan, 4, window=32, cache=cache),
                    train_data.iterate_batches(storage, index, plan, 4, window=32)):
        for k in train_data.SAMPLE_KEYS:
            np.testing.assert_array_equal(a[k], b[k])


def test_a_corrupt_cache_entry_is_fetched_again(dataset, tmp_path):
    storage, index = dataset
    cache = ShardCache(tmp_path / "cache", 10**9, keep=index.shard_sha256)
    plan = train_data.epoch_plan(index, seed=3, epoch=0, world_size=1, rank=0, shuffle_window=32)
    expected = _samples(train_data.iterate_batches(storage, index, plan, 4, window=32, cache=cache))
    victim = cache.path(index.shard_sha256[5])
    data = bytearray(victim.read_bytes())
    data[len(data) // 2] ^= 0xFF
    victim.write_bytes(bytes(data))
    recording = RecordingStorage(storage)
    assert _samples(train_data.iterate_batches(recording, index, plan, 4, window=32, cache=cache)) == expected
    assert recording.opened == [index.shard_keys[5]]
    assert cache.stats.refetched == 1 and cache.get(index.shard_sha256[5]) is not None  # the entry is whole again


def test_a_damaged_object_on_storage_is_named_not_cached(dataset, tmp_path):
    storage, index = dataset
    cache = ShardCache(tmp_path / "cache", 10**9, keep=index.shard_sha256)
    key = index.shard_keys[2]
    storage.write_bytes(key, storage.read_bytes(key) + b"x")
    plan = train_data.epoch_plan(index, seed=3, epoch=0, world_size=1, rank=0, shuffle_window=32)
    with pytest.raises(CacheChecksumError, match=rf"{key}: sha256 .* differs from the manifest's"):
        list(train_data.iterate_batches(storage, index, plan, 4, window=32, cache=cache))
    assert not cache.path(index.shard_sha256[2]).exists()


def test_the_cache_stays_within_its_capacity(dataset, tmp_path):
    storage, index = dataset
    root = tmp_path / "cache"
    root.mkdir()
    stale = root / f"{'0' * 64}.parquet"  # an entry of another dataset
    stale.write_bytes(b"x" * max(index.shard_bytes))
    capacity = sum(index.shard_bytes[:5]) + 1  # room for 5 of the 16 shards
    cache = ShardCache(root, capacity, keep=index.shard_sha256)
    recording = RecordingStorage(storage)
    for epoch in (0, 1):
        plan = train_data.epoch_plan(index, seed=3, epoch=epoch, world_size=1, rank=0, shuffle_window=32)
        assert len(_samples(train_data.iterate_batches(recording, index, plan, 4, window=32, cache=cache))) == 64
        assert cache.used_bytes() <= capacity
    assert not stale.exists()  # evicted for the current dataset
    cached = {p.name[:-len(".parquet")] for p in root.glob("*.parquet")}
    assert len(cached) == 5 and cached <= set(index.shard_sha256)
    assert cache.stats.hits == 5  # the same five shards served from disk in the second epoch


def _v1_bytes(table: pa.Table, version: str = "1") -> bytes:
    """A shard as version 1 wrote it: row groups of whole frames (here the whole table)."""
    sink = io.BytesIO()
    pq.write_table(table.replace_schema_metadata({shards.VERSION_KEY: version.encode()}), sink,
                   **shards.PARQUET_WRITE_OPTIONS)
    return sink.getvalue()


def test_an_old_layout_is_read_and_an_unknown_one_refused_by_name(tmp_path):
    from tests.train_helpers import scene_rows
    tables = {"s00000": scene_rows("s00000", 6, 2, seed=1)}
    new_storage, old_storage, bad_storage = (Storage.from_uri(tmp_path / name) for name in ("v2", "v1", "v3"))
    new = train_data.index_from_manifest(write_tables(new_storage, tables, 3, frames_per_part=3))
    old = train_data.index_from_manifest(write_tables(old_storage, tables, 3, frames_per_part=3, to_bytes=_v1_bytes))
    assert pq.read_metadata(io.BytesIO(old_storage.read_bytes(old.shard_keys[0]))).num_row_groups == 1
    plan = train_data.epoch_plan(new, seed=0, epoch=0, world_size=1, rank=0, shuffle_window=8)
    assert _samples(train_data.iterate_batches(old_storage, old, plan, 3)) == \
        _samples(train_data.iterate_batches(new_storage, new, plan, 3))
    bad = train_data.index_from_manifest(write_tables(bad_storage, tables, 3, frames_per_part=3,
                                                      to_bytes=lambda t: _v1_bytes(t, "3")))
    with pytest.raises(shards.ShardFormatError, match=r"part-0000[01]\.parquet: shard format version 3 .* reads versions \[1, 2\]"):
        list(train_data.iterate_batches(bad_storage, bad, plan, 3))


def test_shard_cache_gb_is_checked():
    TrainConfig(shard_cache_gb=2.5).validate()
    with pytest.raises(ValueError, match="shard_cache_gb: expected >= 0"):
        TrainConfig(shard_cache_gb=-1).validate()


@pytest.mark.slow  # two epochs of a small regressor: ~25 s on the loaded 2-core machine
def test_train_worker_reads_later_epochs_from_the_cache(dataset, tmp_path):
    """The training loop with ``train.shard_cache_gb``: epoch 1 fetches each shard once, epoch 2 reads none."""
    from marepo.regressor import RegressorConfig
    from marepo.regressor.optim import RegressorOptimConfig
    from pipelines.stages.train import WorkerEnv, train_worker
    storage, index = dataset
    regressor = RegressorConfig(d_model=32, nhead=4, nlayers=3, groups=3,
                                optim=RegressorOptimConfig(epochs=2, batch_size=32))
    cfg = TrainConfig(shard_cache_gb=1.0, shard_cache_dir=str(tmp_path / "cache"), shuffle_window=32,
                      log_every_steps=100)
    recording = RecordingStorage(storage)
    epochs_seen = []

    def after_step(step: int) -> None:
        if step == 1:  # the last step of epoch 1 (64 samples / 32)
            epochs_seen.append(list(recording.opened))
    train_worker(regressor, cfg, recording, index, WorkerEnv(after_step=after_step))
    assert sorted(epochs_seen[0]) == sorted(index.shard_keys)  # epoch 1: each shard fetched once
    assert recording.opened == epochs_seen[0]  # epoch 2: nothing more from storage
