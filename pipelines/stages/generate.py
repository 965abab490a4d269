"""Stage ``generate``: a head's unseen frames (original + augmented variants) -> Parquet shards.

For unit ``generate/<scene>.<direction>`` the frames of the scan the head did *not* map (only query
frames are ever read: docs/reference.md, 2.3) go through encoder + head, as the original
(variant -1) and ``variants`` Scheme3 variants (:mod:`pipelines.stages.variants`), and are written to
``shards/<scene>/<direction>/part-<k>.parquet`` (:mod:`pipelines.store.shards`). Each shard holds whole
frames, their rows consecutive in variant order -1, 0, ..., N-1. No images are written unless
``store_images``.

Throughput: the encoder is loaded once per worker process (:func:`cached_encoder`, a per-process
cache keyed by its sha256, shared with ``map``; the executor reuses task workers), frames are
batched, and decoding/augmentation (a prefetch thread) and row encoding/writes (a writer thread)
overlap with the network compute. The unit's marker records where the time went.

:func:`run_depth_unit` writes the same samples with the true scene coordinates from the rendered
depth instead of a head's (the upper-bound ablation; planned by :func:`plan_depth`, no heads needed).
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import logging
import time
from contextlib import closing
from dataclasses import dataclass, field
from functools import partial
from typing import Literal

import cv2
import numpy as np
import torch

from marepo.ace.mapping import camera_centre_mean, camera_centres_n3
from marepo.checkpoints import load_ace_encoder, load_ace_head
from marepo.config import require_at_least, to_dict
from marepo.datasets import DatasetError, Problem
from marepo.device import Precision, autocast, pick_device
from marepo.geometry import scene_coordinates_from_depth
from marepo.image import load_frame_depth, load_frame_gray
from pipelines.stages.prefetch import prefetch, write_behind
from pipelines.store import faults, markers, placement, shards
from pipelines.store.dataset_source import RunDatasets, open_unit_scene
from pipelines.store.units import (DIRECTIONS, Fingerprint, check_custom_resources, StageDef, Unit, UnitResult, code_version,
                             config_digest, map_scan_index, query_scan_index, unit_name)
from pipelines.stages.variants import Variant, VariantSpec, augmented, original, to_uint8, variant_rng

log = logging.getLogger(__name__)

STAGE = "generate"
ENCODER_KEY = "encoder/encoder.pt"
# Source files whose edits change generated rows (part of every unit's fingerprint).
CODE_MODULES = ["pipelines.stages.generate", "pipelines.stages.variants", "pipelines.store.shards", "marepo.image", "marepo.ace.buffer",
                "marepo.ace.encoder", "marepo.ace.head", "marepo.checkpoints"]


@dataclass
class GenerateConfig:
    """Correspondence generation. Defaults are the paper's: 16 variants, 480x640 crops (60x80 maps)."""

    variants: int = 16
    scale_min: float = 2.0 / 3.0
    scale_max: float = 1.5
    rotation_deg: float = 15.0
    crop_height: int = 480  # landscape crop; portrait frames get it transposed
    crop_width: int = 640
    batch_size: int = 16  # images per encoder/head forward
    rows_per_shard: int = 1024  # rounded down to whole frames (1 + variants rows each)
    store_images: bool = False  # 8-bit PNG of every sample (visualisation only; the trainer never reads them)
    prefetch_batches: int = 2  # decoded + augmented batches kept ready ahead of the compute
    num_cpus: float = 1.0
    num_gpus: float = 0.0
    # Custom Ray resources per unit (e.g. {marepo_map: 1}): only nodes that declare them take it, so
    # a node group runs only its own stages (infra/k8s/raycluster.yaml declares them per worker group).
    resources: dict[str, float] = field(default_factory=dict)
    max_retries: int = 3
    device: str = "auto"
    precision: Precision = "fp32"  # encoder + head autocast (marepo.device)
    verify: Literal["size", "checksum"] = "size"  # how finished units are checked on resume
    # > 0: only query frames whose camera centre lies within this many metres of a camera of the
    # head's mapping scan (true poses) become samples; 0 = every query frame, as the paper. A view the
    # mapping scan never came near gets coordinates that carry almost no pose (docs/benchmarks/accuracy.md).
    max_view_distance_m: float = 0.0

    def validate(self) -> None:
        if self.variants < 0:
            raise ValueError(f"variants: expected >= 0, got {self.variants}")
        if not 0 < self.scale_min <= self.scale_max:
            raise ValueError(f"scale_min/scale_max: expected 0 < min <= max, got {self.scale_min}, {self.scale_max}")
        if not 0 <= self.rotation_deg <= 180:
            raise ValueError(f"rotation_deg: expected 0..180, got {self.rotation_deg}")
        if self.crop_height < 8 or self.crop_width < 8:
            raise ValueError(f"crop_height/crop_width: expected >= 8, got {self.crop_height}x{self.crop_width}")
        require_at_least(self, 1, "batch_size", "rows_per_shard", "prefetch_batches")
        if self.num_cpus <= 0 or self.num_gpus < 0 or self.max_retries < 0:
            raise ValueError("num_cpus must be > 0, num_gpus and max_retries >= 0")
        check_custom_resources(self.resources)
        if self.max_view_distance_m < 0:
            raise ValueError(f"max_view_distance_m: expected >= 0 (0 = every frame), got {self.max_view_distance_m}")

    def output_settings(self) -> dict:
        """The fields that determine the rows (fingerprinted); placement and checking are left out, and
        ``max_view_distance_m`` while it is 0 (it came later: earlier run folders keep their fingerprints)."""
        return {k: v for k, v in to_dict(self).items()
                if k not in placement.FIELDS and not (k == "max_view_distance_m" and v == 0)}

    @property
    def variant_spec(self) -> VariantSpec:
        return VariantSpec(self.scale_min, self.scale_max, self.rotation_deg, (self.crop_height, self.crop_width))


