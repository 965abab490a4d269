"""Correspondence shards: the row schema written by ``generate`` and read by ``train``.

One row per (scene, direction, frame, variant); variant -1 is the un-augmented original, 0..N-1 the
stored augmented variants (the official marepo code's Scheme3 augmentation, :mod:`pipelines.stages.variants`).
Consumers never parse columns: they call :func:`decode_batch`.

Encodings, chosen by measurement (``benchmarks/generate.py`` and ``docs/benchmarks/generate.md``;
60x80 maps, synthetic SC maps with 5 mm / 2 cm / 10 cm per-cell noise, 64 rows per file):

* Scene coordinates (mean-subtracted, masked cells 0) are quantised to integers with step
  ``SC_STEP_M = 2**-9 m`` (1.95 mm): max error 0.98 mm at any range, and the step is dyadic so
  decoding ``q * 2**-9`` is exact in float32 up to 16 km. Each map is then predicted with the
  planar (2-D delta) predictor ``r[i,j] = q[i,j] - q[i,j-1] - q[i-1,j] + q[i-1,j-1]``, zig-zag
  mapped to non-negative ints, stored as ``list<int32>`` with Parquet ``BYTE_STREAM_SPLIT`` and zstd
  level 9. Measured whole rows (all columns): 8.3 / 11.1 / 15.6 KB per sample (noise 5 mm / 2 cm /
  10 cm per cell) against 28-30 KB for the plain int32 map + zstd, 13-25 KB with Parquet's
  DELTA_BINARY_PACKED instead, 57.6 KB for raw float32 and ~125 KB per variant for the reference's
  files. Without zig-zag the sign bits defeat the byte split (15-21 KB); a first-order (row-only)
  delta gives 13-16 KB. zstd level 3 -> 9 saves 0.4 KB at 10 cm noise for no measurable write
  time (the writes overlap with compute). Decoding is two integer cumulative sums over the batch.
* Validity mask: ``np.packbits`` of the H*W cells (600 bytes for 60x80 before compression).
* K (3x3), c2w pose (4x4, translation minus the mean) and the mean: float64 lists; ~220 bytes a row,
  kept exact because they are tiny next to the map.
* Identity columns (scene, direction, head fingerprint) are dictionary-encoded strings.

Layout (``marepo.shard_schema_version`` in the file's schema metadata; :func:`check_shard_version`):

* **version 2** (written now): **one row group per sample** (per stored version of a frame). Training
  draws one of a frame's 17 versions per epoch, and a Parquet reader's unit of random access is the
  row group, so a reader that needs one version reads exactly its row group (one range request per
  sample on S3) and the footer. Chosen over a column per version (a row per frame) because every
  reader of shards keeps its row-per-sample view (:func:`decode_batch`, ``Storage.read_parquet``).
  Costs, measured at 60x80 with 16 variants (``benchmarks/train_data.py``, docs/benchmarks/train.md):
  compressing each map alone makes a sample ~6 % larger than in 119-row groups; the footer holds
  14 column chunks of ~60 bytes per sample (statistics are not written: they tripled it), ~0.85 KB
  per stored sample, read once per shard a reader opens.
* **version 1** (before): row groups of whole frames (~7 frames x 17 versions). Still readable: a
  reader then reads the whole row group of a frame to use one version.
"""

from __future__ import annotations

import io

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

SCHEMA_VERSION = 2
# Versions this code reads (1: row groups of whole frames; 2: a row group per sample).
READABLE_VERSIONS = (1, 2)
VERSION_KEY = b"marepo.shard_schema_version"
SC_STEP_M = 2.0 ** -9
# |q| must stay well inside int32 for the two-level delta (differences of differences).
_MAX_ABS_SC_M = 2.0 ** 27 * SC_STEP_M

SCHEMA = pa.schema([
    ("scene", pa.dictionary(pa.int32(), pa.string())),
    ("direction", pa.dictionary(pa.int32(), pa.string())),
    ("frame", pa.string()),
    ("variant", pa.int16()),
    ("map_h", pa.int16()),
    ("map_w", pa.int16()),
    ("sc_step_m", pa.float64()),
    ("sc_residual", pa.list_(pa.int32())),
    ("mask_bits", pa.binary()),
    ("K_33", pa.list_(pa.float64(), 9)),
    ("pose_c2w_44", pa.list_(pa.float64(), 16)),
    ("mean_3", pa.list_(pa.float64(), 3)),
    ("head_fingerprint", pa.dictionary(pa.int32(), pa.string())),
    ("image_png", pa.binary()),
], metadata={"marepo.shard_schema_version": str(SCHEMA_VERSION)})

PARQUET_WRITE_OPTIONS = dict(
    compression="zstd", compression_level=9, write_statistics=False,
    use_dictionary=["scene", "direction", "head_fingerprint"],
    column_encoding={"sc_residual.list.element": "BYTE_STREAM_SPLIT"},
)


class ShardFormatError(ValueError):
    """A shard table does not follow :data:`SCHEMA`; the message names the column."""


def _zigzag(r: np.ndarray) -> np.ndarray:
    return ((r << 1) ^ (r >> 63)).astype(np.int64)


