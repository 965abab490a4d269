"""Shard encoding: exact round trip within the documented error, the size target, clear errors."""

import io

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from pipelines.store import shards


def _room_sc(rng, b, h=60, w=80, noise_m=0.02):
    """SC maps of a camera looking at two slanted planes 3-13 m away, with per-cell noise."""
    u = 8 * np.arange(w) + 4.0
    v = 8 * np.arange(h) + 4.0
    uu, vv = np.meshgrid(u, v)
    maps, masks = [], []
    for k in range(b):
        depth = 3 + 10 * rng.random() + 0.02 * uu + 0.01 * vv
        depth = np.where(uu > 320, 0.6 * depth, depth)
        pts = np.stack([(uu - 320) / 525 * depth, (vv - 240) / 525 * depth, depth])
        pts = pts + rng.uniform(-20, 20, (3, 1, 1)) + rng.normal(0, noise_m, pts.shape)
        mask = np.ones((1, h, w), bool)
        if k % 2:
            mask[:, :, : rng.integers(1, 20)] = False
        maps.append(pts)
        masks.append(mask)
    return np.stack(maps), np.stack(masks)


def _table(rng, b=6, h=60, w=80, mean=(3.0, -2.0, 7.5), noise_m=0.02):
    sc, mask = _room_sc(rng, b, h, w, noise_m)
    K = np.tile(np.array([[525.0, 0, 320], [0, 525.0, 240], [0, 0, 1]]), (b, 1, 1))
    pose = np.tile(np.eye(4), (b, 1, 1))
    pose[:, :3, 3] = rng.normal(0, 5, (b, 3))
    table = shards.encode_rows("s00001", "orig", [f"frame_{i:05d}" for i in range(b)],
                               np.arange(b) - 1, sc, mask, K, pose, np.array(mean), "fp123")
    return table, sc, mask, K, pose, np.array(mean)


def test_round_trip_within_one_millimetre_and_contract_keys():
    rng = np.random.default_rng(0)
    table, sc, mask, K, pose, mean = _table(rng)
    decoded = shards.decode_batch(shards.parquet_bytes_to_table(shards.table_to_parquet_bytes(table)))
    expected_sc = (sc - mean[None, :, None, None]) * mask
    err = np.abs(decoded["sc_b3hw"].astype(np.float64) - expected_sc)
    assert err.max() <= 1e-3
    assert decoded["sc_b3hw"].dtype == np.float32 and decoded["sc_b3hw"].shape == (6, 3, 60, 80)
    assert (decoded["sc_b3hw"][~np.repeat(mask, 3, axis=1)] == 0).all()
    assert decoded["mask_b1hw"].dtype == bool and (decoded["mask_b1hw"] == mask).all()
    np.testing.assert_allclose(decoded["K_b33"], K, rtol=1e-6)
    expected_pose = pose.copy()
    expected_pose[:, :3, 3] -= mean
    np.testing.assert_allclose(decoded["pose_c2w_b44"], expected_pose, atol=1e-5)
    np.testing.assert_allclose(decoded["mean_b3"], np.tile(mean, (6, 1)), atol=1e-6)
    assert list(decoded["scene"]) == ["s00001"] * 6
    assert list(decoded["direction"]) == ["orig"] * 6
    assert list(decoded["frame"]) == [f"frame_{i:05d}" for i in range(6)]
    assert list(decoded["variant"]) == [-1, 0, 1, 2, 3, 4]


def test_error_bound_holds_at_fifty_metres():
    sc = np.linspace(-50, 50, 3 * 4 * 5 * 7).reshape(7, 3, 4, 5) + 1e-4 * np.arange(7)[:, None, None, None]
    residual = shards.quantise_sc(sc)
    back = shards.dequantise_sc(residual, 4, 5)
    assert np.abs(back - sc).max() <= 1e-3


def test_sliced_and_chunked_tables_decode_the_right_rows():
    rng = np.random.default_rng(1)
    t1, sc1, m1, *_ , mean = _table(rng, b=4, h=6, w=8)
    t2, sc2, m2, *_ = _table(rng, b=3, h=6, w=8)
    both = pa.concat_tables([t1, t2]).slice(2, 4)  # rows 2,3 of t1 and 0,1 of t2, two chunks
    decoded = shards.decode_batch(both)
    expected = np.concatenate([(sc1 - mean[None, :, None, None]) * m1,
                               (sc2 - mean[None, :, None, None]) * m2])[2:6]
    assert np.abs(decoded["sc_b3hw"] - expected).max() <= 1e-3
    assert list(decoded["frame"]) == ["frame_00002", "frame_00003", "frame_00000", "frame_00001"]
    one_batch = shards.decode_batch(t1.to_batches()[0])
    assert one_batch["sc_b3hw"].shape == (4, 3, 6, 8)


def test_size_per_sample_meets_target_and_uses_the_measured_encoding():
    rng = np.random.default_rng(2)
    table, *_ = _table(rng, b=32, noise_m=0.02)
    data = shards.table_to_parquet_bytes(table)
    assert len(data) / 32 <= 16 * 1024
    plain = io.BytesIO()  # the same layout, a row group per sample, with Parquet's defaults
    pq.write_table(table, plain, compression="zstd", row_group_size=1)
    assert len(data) < 0.8 * plain.tell()
    meta = pq.ParquetFile(io.BytesIO(data)).metadata
    assert meta.num_row_groups == 32  # a reader reads one sample's row group alone
    column = meta.row_group(0).column(7)
    assert column.path_in_schema.startswith("sc_residual") and "BYTE_STREAM_SPLIT" in column.encodings


def test_bad_input_gives_clear_errors():
    rng = np.random.default_rng(3)
    table, sc, mask, K, pose, mean = _table(rng, b=2, h=6, w=8)
    with pytest.raises(ValueError, match="mask_b1hw"):
        shards.encode_rows("s", "orig", ["a", "b"], [0, 1], sc, mask[:, :, :3], K, pose, mean, "f")
    bad = sc.copy()
    bad[0, 0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        shards.encode_rows("s", "orig", ["a", "b"], [0, 1], bad, mask, K, pose, mean, "f")
    with pytest.raises(shards.ShardFormatError, match="mask_bits"):
        shards.decode_batch(table.drop_columns(["mask_bits"]))
    other, *_ = _table(rng, b=2, h=4, w=8)
    with pytest.raises(shards.ShardFormatError, match="different map sizes"):
        shards.decode_batch(pa.concat_tables([table, other]))