def shard_prefix(scene: str, direction: str) -> str:
    return f"shards/{scene}/{direction}/"


def shard_key(scene: str, direction: str, index: int) -> str:
    return f"{shard_prefix(scene, direction)}part-{index:05d}.parquet"


def head_key(scene: str, direction: str) -> str:
    return f"heads/{scene}/{direction}.pt"


# --- per-process caches ----------------------------------------------------------------------------

_ENCODERS: dict[tuple[str, str], torch.nn.Module] = {}


def cached_encoder(storage, sha256: str, device: torch.device) -> torch.nn.Module:
    """The run's encoder (``encoder/encoder.pt``), read and loaded once per process and device for the
    units of ``map`` and ``generate`` alike; its bytes are checked against ``sha256``, the hash the
    units' fingerprints record, so a cached copy is always the one the unit was planned with. The
    stages use it in eval mode without gradients (only the heads train), so units may share it."""
    key = (sha256, str(device))
    if key not in _ENCODERS:
        data = storage.read_bytes(ENCODER_KEY)
        actual = hashlib.sha256(data).hexdigest()
        if actual != sha256:
            raise RuntimeError(f"{storage.uri_of(ENCODER_KEY)}: sha256 {actual[:12]} differs from the planned "
                               f"{sha256[:12]}; the run's encoder changed during the stage")
        _ENCODERS.clear()  # one encoder per worker is enough; a new run's replaces it
        _ENCODERS[key] = load_ace_encoder(io.BytesIO(data)).to(device).eval()
    return _ENCODERS[key]


def set_threads(num_cpus: float) -> None:
    """Match torch's intra-op threads to the task's CPU share (oversubscription slows every task)."""
    threads = max(1, int(num_cpus))
    if torch.get_num_threads() != threads:
        torch.set_num_threads(threads)


# --- the unit ----------------------------------------------------------------------------------------

@dataclass
class _Item:
    frame_index: int
    frame_id: str
    variant: int
    sample: Variant


@dataclass
class _Row:
    """What the writer keeps of an item until its shard is written: only what the shard holds (the
    1.2 MB float image of a 480x640 crop only with ``store_images``, as a PNG)."""

    frame_index: int
    frame_id: str
    variant: int
    sc_3hw: np.ndarray
    mask_hw: np.ndarray
    K_33: np.ndarray
    pose_c2w_44: np.ndarray
    png: bytes | None


