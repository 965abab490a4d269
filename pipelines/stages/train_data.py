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

Reading is by Parquet row group through :meth:`Storage.open_input_file` (random access, works on S3),
selecting the planned rows before decoding them (:func:`pipelines.store.shards.decode_batch`), with the next
window read by a background thread while the trainer computes on the current one.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipelines.stages.prefetch import prefetch
from pipelines.store.shards import decode_batch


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
    groups: dict[str, list[np.ndarray]] = {}
    for row in manifest.to_pylist():
        pos = len(keys)
        keys.append(row["key"])
        units.append(row.get("unit") or f"generate/{row['scene']}.{row['direction']}")
        n_versions = int(row["variants_per_frame"])
        starts = row["frame_row_start"] or []
        if n_versions < 1 or len(starts) * n_versions != row["rows"]:
            raise ValueError(f"{where}: shard {row['key']}: {len(starts)} frames x {n_versions} versions "
                             f"do not make its {row['rows']} rows")
        versions = np.arange(n_versions)
        group = groups.setdefault(f"{row['scene']}.{row['direction']}", [])
        for start in starts:
            group.append(np.stack([np.full(n_versions, pos), start + versions, versions - 1], axis=1))
    return DatasetIndex(shard_keys=keys, group_names=list(groups), frames=list(groups.values()), shard_units=units)


def subset(index: DatasetIndex, scenes: set[str], keep: bool) -> DatasetIndex:
    """The groups whose scene is (``keep=True``) or is not (``keep=False``) in ``scenes``."""
    chosen = [g for g, name in enumerate(index.group_names) if (name.rsplit(".", 1)[0] in scenes) == keep]
    return DatasetIndex(index.shard_keys, [index.group_names[g] for g in chosen], [index.frames[g] for g in chosen],
                        index.shard_units)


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


class _ShardReader:
    """Holds the decoded planned rows of the shards a window touches; drops a shard after its last use."""

    def __init__(self, storage, index: DatasetIndex, plan: list[tuple[int, int]]):
        self.storage, self.index = storage, index
        self.last_use: dict[int, int] = {}  # shard -> position of its last sample in the plan
        by_shard: dict[int, list[int]] = {}
        for pos, (s, row) in enumerate(plan):
            self.last_use[s] = pos
            by_shard.setdefault(s, []).append(row)
        self.needed = {s: np.unique(rows) for s, rows in by_shard.items()}
        self.loaded: dict[int, dict[int, dict]] = {}

    def _load(self, s: int) -> None:
        key, rows = self.index.shard_keys[s], self.needed[s]
        try:
            pieces = self._read_rows(key, rows)
        except (pa.ArrowException, OSError, ValueError) as exc:
            unit = self.index.shard_units[s] if self.index.shard_units else "generate/<unknown>"
            raise shard_unreadable(self.storage.uri_of(key), unit, exc) from exc
        batch = decode_batch(pa.concat_tables(pieces))
        self.loaded[s] = {int(r): {k: v[i] for k, v in batch.items()} for i, r in enumerate(rows)}

    def _read_rows(self, key: str, rows: np.ndarray) -> list[pa.Table]:
        pieces = []
        with self.storage.open_input_file(key) as f:
            pf = pq.ParquetFile(f)
            meta = pf.metadata
            offsets = np.cumsum([0] + [meta.row_group(i).num_rows for i in range(meta.num_row_groups)])
            if rows[-1] >= offsets[-1]:
                raise ValueError(f"has {offsets[-1]} rows, the manifest lists row {rows[-1]}")
            groups = np.searchsorted(offsets, rows, side="right") - 1
            for g in np.unique(groups):
                table = pf.read_row_group(int(g))
                local = rows[groups == g] - offsets[g]
                pieces.append(table.take(pa.array(local)))
        return pieces

    def sample(self, s: int, row: int, pos: int) -> dict:
        if s not in self.loaded:
            self._load(s)
        out = self.loaded[s][row]
        if self.last_use[s] <= pos:
            del self.loaded[s]
        return out


SAMPLE_KEYS = ("sc_b3hw", "mask_b1hw", "K_b33", "pose_c2w_b44", "mean_b3")


def _collate(samples: list[dict]) -> dict:
    out = {k: np.stack([s[k] for s in samples]) for k in SAMPLE_KEYS}
    for k in ("scene", "direction", "frame", "variant"):
        out[k] = np.array([s[k] for s in samples])
    return out


def iterate_batches(storage, index: DatasetIndex, plan: list[tuple[int, int]], batch_size: int,
                    start_step: int = 0, prefetch_batches: int = 4) -> Iterator[dict]:
    """Batches (numpy dicts as from :func:`decode_batch`) of ``plan`` from step ``start_step`` on.

    A background thread reads and decodes ahead (up to ``prefetch_batches``); the skipped steps of a
    resumed epoch are never read.
    """
    todo = plan[start_step * batch_size:]

    def read() -> Iterator[dict]:
        reader = _ShardReader(storage, index, todo)
        for start in range(0, len(todo), batch_size):
            yield _collate([reader.sample(s, row, start + i) for i, (s, row) in enumerate(todo[start:start + batch_size])])

    yield from prefetch(read(), max(1, prefetch_batches), "shard-reader")
