"""One ``generate`` unit end to end without Ray: row layout, geometry of the variants, determinism."""

import dataclasses
import gc
import hashlib
import io
import shutil
import weakref
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import torch

from marepo.ace.buffer import AugmentConfig
from marepo.ace.encoder import Encoder
from marepo.ace.head import HeadConfig
from marepo.ace.mapping import MappingConfig, train_head
from marepo.checkpoints import save_ace_encoder, save_ace_head
from marepo.datasets import DatasetError, read_scene
from marepo.geometry import scene_coordinates_from_depth
from marepo.datasets.synth import SynthConfig, generate_dataset
from marepo.image import PreprocessConfig, load_frame_depth, load_frame_gray, orient_scene, preprocess
from pipelines.stages import generate
from pipelines.store import markers, shards
from pipelines.store.storage import Storage
from pipelines.store.units import Fingerprint, Unit

PRE = PreprocessConfig(short_side=48)
GEN = generate.GenerateConfig(variants=3, crop_height=48, crop_width=64, batch_size=5, rows_per_shard=8,
                              store_images=True, device="cpu")


@pytest.fixture(scope="module")
def unit_world(tmp_path_factory):
    """One tiny synthetic scene, a random-weight encoder and a briefly trained head on scan 0."""
    root = tmp_path_factory.mktemp("genunit")
    generate_dataset(SynthConfig(scenes=1, frames_per_scan=6, width=48, height=64, objects=4), "mapfree",
                     root / "data")
    scene = orient_scene(read_scene(root / "data" / "s00000", "mapfree"), PRE)  # as the stage reads it
    torch.manual_seed(0)
    encoder = Encoder().eval()
    head, _ = train_head(scene.scans[0].frames, encoder, HeadConfig(width=32, num_blocks=0),
                         MappingConfig(buffer_size=4096, samples_per_image=256, batch_size=512, epochs=2,
                                       augment=AugmentConfig()), PRE, 0, torch.device("cpu"))
    storage = Storage.from_uri(root / "run")
    enc_buf, head_buf = io.BytesIO(), io.BytesIO()
    save_ace_encoder(encoder, enc_buf)
    save_ace_head(head, head_buf)
    storage.write_bytes(generate.ENCODER_KEY, enc_buf.getvalue())
    storage.write_bytes(generate.head_key("s00000", "orig"), head_buf.getvalue())
    payload = {"dataset": str(root / "data"), "scene_prefix": "s00000", "layout": "mapfree", "seed": 7,
               "encoder_sha256": hashlib.sha256(enc_buf.getvalue()).hexdigest(),
               "head_sha256": hashlib.sha256(head_buf.getvalue()).hexdigest()}
    unit = Unit("generate", "s00000", "orig", Fingerprint({"config": "test"}), payload)
    stage = generate.stage_def(SimpleNamespace(generate=GEN, preprocess=PRE))
    summary = markers.run_unit(stage, unit, storage)
    marker = storage.read_json(markers.marker_key("generate", unit.name))
    table = storage.read_parquet([o["key"] for o in marker["objects"]])
    return SimpleNamespace(scene=scene, encoder=encoder, head=head, storage=storage, unit=unit, stage=stage,
                           summary=summary, marker=marker, table=table)


def test_rows_cover_the_query_scan_in_frame_and_variant_order(unit_world):
    w = unit_world
    query_ids = [f.frame_id for f in w.scene.scans[1].frames]  # orig serves scan 1
    assert w.summary["rows"] == len(query_ids) * 4
    assert [o["key"] for o in w.marker["objects"]] == [generate.shard_key("s00000", "orig", k) for k in range(3)]
    rows = shards.decode_batch(w.table)
    assert list(rows["frame"]) == [f for f in query_ids for _ in range(4)]
    assert list(rows["variant"]) == [-1, 0, 1, 2] * len(query_ids)
    assert rows["sc_b3hw"].shape == (24, 3, 6, 8)  # portrait 48x64 frames read turned: landscape 64x48 maps
    assert [o["frames"] for o in w.marker["objects"]] == [[[query_ids[2 * k], 0], [query_ids[2 * k + 1], 4]]
                                                         for k in range(3)]
    timings = w.marker["info"]["timings"]
    assert timings["compute_s"] > 0 and timings["decode_augment_s"] > 0 and timings["encode_write_s"] > 0