def _row(item: _Item, sc_3hw: np.ndarray, store_images: bool) -> _Row:
    s = item.sample
    return _Row(item.frame_index, item.frame_id, item.variant, sc_3hw, s.mask_hw, s.K_33, s.pose_c2w_44,
                _png(item) if store_images else None)


def _items(frames, gen_cfg: GenerateConfig, preprocess_cfg, seed: int, scene: str, direction: str):
    spec = gen_cfg.variant_spec
    for index, frame in enumerate(frames):
        gray = load_frame_gray(frame)
        yield _Item(index, frame.frame_id, -1, original(gray, frame.K_33, frame.pose_c2w_44, preprocess_cfg))
        for v in range(gen_cfg.variants):
            rng = variant_rng(seed, scene, direction, frame.frame_id, v)
            yield _Item(index, frame.frame_id, v, augmented(gray, frame.K_33, frame.pose_c2w_44, spec,
                                                            preprocess_cfg, rng))


def _batches(items, batch_size: int):
    """Consecutive items of one image size, at most ``batch_size`` per batch (order preserved)."""
    batch: list[_Item] = []
    for item in items:
        if batch and (len(batch) == batch_size or item.sample.image_hw.shape != batch[0].sample.image_hw.shape):
            yield batch
            batch = []
        batch.append(item)
    if batch:
        yield batch


def nearest_camera_distance_m(centres_m3: np.ndarray, scan_centres_n3: np.ndarray) -> np.ndarray:
    """Distance (m) from each camera centre ``(M, 3)`` to the nearest of a scan's ``(N, 3)``: ``(M,)``."""
    return np.linalg.norm(centres_m3[:, None, :] - scan_centres_n3[None, :, :], axis=2).min(axis=1)


def unit_frames(gen_cfg: GenerateConfig, scene, unit: Unit) -> list:
    """The frames unit ``unit`` turns into samples: its query scan (the payload's ``query_scan``, else
    the scan the head did not map), within ``gen_cfg.max_view_distance_m`` of the mapping scan's cameras."""
    frames = scene.scans[unit.payload.get("query_scan", query_scan_index(unit.direction))].frames
    if gen_cfg.max_view_distance_m <= 0:
        return list(frames)
    distance_n = nearest_camera_distance_m(camera_centres_n3(frames),
                                           camera_centres_n3(scene.scans[map_scan_index(unit.direction)].frames))
    near = [f for f, d in zip(frames, distance_n) if d <= gen_cfg.max_view_distance_m]
    if not near:  # a scene whose scans never meet: recorded and skipped (DatasetError quarantines)
        raise DatasetError([Problem(str(scene.root), None, f"{unit.name}: no query frame within "
                                    f"generate.max_view_distance_m={gen_cfg.max_view_distance_m} m of the mapping scan")])
    return near


def run_generate_unit(gen_cfg: GenerateConfig, preprocess_cfg, unit: Unit, storage, attempt: int,
                      out=None) -> UnitResult:
    """Generate and write one head's shards; returns the object records for the marker.

    The encoder and the head of ``unit.direction`` are read from ``storage``, the shards are written to
    ``out`` (default ``storage``). The frames are the scan the head did not map, unless the payload
    names another (``query_scan``: marepo_S fine-tunes on the head's own mapping scan), as
    :func:`unit_frames` selects them.
    """
    with open_unit_scene(unit.payload, preprocess_cfg) as (scene, fetch):
        result = _head_unit(gen_cfg, preprocess_cfg, unit, storage, attempt, storage if out is None else out, scene)
    result.info["dataset_fetch"] = fetch
    return result