def _unzigzag(z: np.ndarray) -> np.ndarray:
    return (z >> 1) ^ -(z & 1)


def quantise_sc(sc_b3hw: np.ndarray) -> np.ndarray:
    """Planar-predicted, zig-zagged int32 residuals ``(B, 3*H*W)`` of mean-relative SC maps."""
    q = np.round(np.asarray(sc_b3hw, np.float64) / SC_STEP_M).astype(np.int64)
    d = q.copy()
    d[..., 1:] -= q[..., :-1]
    r = d.copy()
    r[..., 1:, :] -= d[..., :-1, :]
    return _zigzag(r).astype(np.int32).reshape(len(q), -1)


def dequantise_sc(residual_bn: np.ndarray, h: int, w: int) -> np.ndarray:
    """Inverse of :func:`quantise_sc`: float32 ``(B, 3, H, W)`` in metres."""
    r = _unzigzag(np.asarray(residual_bn, np.int64).reshape(-1, 3, h, w))
    q = np.cumsum(np.cumsum(r, axis=-2), axis=-1)
    return (q * SC_STEP_M).astype(np.float32)


def encode_rows(scene: str, direction: str, frames: list[str], variants: np.ndarray,
                sc_world_b3hw: np.ndarray, mask_b1hw: np.ndarray, K_b33: np.ndarray,
                pose_c2w_world_b44: np.ndarray, mean_3: np.ndarray, head_fingerprint: str,
                images_png: list[bytes] | None = None) -> pa.Table:
    """Rows of one head's samples as a :data:`SCHEMA` table.

    Inputs are in the head's world frame: ``sc_world_b3hw`` (head output, mean included),
    ``pose_c2w_world_b44`` camera-to-world. The mean (the head's fp16-rounded ``mean`` buffer) is
    subtracted here from both, and masked cells are set to 0, so every writer follows the same
    convention (the regressor's map-relative input as in the official marepo code; docs/architecture.md,
    "Correspondence shards").
    """
    sc = np.asarray(sc_world_b3hw, np.float64)
    if sc.ndim != 4 or sc.shape[1] != 3:
        raise ValueError(f"sc_world_b3hw: expected (B, 3, H, W), got {sc.shape}")
    b, _, h, w = sc.shape
    mask = np.asarray(mask_b1hw, bool)
    if mask.shape != (b, 1, h, w):
        raise ValueError(f"mask_b1hw: expected {(b, 1, h, w)}, got {mask.shape}")
    K = np.asarray(K_b33, np.float64)
    pose = np.asarray(pose_c2w_world_b44, np.float64)
    mean = np.asarray(mean_3, np.float64).reshape(3)
    if K.shape != (b, 3, 3) or pose.shape != (b, 4, 4):
        raise ValueError(f"K_b33 / pose_c2w_world_b44: expected {(b, 3, 3)} / {(b, 4, 4)}, "
                         f"got {K.shape} / {pose.shape}")
    variants = np.asarray(variants, np.int16).reshape(-1)
    if len(frames) != b or len(variants) != b:
        raise ValueError(f"frames/variants: expected {b} entries, got {len(frames)}/{len(variants)}")
    if images_png is not None and len(images_png) != b:
        raise ValueError(f"images_png: expected {b} entries, got {len(images_png)}")
    sc_rel = (sc - mean[None, :, None, None]) * mask
    if not np.isfinite(sc_rel).all():
        raise ValueError(f"{scene}.{direction}: scene coordinates contain NaN/inf")
    if np.abs(sc_rel).max(initial=0.0) > _MAX_ABS_SC_M:
        raise ValueError(f"{scene}.{direction}: scene coordinates beyond ±{_MAX_ABS_SC_M:.0f} m of the mean")
    pose_rel = pose.copy()
    pose_rel[:, :3, 3] -= mean
    residual = quantise_sc(sc_rel)
    mask_bits = [np.packbits(m.reshape(-1)).tobytes() for m in mask]
    n = residual.shape[1]
    columns = {
        "scene": pa.array([scene] * b).dictionary_encode(),
        "direction": pa.array([direction] * b).dictionary_encode(),
        "frame": pa.array(list(frames), pa.string()),
        "variant": pa.array(variants, pa.int16()),
        "map_h": pa.array(np.full(b, h, np.int16)),
        "map_w": pa.array(np.full(b, w, np.int16)),
        "sc_step_m": pa.array(np.full(b, SC_STEP_M)),
        "sc_residual": pa.ListArray.from_arrays(pa.array(np.arange(b + 1, dtype=np.int32) * n),
                                                pa.array(residual.reshape(-1))),
        "mask_bits": pa.array(mask_bits, pa.binary()),
        "K_33": pa.FixedSizeListArray.from_arrays(pa.array(K.reshape(-1)), 9),
        "pose_c2w_44": pa.FixedSizeListArray.from_arrays(pa.array(pose_rel.reshape(-1)), 16),
        "mean_3": pa.FixedSizeListArray.from_arrays(pa.array(np.tile(mean, b)), 3),
        "head_fingerprint": pa.array([head_fingerprint] * b).dictionary_encode(),
        "image_png": pa.array(images_png if images_png is not None else [None] * b, pa.binary()),
    }
    return pa.Table.from_pydict(columns, schema=SCHEMA)