def test_original_rows_equal_the_head_on_the_preprocessed_frame(unit_world):
    w = unit_world
    rows = shards.decode_batch(w.table)
    mean = w.head.mean.double().numpy().reshape(3)
    for n, frame in enumerate(w.scene.scans[1].frames):
        r = 4 * n
        image_1hw, K = preprocess(load_frame_gray(frame), frame.K_33, PRE)
        with torch.no_grad():
            sc_3hw = w.head(w.encoder(image_1hw[None]))[0].double().numpy()
        assert np.abs(rows["sc_b3hw"][r] + mean[:, None, None] - sc_3hw).max() <= 1.1e-3
        assert rows["mask_b1hw"][r].all()
        np.testing.assert_allclose(rows["K_b33"][r], K, rtol=1e-6)
        expected_pose = frame.pose_c2w_44.copy()
        expected_pose[:3, 3] -= mean
        np.testing.assert_allclose(rows["pose_c2w_b44"][r], expected_pose, atol=1e-5)
        np.testing.assert_allclose(rows["mean_b3"][r], mean, atol=1e-6)


def _source_pixels(K_v, pose_v, K_o, pose_o, uv_n2, flip=False):
    """Where the variant camera's pixels look in the original image (pure rotation about the centre)."""
    R = pose_o[:3, :3].T @ pose_v[:3, :3]
    if flip:
        R = R.T
    rays = np.linalg.inv(K_v) @ np.c_[uv_n2, np.ones(len(uv_n2))].T
    p = K_o @ (R @ rays)
    return (p[:2] / p[2]).T


def test_augmented_rows_keep_image_pose_and_intrinsics_consistent(unit_world):
    """Each stored variant image, looked up through its stored K and pose, shows the original frame:
    far closer than with the rotation reversed (which a sign error in pose @ Rz would give)."""
    w = unit_world
    rows = shards.decode_batch(w.table)
    images = w.table.column("image_png").to_pylist()
    errors, controls = [], []
    for n, frame in enumerate(w.scene.scans[1].frames):
        original, K_o = preprocess(load_frame_gray(frame), frame.K_33, PRE)
        original_u8 = np.clip((original[0].numpy() * 0.25 + 0.4) * 255, 0, 255).astype(np.float32)
        for v in range(3):
            r = 4 * n + 1 + v
            image = cv2.imdecode(np.frombuffer(images[r], np.uint8), cv2.IMREAD_GRAYSCALE).astype(np.float32)
            K_v, pose_v = rows["K_b33"][r].astype(np.float64), rows["pose_c2w_b44"][r].astype(np.float64)
            vv, uu = np.nonzero(image >= 0)
            uv = np.c_[uu + 0.5, vv + 0.5]
            for flip, out in ((False, errors), (True, controls)):
                src = _source_pixels(K_v, pose_v, K_o, frame.pose_c2w_44, uv, flip) - 0.5
                inside = ((src[:, 0] > 1) & (src[:, 0] < original_u8.shape[1] - 2) &
                          (src[:, 1] > 1) & (src[:, 1] < original_u8.shape[0] - 2))
                looked_up = cv2.remap(original_u8, src[:, 0].astype(np.float32).reshape(-1, 1),
                                      src[:, 1].astype(np.float32).reshape(-1, 1), cv2.INTER_LINEAR)[:, 0]
                out.append(np.median(np.abs(looked_up - image[vv, uu])[inside]))
    # Measured: 0.8 grey levels (interpolation only) against 7.0 with the rotation reversed.
    assert np.median(errors) < 3.0
    assert np.median(controls) > 3.0 * np.median(errors)


def test_generated_coordinates_agree_with_depth_within_the_heads_accuracy(unit_world):
    w = unit_world
    rows = shards.decode_batch(w.table)
    mean = rows["mean_b3"][0].astype(np.float64)

    def gt_errors(r, frame):
        pose_v = rows["pose_c2w_b44"][r].astype(np.float64)
        pose_v[:3, 3] += mean
        X_3hw, valid_hw = scene_coordinates_from_depth(load_frame_depth(frame), frame.K_33, frame.pose_c2w_44,
                                                       rows["K_b33"][r].astype(np.float64), pose_v,
                                                       rows["sc_b3hw"].shape[2:])
        valid = rows["mask_b1hw"][r].ravel() & valid_hw.ravel()
        sc = rows["sc_b3hw"][r].reshape(3, -1).T.astype(np.float64) + mean
        return np.linalg.norm(sc - X_3hw.reshape(3, -1).T, axis=1)[valid]

    frames = w.scene.scans[1].frames
    original = np.concatenate([gt_errors(4 * n, f) for n, f in enumerate(frames)])
    variants = np.concatenate([gt_errors(4 * n + 1 + v, f) for n, f in enumerate(frames) for v in range(3)])
    # The head's accuracy on its unseen frames (variant -1 is its plain prediction): the augmented
    # variants' coordinates must agree with the depth of the pixels they were placed at as well.
    head_median = float(np.median(original))
    assert np.isfinite(head_median)
    assert float(np.median(variants)) <= 1.5 * head_median + 0.1