def _head_unit(gen_cfg: GenerateConfig, preprocess_cfg, unit: Unit, storage, attempt: int, out, scene) -> UnitResult:
    payload = unit.payload
    frames = unit_frames(gen_cfg, scene, unit)
    set_threads(gen_cfg.num_cpus)
    device = pick_device(gen_cfg.device)
    encoder = cached_encoder(storage, payload["encoder_sha256"], device)
    head_bytes = storage.read_bytes(head_key(unit.scene, unit.direction))
    if hashlib.sha256(head_bytes).hexdigest() != payload["head_sha256"]:
        raise RuntimeError(f"{storage.uri_of(head_key(unit.scene, unit.direction))}: changed since planning "
                           "(sha256 differs from the map marker); rerun map, then generate")
    head = load_ace_head(io.BytesIO(head_bytes)).to(device).eval()
    mean_3 = head.mean.detach().double().cpu().numpy().reshape(3)  # the fp16-rounded mean of the file

    def coordinates(batch: list[_Item]) -> tuple[np.ndarray, None]:
        images = torch.from_numpy(np.stack([it.sample.image_hw for it in batch])[:, None]).to(device)
        with torch.no_grad(), autocast(device, gen_cfg.precision):
            return head(encoder(images)).float().cpu().numpy(), None

    return write_unit(gen_cfg, preprocess_cfg, unit, frames, coordinates, mean_3, payload["head_sha256"],
                      out, attempt, str(device))


def run_depth_unit(gen_cfg: GenerateConfig, preprocess_cfg, unit: Unit, storage, attempt: int) -> UnitResult:
    """The same samples as :func:`run_generate_unit` (same frames, variants, layout and shards) with
    *true* scene coordinates from the rendered depth instead of a head's: the upper bound of what the
    regressor can learn from perfect maps (``benchmarks/accuracy.py --coordinates depth``). No encoder
    or head is read; ``query_scan`` in the payload picks another scan, as for :func:`run_generate_unit`.

    The map mean is the mapping scan's camera-centre mean, as a head stores it; cells without depth
    (sky) or whose ray leaves the depth image are masked. Frames without depth are a
    :class:`marepo.datasets.DatasetError` naming them.
    """
    with open_unit_scene(unit.payload, preprocess_cfg) as (scene, fetch):
        result = _depth_unit(gen_cfg, preprocess_cfg, unit, storage, attempt, scene)
    result.info["dataset_fetch"] = fetch
    return result


def _depth_unit(gen_cfg: GenerateConfig, preprocess_cfg, unit: Unit, storage, attempt: int, scene) -> UnitResult:
    frames = unit_frames(gen_cfg, scene, unit)
    require_depth(frames)
    mean_3 = np.asarray(camera_centre_mean(scene.scans[map_scan_index(unit.direction)].frames), np.float64)
    depth_of: dict[int, np.ndarray] = {}  # the frame's variants come in one run of items

    def coordinates(batch: list[_Item]) -> tuple[np.ndarray, np.ndarray]:
        maps = []
        for it in batch:
            frame = frames[it.frame_index]
            if it.frame_index not in depth_of:
                depth_of.clear()
                depth_of[it.frame_index] = load_frame_depth(frame)
            maps.append(scene_coordinates_from_depth(depth_of[it.frame_index], frame.K_33, frame.pose_c2w_44,
                                                     it.sample.K_33, it.sample.pose_c2w_44, it.sample.mask_hw.shape))
        return np.stack([sc for sc, _ in maps]).astype(np.float32), np.stack([valid for _, valid in maps])

    return write_unit(gen_cfg, preprocess_cfg, unit, frames, coordinates, mean_3, unit.fingerprint.value,
                      storage, attempt, "cpu")


def require_depth(frames) -> None:
    """:class:`marepo.datasets.DatasetError` naming every frame without a depth map."""
    missing = [Problem(str(f.image_path), None, "no depth map for this frame") for f in frames if f.depth_path is None]
    if missing:
        raise DatasetError(missing)