def _column(table: pa.Table, name: str) -> pa.Array:
    if name not in table.column_names:
        raise ShardFormatError(f"shard table: missing column {name!r} (columns: {table.column_names})")
    col = table.column(name)
    return col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col


def _fixed(table: pa.Table, name: str, size: int) -> np.ndarray:
    arr = _column(table, name)
    return np.asarray(arr.flatten().to_numpy(zero_copy_only=False), np.float64).reshape(len(arr), size)


def _strings(table: pa.Table, name: str) -> np.ndarray:
    arr = _column(table, name)
    if pa.types.is_dictionary(arr.type):
        arr = arr.cast(arr.type.value_type)
    return np.asarray(arr.to_pylist(), dtype=object)


def decode_batch(table: pa.Table | pa.RecordBatch) -> dict[str, np.ndarray]:
    """Decode shard rows into training arrays (the contract in docs/architecture.md).

    Returns ``sc_b3hw`` float32 (SC minus the head mean, masked cells 0), ``mask_b1hw`` bool,
    ``K_b33`` float32, ``pose_c2w_b44`` float32 (camera-to-world, translation minus the mean),
    ``mean_b3`` float32, and the identity columns ``scene``, ``direction``, ``frame`` (object
    arrays of str), ``variant`` (int16), ``head_fingerprint``. All rows must share one map size.
    """
    if isinstance(table, pa.RecordBatch):
        table = pa.Table.from_batches([table])
    b = table.num_rows
    h_all = _column(table, "map_h").to_numpy(zero_copy_only=False)
    w_all = _column(table, "map_w").to_numpy(zero_copy_only=False)
    if b == 0:
        raise ShardFormatError("shard table: no rows to decode")
    if (h_all != h_all[0]).any() or (w_all != w_all[0]).any():
        sizes = sorted({(int(h), int(w)) for h, w in zip(h_all, w_all)})
        raise ShardFormatError(f"shard table: rows have different map sizes {sizes}; batch one size at a time")
    h, w = int(h_all[0]), int(w_all[0])
    step = _column(table, "sc_step_m").to_numpy(zero_copy_only=False)
    if not np.all(step == SC_STEP_M):
        raise ShardFormatError(f"shard table: sc_step_m {np.unique(step)} != {SC_STEP_M} of schema v{SCHEMA_VERSION}")
    residual_col = _column(table, "sc_residual")
    residual = residual_col.flatten().to_numpy(zero_copy_only=False)
    if residual.size != b * 3 * h * w:
        raise ShardFormatError(f"shard table: sc_residual holds {residual.size} values, expected {b}x3x{h}x{w}")
    sc_b3hw = dequantise_sc(residual, h, w)
    bits = _column(table, "mask_bits").to_pylist()
    packed = np.frombuffer(b"".join(bits), np.uint8).reshape(b, -1)
    mask_b1hw = np.unpackbits(packed, axis=1, count=h * w).astype(bool).reshape(b, 1, h, w)
    return {
        "sc_b3hw": sc_b3hw,
        "mask_b1hw": mask_b1hw,
        "K_b33": _fixed(table, "K_33", 9).reshape(b, 3, 3).astype(np.float32),
        "pose_c2w_b44": _fixed(table, "pose_c2w_44", 16).reshape(b, 4, 4).astype(np.float32),
        "mean_b3": _fixed(table, "mean_3", 3).astype(np.float32),
        "scene": _strings(table, "scene"),
        "direction": _strings(table, "direction"),
        "frame": _strings(table, "frame"),
        "variant": _column(table, "variant").to_numpy(zero_copy_only=False).astype(np.int16),
        "head_fingerprint": _strings(table, "head_fingerprint"),
    }


def table_to_parquet_bytes(table: pa.Table) -> bytes:
    """Serialise a shard table in the current layout (version :data:`SCHEMA_VERSION`: a row group per
    sample) with the measured encodings."""
    sink = io.BytesIO()
    pq.write_table(table, sink, row_group_size=1, **PARQUET_WRITE_OPTIONS)  # SCHEMA carries the version
    return sink.getvalue()


def check_shard_version(metadata: dict | None, where: str) -> int:
    """The layout version of a shard file (the key-value metadata of its footer); :class:`ShardFormatError`
    naming ``where`` and the version if this code cannot read it."""
    raw = (metadata or {}).get(VERSION_KEY)
    version = int(raw) if raw is not None and raw.isdigit() else None
    if version not in READABLE_VERSIONS:
        found = "none" if raw is None else raw.decode(errors="replace")
        raise ShardFormatError(f"{where}: shard format version {found} (metadata {VERSION_KEY.decode()!r}); this "
                               f"code reads versions {list(READABLE_VERSIONS)}. Regenerate it with this code "
                               "(`marepo run CONFIG --stages generate`).")
    return version


def parquet_bytes_to_table(data: bytes) -> pa.Table:
    return pq.read_table(io.BytesIO(data), schema=SCHEMA)