def test_depth_unit_writes_the_same_samples_with_true_coordinates(unit_world, tmp_path):
    w = unit_world
    storage = Storage.from_uri(tmp_path / "depth-run")
    unit = Unit("generate", "s00000", "orig", Fingerprint({"coordinates": "depth"}),
                {k: w.unit.payload[k] for k in ("dataset", "scene_prefix", "layout", "seed")})
    stage = generate.depth_stage_def(SimpleNamespace(generate=GEN, preprocess=PRE))
    assert markers.run_unit(stage, unit, storage)["rows"] == w.summary["rows"]
    marker = storage.read_json(markers.marker_key("generate", unit.name))
    rows = shards.decode_batch(storage.read_parquet([o["key"] for o in marker["objects"]]))
    head_rows = shards.decode_batch(w.table)
    # Same frames, variants and geometry as the head's unit (same seed); the mean is the mapping
    # scan's camera-centre mean, as a head stores it (fp16-rounded there).
    for key in ("frame", "variant"):
        assert list(rows[key]) == list(head_rows[key])
    assert np.allclose(rows["K_b33"], head_rows["K_b33"])
    assert np.allclose(rows["mean_b3"][0], w.head.mean.numpy().reshape(3), atol=2e-2)
    pose_world = rows["pose_c2w_b44"].astype(np.float64)
    pose_world[:, :3, 3] += rows["mean_b3"].astype(np.float64)
    head_pose = head_rows["pose_c2w_b44"].astype(np.float64)
    head_pose[:, :3, 3] += head_rows["mean_b3"].astype(np.float64)
    assert np.allclose(pose_world, head_pose, atol=1e-4)
    # Coordinates: the true ones up to the shards' quantisation (2^-9 m steps); cells without depth are
    # masked. Recomputed here from the float32 rows, a ray right on a pixel border may pick the
    # neighbouring pixel's depth, hence the quantile.
    frames = {f.frame_id: f for f in w.scene.scans[1].frames}
    errors = []
    for r in range(len(rows["frame"])):
        f = frames[rows["frame"][r]]
        # An original's cell rays hit pixel borders exactly: recompute it from the frame's float64 K and
        # pose (the stage's inputs at this size), not the rows' float32 copies, whose rounding moves them.
        K_view, pose_view = ((f.K_33, f.pose_c2w_44) if rows["variant"][r] == -1
                             else (rows["K_b33"][r].astype(np.float64), pose_world[r]))
        X_3hw, valid_hw = scene_coordinates_from_depth(load_frame_depth(f), f.K_33, f.pose_c2w_44, K_view, pose_view,
                                                       rows["sc_b3hw"].shape[2:])
        assert np.array_equal(rows["mask_b1hw"][r, 0], head_rows["mask_b1hw"][r, 0] & valid_hw)
        sc = rows["sc_b3hw"][r].astype(np.float64) + rows["mean_b3"][r].astype(np.float64)[:, None, None]
        errors.append(np.abs(sc - X_3hw)[:, rows["mask_b1hw"][r, 0]].max(axis=0))
    errors = np.concatenate(errors)
    assert np.quantile(errors, 0.98) <= 2.0 ** -10 + 1e-6 and errors.max() < 0.05
    # A query frame without depth is bad input, named (and the stage quarantines it: DatasetError).
    data = tmp_path / "data"
    shutil.copytree(w.unit.payload["dataset"], data)
    (data / "s00000" / "seq1" / "frame_00002.depth.png").unlink()
    bad_unit = Unit("generate", "s00000", "orig", unit.fingerprint, {**unit.payload, "dataset": str(data)})
    with pytest.raises(DatasetError, match=r"seq1/frame_00002\.jpg.*no depth"):
        generate.run_depth_unit(GEN, PRE, bad_unit, storage, 1)
    assert DatasetError in stage.quarantine_on