def write_unit(gen_cfg: GenerateConfig, preprocess_cfg, unit: Unit, frames, coordinates, mean_3: np.ndarray,
               source_fingerprint: str, out, attempt: int, device: str) -> UnitResult:
    """The original + variants of ``frames``, their scene coordinates from ``coordinates(batch) ->
    (sc_b3hw world frame, valid_bhw or None)`` (cells not valid are masked), written to ``out`` as
    the unit's shards. Decoding/augmentation (read ahead) and writing (behind) run in threads beside
    ``coordinates``, which runs in this thread."""
    timings = {"decode_augment_s": 0.0, "compute_s": 0.0, "encode_write_s": 0.0, "compute_wait_s": 0.0}
    writer = _ShardWriter(gen_cfg, unit, mean_3, source_fingerprint, out, attempt)
    items = _items(frames, gen_cfg, preprocess_cfg, unit.payload["seed"], unit.scene, unit.direction)
    batches = _timed(_batches(items, gen_cfg.batch_size), timings, "decode_augment_s")
    t_unit = time.perf_counter()
    n_samples = 0
    with (closing(prefetch(batches, gen_cfg.prefetch_batches, f"generate-decode-{unit.name}")) as ready,
          write_behind(writer.write_all, gen_cfg.prefetch_batches + 1, f"generate-write-{unit.name}") as write):
        t = time.perf_counter()
        for batch in ready:
            timings["compute_wait_s"] += time.perf_counter() - t
            t = time.perf_counter()
            sc_b3hw = _masked_coordinates(coordinates, batch)
            timings["compute_s"] += time.perf_counter() - t
            n_samples += len(batch)
            write([_row(it, sc, gen_cfg.store_images) for it, sc in zip(batch, sc_b3hw)])
            t = time.perf_counter()
        timings["compute_wait_s"] += time.perf_counter() - t
    timings["encode_write_s"] = writer.busy_s
    timings["wall_s"] = time.perf_counter() - t_unit
    info = {"frames": len(frames), "samples": n_samples, "shards": len(writer.objects), "device": device,
            "timings": timings}
    return UnitResult(objects=writer.objects, rows=n_samples, info=info)


_END = object()


def _timed(items, timings: dict[str, float], key: str):
    """``items``, with the time spent producing them added to ``timings[key]``."""
    it = iter(items)
    while True:
        t = time.perf_counter()
        item = next(it, _END)
        timings[key] += time.perf_counter() - t
        if item is _END:
            return
        yield item


def _masked_coordinates(coordinates, batch: list[_Item]) -> np.ndarray:
    """``coordinates(batch)``'s scene coordinates; its invalid cells are taken out of the samples' masks."""
    sc_b3hw, valid_bhw = coordinates(batch)
    if valid_bhw is not None:
        for it, valid_hw in zip(batch, valid_bhw):
            it.sample.mask_hw = it.sample.mask_hw & valid_hw
    return sc_b3hw


