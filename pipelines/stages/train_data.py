"""Streaming the correspondence shards into training batches, one DDP rank at a time.

Each epoch every query frame is seen once, as one of its stored versions (the original, variant -1,
or one of the augmented variants) drawn at random. The plan of an epoch is a pure function of
``(seed, epoch, world_size)`` and the shard index, so every rank computes the same plan without talking
to the others, and a resumed run replays an epoch from any step exactly:

1. heads (scene, direction: a head's frames sit in its shard parts) are put in a random order, the
   frames of each head in a random order, and one version of each frame is drawn; this global list of (shard, row) is cut into ``world_size`` equal contiguous
   parts (the < world_size frames left over differ from epoch to epoch), so ranks read disjoint shards
   apart from the boundaries, and all ranks make the same number of steps (DDP needs that);
2. each rank shuffles its part within windows of ``shuffle_window`` samples: a window spans a few
   shards, so batches mix scenes while only the window's samples are held in memory.

Reading (:func:`iterate_batches`) goes by read windows of ``window`` samples: when the trainer starts on
window k, the shards of window k+1 are requested from a pool of ``fetch_threads`` threads (S3 latency,
not bandwidth, bounds one read, so reads run side by side), and a batch waits only for the shards it
holds. Memory: the decoded samples of two windows (at 60x80 ~62 KB each: ~250 MB for two windows of
2,048) plus a shard-sized buffer per fetch thread at work (~21 MB each: the whole object the cache
fetches, or a buffer holding only the fetched row groups).

A sample reads only its own version: shards hold a row group per sample (format version 2,
:mod:`pipelines.store.shards`), and a shard's planned rows are read as their row groups alone
through :meth:`Storage.open_input_file` (one range request each on S3, ``RANGE_THREADS`` at a time),
with its footer, which is kept for the next window. Shards of
format version 1 (row groups of whole frames) are still read, whole row groups at a time; other
versions are refused by name. With a node-local cache (:mod:`pipelines.store.shard_cache`,
``train.shard_cache_gb``) a shard is fetched whole once (checked against the manifest's sha256) and
later epochs read it from local disk; a shard that does not fit is read by version from storage.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipelines.stages.prefetch import prefetch
from pipelines.store.shard_cache import ShardCache
from pipelines.store.shards import ShardFormatError, check_shard_version, decode_batch

# Shards one rank reads at once: 8 x ~0.6 s per shard at S3 latency keeps ahead of a GPU (train.md).
FETCH_THREADS = 8
# Row-group range requests one rank has in flight (over all its shards): Arrow's own pre-buffering
# issued them one after another here (4.3 s for 60 at 50 ms, against 0.7 s with 16 threads).
RANGE_THREADS = 16
READ_WINDOW = 2048  # samples per read window (the trainer's shuffle window by default)
FOOTERS_KEPT = 16  # parsed shard footers kept per reader (~1 MB each at the paper's 1,020 rows)


class ShardUnreadable(RuntimeError):
    """A shard the manifest lists cannot be read (damaged after ``generate`` finished)."""


def shard_unreadable(uri: str, unit: str, exc: Exception) -> ShardUnreadable:
    """The error naming the object, its unit and the command that repairs it (not "rerun training")."""
    stage = unit.split("/", 1)[0] if "/" in unit else "generate"
    return ShardUnreadable(
        f"{uri}: cannot read this Parquet shard ({type(exc).__name__}: {exc}); it was written by unit {unit}. "
        f"Repair: `marepo run CONFIG` with stage {stage} included (e.g. --stages {stage},train) checks every "
        f"object of the {stage} manifest and redoes exactly the damaged units; `marepo verify RUN` lists them. "
        "Rerunning training alone repeats this error.")

@dataclass
class DatasetIndex:
    """Where every frame's stored versions sit: ``frames[g][f]`` is an ``(n_versions, 3)`` array of
    ``(shard position, row, variant)`` for frame ``f`` of group ``g`` (one group per scene and
    direction, i.e. per head)."""

    shard_keys: list[str]
    group_names: list[str]  # "<scene>.<direction>"
    frames: list[list[np.ndarray]]
    shard_units: list[str] = field(default_factory=list)  # unit key that wrote each shard (for errors)
    shard_sha256: list[str] = field(default_factory=list)  # as the manifest records them ("" = unknown)
    shard_bytes: list[int] = field(default_factory=list)

    @property
    def n_frames(self) -> int:
        return sum(len(g) for g in self.frames)

    def scenes(self) -> list[str]:
        return sorted({name.rsplit(".", 1)[0] for name in self.group_names})


def index_from_manifest(manifest: pa.Table, where: str = "manifest") -> DatasetIndex:
    """The index of a ``generate`` manifest (:mod:`pipelines.store.manifest`): shards hold whole frames, a
    frame's rows consecutive from ``frame_row_start`` in variant order -1, 0, ..., N-1. No shard is
    opened, so start-up does not grow with the number of shards."""
    missing = [c for c in ("scene", "direction", "key", "rows", "frame_row_start", "variants_per_frame")
               if c not in manifest.column_names]
    if missing:
        raise ValueError(f"{where}: not a generate manifest (missing columns {missing})")
    keys: list[str] = []
    units: list[str] = []
    hashes: list[str] = []
    sizes: list[int] = []
    groups: dict[str, list[np.ndarray]] = {}
    for row in manifest.to_pylist():
        pos = len(keys)
        keys.append(row["key"])
        units.append(row.get("unit") or f"generate/{row['scene']}.{row['direction']}")
        hashes.append(row.get("sha256") or "")
        sizes.append(int(row.get("bytes") or 0))
        n_versions = int(row["variants_per_frame"])
        starts = row["frame_row_start"] or []
        if n_versions < 1 or len(starts) * n_versions != row["rows"]:
            raise ValueError(f"{where}: shard {row['key']}: {len(starts)} frames x {n_versions} versions "
                             f"do not make its {row['rows']} rows")
        versions = np.arange(n_versions)
        group = groups.setdefault(f"{row['scene']}.{row['direction']}", [])
        for start in starts:
            group.append(np.stack([np.full(n_versions, pos), start + versions, versions - 1], axis=1))
    return DatasetIndex(shard_keys=keys, group_names=list(groups), frames=list(groups.values()), shard_units=units,
                        shard_sha256=hashes, shard_bytes=sizes)


def subset(index: DatasetIndex, scenes: set[str], keep: bool) -> DatasetIndex:
    """The groups whose scene is (``keep=True``) or is not (``keep=False``) in ``scenes``."""
    chosen = [g for g, name in enumerate(index.group_names) if (name.rsplit(".", 1)[0] in scenes) == keep]
    return DatasetIndex(index.shard_keys, [index.group_names[g] for g in chosen], [index.frames[g] for g in chosen],
                        index.shard_units, index.shard_sha256, index.shard_bytes)


def epoch_plan(index: DatasetIndex, seed: int, epoch: int, world_size: int, rank: int,
               shuffle_window: int) -> list[tuple[int, int]]:
    """This rank's ``(shard position, row)`` list for ``epoch``, in the order it is consumed."""
    if not 0 <= rank < world_size:
        raise ValueError(f"rank {rank} outside world of size {world_size}")
    rng = np.random.default_rng([seed, epoch])
    picks: list[tuple[int, int]] = []
    for g in rng.permutation(len(index.frames)):
        group = index.frames[g]
        for f in rng.permutation(len(group)):
            candidates = group[f]
            s, row, _ = candidates[rng.integers(len(candidates))]
            picks.append((int(s), int(row)))
    per_rank = len(picks) // world_size
    part = picks[rank * per_rank:(rank + 1) * per_rank]
    local = np.random.default_rng([seed, epoch, 1 + rank])
    out: list[tuple[int, int]] = []
    for start in range(0, len(part), shuffle_window):
        window = part[start:start + shuffle_window]
        out.extend(window[i] for i in local.permutation(len(window)))
    return out