def test_max_view_distance_keeps_only_query_frames_near_the_mapping_scan(unit_world, tmp_path):
    w = unit_world
    centres_n3 = np.stack([f.pose_c2w_44[:3, 3] for f in w.scene.scans[0].frames])
    nearest = {f.frame_id: np.linalg.norm(centres_n3 - f.pose_c2w_44[:3, 3], axis=1).min()
               for f in w.scene.scans[1].frames}
    limit = float(np.median(list(nearest.values())))
    near_ids = [i for i, d in nearest.items() if d <= limit]
    assert 0 < len(near_ids) < len(nearest)
    cfg = dataclasses.replace(GEN, max_view_distance_m=limit)
    unit = Unit("generate", "s00000", "orig", Fingerprint({"coordinates": "depth"}),
                {k: w.unit.payload[k] for k in ("dataset", "scene_prefix", "layout", "seed")})
    assert [f.frame_id for f in generate.unit_frames(cfg, w.scene, unit)] == near_ids
    assert len(generate.unit_frames(GEN, w.scene, unit)) == len(nearest)  # 0: every query frame
    storage = Storage.from_uri(tmp_path / "near-run")
    stage = generate.depth_stage_def(SimpleNamespace(generate=cfg, preprocess=PRE))
    assert markers.run_unit(stage, unit, storage)["rows"] == len(near_ids) * (1 + cfg.variants)
    marker = storage.read_json(markers.marker_key("generate", unit.name))
    rows = shards.decode_batch(storage.read_parquet([o["key"] for o in marker["objects"]]))
    assert sorted(set(rows["frame"])) == sorted(near_ids)
    # Fingerprinted when set; left out at 0 so run folders from before the option keep theirs.
    assert cfg.output_settings()["max_view_distance_m"] == limit
    assert "max_view_distance_m" not in GEN.output_settings()
    # Scans that never meet: the scene is named and quarantined, not silently empty.
    far = dataclasses.replace(GEN, max_view_distance_m=0.5 * min(nearest.values()))
    with pytest.raises(DatasetError, match=r"s00000.*no query frame within generate\.max_view_distance_m"):
        generate.unit_frames(far, w.scene, unit)
    with pytest.raises(ValueError, match="max_view_distance_m"):
        dataclasses.replace(GEN, max_view_distance_m=-1.0).validate()


def test_writer_keeps_only_what_it_writes(unit_world, tmp_path, monkeypatch):
    """Rows wait in the writer until their shard is full; the float images (1.2 MB each at the paper's
    480x640) are not written and must not wait with them."""
    w = unit_world
    cfg = dataclasses.replace(GEN, store_images=False, batch_size=2, prefetch_batches=1, rows_per_shard=1000)
    images, alive_at_flush = [], []
    items = generate._items

    def watched_items(*args):
        for item in items(*args):
            images.append(weakref.ref(item.sample.image_hw))
            yield item

    flush = generate._ShardWriter._flush

    def counting_flush(self, rows):
        gc.collect()
        alive_at_flush.append(sum(ref() is not None for ref in images))
        flush(self, rows)

    monkeypatch.setattr(generate, "_items", watched_items)
    monkeypatch.setattr(generate._ShardWriter, "_flush", counting_flush)
    unit = Unit("generate", "s00000", "orig", Fingerprint({"coordinates": "depth"}),
                {k: w.unit.payload[k] for k in ("dataset", "scene_prefix", "layout", "seed")})
    result = generate.run_depth_unit(cfg, PRE, unit, Storage.from_uri(tmp_path / "run"), 1)
    assert result.rows == len(images) == 24 and len(alive_at_flush) == 1  # one shard: every row waited
    # At most the batches still in the compute loop and its read-ahead: not the 24 waiting rows'.
    assert alive_at_flush[0] <= cfg.batch_size * (cfg.prefetch_batches + 2), alive_at_flush


def test_rerun_produces_identical_objects(unit_world):
    w = unit_world
    first = {o["key"]: o["sha256"] for o in w.marker["objects"]}
    markers.clean_unit(w.storage, w.unit, w.stage.outputs(w.unit))
    generate._ENCODERS.clear()
    summary = markers.run_unit(w.stage, w.unit, w.storage)
    again = w.storage.read_json(markers.marker_key("generate", w.unit.name))
    assert {o["key"]: o["sha256"] for o in again["objects"]} == first
    assert summary["attempt"] == 1