class _ShardWriter:
    """Cuts the stream of rows into shards of whole frames and writes them."""

    def __init__(self, gen_cfg: GenerateConfig, unit: Unit, mean_3: np.ndarray, source_fingerprint: str,
                 out, attempt: int):
        self.gen_cfg, self.unit, self.mean_3, self.source_fingerprint = gen_cfg, unit, mean_3, source_fingerprint
        self.out, self.attempt = out, attempt
        self.frames_per_shard = max(1, gen_cfg.rows_per_shard // (1 + gen_cfg.variants))
        self.objects: list[dict] = []
        self.busy_s = 0.0

    def write_all(self, results) -> None:
        """Write every shard of ``results`` (lists of :class:`_Row` in frame order)."""
        pending: list[_Row] = []
        for got in results:
            t = time.perf_counter()
            pending.extend(got)
            done_frames = sorted({r.frame_index for r in pending})
            # Whole frames only: a frame is complete when a later frame has started.
            while len(done_frames) > self.frames_per_shard:
                cut = done_frames[self.frames_per_shard]
                rows = [r for r in pending if r.frame_index < cut]
                pending = [r for r in pending if r.frame_index >= cut]
                self._flush(rows)
                done_frames = done_frames[self.frames_per_shard:]
            self.busy_s += time.perf_counter() - t
        t = time.perf_counter()
        if pending:
            self._flush(pending)
        self.busy_s += time.perf_counter() - t

    def _flush(self, rows: list[_Row]) -> None:
        unit, shard_index = self.unit, len(self.objects)
        table = shards.encode_rows(
            unit.scene, unit.direction, [r.frame_id for r in rows], [r.variant for r in rows],
            np.stack([r.sc_3hw for r in rows]), np.stack([r.mask_hw[None] for r in rows]),
            np.stack([r.K_33 for r in rows]), np.stack([r.pose_c2w_44 for r in rows]),
            self.mean_3, self.source_fingerprint, [r.png for r in rows] if self.gen_cfg.store_images else None)
        record = markers.put(self.out, shard_key(unit.scene, unit.direction, shard_index),
                             shards.table_to_parquet_bytes(table))  # a row group per sample (shards.py)
        starts = [i for i, r in enumerate(rows) if i == 0 or rows[i - 1].frame_index != r.frame_index]
        record.update(rows=len(rows), variants_per_frame=1 + self.gen_cfg.variants,
                      frames=[[rows[i].frame_id, i] for i in starts])
        self.objects.append(record)
        faults.unit_point(unit, self.attempt, f"after_shard_{shard_index}")


def _png(item: _Item) -> bytes:
    ok, data = cv2.imencode(".png", to_uint8(item.sample.image_hw))
    if not ok:
        raise RuntimeError(f"PNG encoding failed for {item.frame_id} variant {item.variant}")
    return data.tobytes()


# --- planning ---------------------------------------------------------------------------------------

def plan(cfg, storage, scenes: list[str], map_markers: dict[str, dict],
         source: RunDatasets | None = None) -> list[Unit]:
    """Units for the heads that exist (``map_markers``: unit name -> map marker); fingerprints cover
    the generate/preprocess config, code, encoder and head hashes, seed and the query scan's listed
    files (no scene file is opened)."""
    encoder_sha = map_markers_encoder(map_markers)
    code = code_version(CODE_MODULES)
    conf = config_digest(cfg.generate.output_settings(), cfg.preprocess)
    source = source or RunDatasets(cfg.run)
    units = []
    for scene_id in scenes:
        for direction in DIRECTIONS:
            name = unit_name(scene_id, direction)
            if name not in map_markers:
                continue
            head = next(o for o in map_markers[name]["objects"] if o["key"] == head_key(scene_id, direction))
            parts = {"config": conf, "code": code, "encoder": encoder_sha, "head": head["sha256"],
                     "seed": str(cfg.run.seed), "inputs": source.scan_digest(scene_id, query_scan_index(direction))}
            units.append(Unit(STAGE, scene_id, direction, Fingerprint(parts),
                              {**source.unit_payload(cfg.run, scene_id), "seed": cfg.run.seed,
                               "encoder_sha256": encoder_sha, "head_sha256": head["sha256"]}))
    return units


def plan_depth(cfg, scenes: list[str], source: RunDatasets | None = None) -> list[Unit]:
    """Units of :func:`run_depth_unit` for both directions of ``scenes`` (no heads needed); fingerprints
    cover the generate/preprocess config, code, seed and both scans' listed files (the mean comes from
    the mapping scan)."""
    code = code_version(CODE_MODULES + ["marepo.geometry"])
    conf = config_digest(cfg.generate.output_settings(), cfg.preprocess)
    source = source or RunDatasets(cfg.run)
    units = []
    for scene_id in scenes:
        for direction in DIRECTIONS:
            parts = {"config": conf, "code": code, "coordinates": "depth", "seed": str(cfg.run.seed),
                     "inputs": source.scan_digest(scene_id, query_scan_index(direction), map_scan_index(direction))}
            units.append(Unit(STAGE, scene_id, direction, Fingerprint(parts),
                              {**source.unit_payload(cfg.run, scene_id), "seed": cfg.run.seed}))
    return units


def map_markers_encoder(map_markers: dict[str, dict]) -> str:
    hashes = {m["parts"]["encoder"] for m in map_markers.values()}
    if len(hashes) > 1:
        raise RuntimeError(f"heads were mapped with {len(hashes)} different encoders; rerun map with --force")
    return hashes.pop() if hashes else ""


def stage_def(cfg) -> StageDef:
    g = cfg.generate
    return StageDef(name=STAGE, run=partial(run_generate_unit, g, cfg.preprocess),
                    outputs=lambda unit: [shard_prefix(unit.scene, unit.direction)],
                    num_cpus=g.num_cpus, num_gpus=g.num_gpus, resources=g.resources, max_retries=g.max_retries,
                    quarantine_on=(DatasetError,))


def depth_stage_def(cfg) -> StageDef:
    """The generate stage with true coordinates from depth (:func:`run_depth_unit`), same outputs."""
    return dataclasses.replace(stage_def(cfg), run=partial(run_depth_unit, cfg.generate, cfg.preprocess))