def originals_plan(index: DatasetIndex, world_size: int, rank: int) -> list[tuple[int, int]]:
    """Every frame's un-augmented original (variant -1) once, in storage order, split over ranks by
    position (validation)."""
    picks = []
    for name, group in zip(index.group_names, index.frames):
        for versions in group:
            original = versions[versions[:, 2] == -1]
            if not len(original):
                raise ValueError(f"{name}: a frame has no original (variant -1) row to validate on")
            picks.append((int(original[0, 0]), int(original[0, 1])))
    return picks[rank::world_size]


def steps_per_epoch(index: DatasetIndex, world_size: int, batch_size: int) -> int:
    """Optimizer steps per epoch (the last, partial batch of a rank counts as a step)."""
    per_rank = index.n_frames // world_size
    return -(-per_rank // batch_size)


def _row_groups(meta: pq.FileMetaData, rows: np.ndarray) -> tuple[list[int], np.ndarray]:
    """The row groups holding ``rows`` (sorted, unique) and the rows' positions in their concatenation."""
    offsets = np.cumsum([0] + [meta.row_group(i).num_rows for i in range(meta.num_row_groups)])
    if rows[-1] >= offsets[-1]:
        raise ValueError(f"has {offsets[-1]} rows, the manifest lists row {rows[-1]}")
    groups = np.searchsorted(offsets, rows, side="right") - 1
    chosen = np.unique(groups)
    starts = np.cumsum([0] + [offsets[g + 1] - offsets[g] for g in chosen[:-1]])  # of each chosen group
    return [int(g) for g in chosen], starts[np.searchsorted(chosen, groups)] + rows - offsets[groups]


def _span(meta: pq.FileMetaData, g: int) -> tuple[int, int]:
    """``(offset, length)`` of row group ``g`` in the file (its column chunks are contiguous)."""
    rg = meta.row_group(g)
    chunks = [rg.column(c) for c in range(rg.num_columns)]
    starts = [c.dictionary_page_offset if c.has_dictionary_page else c.data_page_offset for c in chunks]
    start = min(starts)
    return start, max(st + c.total_compressed_size for st, c in zip(starts, chunks)) - start


class _Shards:
    """Reads the planned rows of one shard at a time, from the node cache or from storage. The footers
    of the last :data:`FOOTERS_KEPT` shards are kept: a shard at a window boundary is read by both
    windows, and its footer (~0.85 KB per stored sample) is as large as the samples a window uses."""

    def __init__(self, storage, index: DatasetIndex, cache: ShardCache | None, ranges: ThreadPoolExecutor):
        self.storage, self.index, self.cache, self.ranges = storage, index, cache, ranges
        self._footers: OrderedDict[int, pq.FileMetaData] = OrderedDict()
        self._lock = threading.Lock()

    def _footer(self, s: int) -> pq.FileMetaData | None:
        with self._lock:
            return self._footers.get(s)

    def _keep_footer(self, s: int, meta: pq.FileMetaData) -> None:
        with self._lock:
            self._footers[s] = meta
            self._footers.move_to_end(s)
            while len(self._footers) > FOOTERS_KEPT:
                self._footers.popitem(last=False)

    def read(self, s: int, rows: np.ndarray) -> dict[int, dict]:
        """Row -> decoded sample of the (sorted, unique) ``rows`` of shard ``s``."""
        key = self.index.shard_keys[s]
        uri = self.storage.uri_of(key)
        try:
            with self._open(s) as (f, local):
                meta = self._footer(s) or pq.read_metadata(f)
                check_shard_version(meta.metadata, uri)
                self._keep_footer(s, meta)
                groups, positions = _row_groups(meta, rows)
                if not local:  # only the row groups' bytes, fetched side by side (latency-bound)
                    f = self._fetch(f, [_span(meta, g) for g in groups])
                table = pq.ParquetFile(f, metadata=meta).read_row_groups(groups).take(pa.array(positions))
        except ShardFormatError:
            raise
        except (pa.ArrowException, OSError, ValueError) as exc:
            unit = self.index.shard_units[s] if self.index.shard_units else "generate/<unknown>"
            raise shard_unreadable(uri, unit, exc) from exc
        batch = decode_batch(table)
        return {int(r): {k: v[i] for k, v in batch.items()} for i, r in enumerate(rows)}

    def _fetch(self, f, spans: list[tuple[int, int]]) -> pa.BufferReader:
        """A file of ``f``'s size holding only the ``(offset, length)`` spans of ``f`` (zeros elsewhere:
        Arrow reads ahead past a column chunk but decodes only the chunk), read by the range threads
        (``read_at`` is thread-safe; one range request each on S3)."""
        buffer = bytearray(f.size())
        for (start, length), blob in zip(spans, self.ranges.map(lambda span: f.read_at(span[1], span[0]), spans)):
            if len(blob) != length:
                raise OSError(f"read {len(blob)} of the {length} bytes of a row group at byte {start}")
            buffer[start:start + length] = blob
        return pa.BufferReader(pa.py_buffer(buffer))

    @contextmanager
    def _open(self, s: int):
        """(file, whether it is in memory): the cached shard, else the object on storage."""
        data = self._cached(s)
        if data is not None:
            yield pa.BufferReader(data), True
            return
        with self.storage.open_input_file(self.index.shard_keys[s]) as f:
            yield f, False

    def _cached(self, s: int) -> bytes | None:
        """The whole shard from the cache, fetched into it first if it fits; None: read from storage."""
        sha = self.index.shard_sha256[s] if self.index.shard_sha256 else ""
        if self.cache is None or not sha:
            return None
        data = self.cache.get(sha)
        if data is not None:
            return data
        size = self.index.shard_bytes[s]
        if not self.cache.reserve(sha, size):
            return None
        try:
            key = self.index.shard_keys[s]
            data = self.storage.read_bytes(key)
            self.cache.put(sha, data, self.storage.uri_of(key))
        finally:
            self.cache.release(size)
        return data


class _Window:
    """The planned samples of one read window, their shards requested from a thread pool."""

    def __init__(self, pool: ThreadPoolExecutor, shards: _Shards, plan: list[tuple[int, int]]):
        by_shard: dict[int, list[int]] = {}
        for s, row in plan:
            by_shard.setdefault(s, []).append(row)
        # Shards in the order the window first uses them: the pool serves them in that order.
        self.loads: dict[int, Future] = {s: pool.submit(shards.read, s, np.unique(rows)) for s, rows in by_shard.items()}

    def sample(self, s: int, row: int) -> dict:
        return self.loads[s].result()[row]


SAMPLE_KEYS = ("sc_b3hw", "mask_b1hw", "K_b33", "pose_c2w_b44", "mean_b3")


def _collate(samples: list[dict]) -> dict:
    out = {k: np.stack([s[k] for s in samples]) for k in SAMPLE_KEYS}
    for k in ("scene", "direction", "frame", "variant"):
        out[k] = np.array([s[k] for s in samples])
    return out


def iterate_batches(storage, index: DatasetIndex, plan: list[tuple[int, int]], batch_size: int,
                    start_step: int = 0, prefetch_batches: int = 4, window: int = READ_WINDOW,
                    fetch_threads: int = FETCH_THREADS, cache: ShardCache | None = None) -> Iterator[dict]:
    """Batches (numpy dicts as from :func:`decode_batch`) of ``plan`` from step ``start_step`` on.

    Read windows of ``window`` samples (rounded up to whole batches): the next window's shards are
    read by ``fetch_threads`` threads while this one is consumed; a background thread collates up to
    ``prefetch_batches`` batches ahead. The skipped steps of a resumed epoch are never read.
    """
    todo = plan[start_step * batch_size:]
    span = -(-max(1, window) // batch_size) * batch_size

    def read() -> Iterator[dict]:
        chunks = [todo[i:i + span] for i in range(0, len(todo), span)]
        ranges = ThreadPoolExecutor(RANGE_THREADS, thread_name_prefix="shard-range")
        shards = _Shards(storage, index, cache, ranges)
        pool = ThreadPoolExecutor(max(1, fetch_threads), thread_name_prefix="shard-fetch")
        try:
            upcoming = _Window(pool, shards, chunks[0]) if chunks else None
            for k, chunk in enumerate(chunks):
                current = upcoming
                # Requested now, read while this window trains.
                upcoming = _Window(pool, shards, chunks[k + 1]) if k + 1 < len(chunks) else None
                for start in range(0, len(chunk), batch_size):
                    yield _collate([current.sample(s, row) for s, row in chunk[start:start + batch_size]])
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
            ranges.shutdown(wait=True, cancel_futures=True)

    yield from prefetch(read(), max(1, prefetch_batches), "shard-reader")
