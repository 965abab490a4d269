"""The paper's accuracy comparisons on a run's held-out scenes, plus the noise-robustness table.

    .venv/bin/python benchmarks/accuracy.py synth-bench                        # the full benchmark
    .venv/bin/python benchmarks/accuracy.py demo --set run.eval_scenes=[s00005] --out bench_out/accuracy.json

First runs the pipeline for the config (``orchestration.pipeline.run_pipeline``: idempotent, finished
stages are skipped; ``--no-pipeline`` uses the run folder as it is). Then, on every evaluation scene
(``run.eval_scenes``, never mapped for training), each method localises the query scan (scan 1) from
the same scene coordinates of the scene's ``orig`` head (:func:`pipelines.stages.evaluate.evaluate_scene`):

* ``ace``: ACE + RANSAC;  ``marepo``: the trained regressor, no fine-tuning;
* ``marepo_s``: the regressor fine-tuned on the scene's mapping scan (the ``finetune`` stage);
* ``per_scene``: the paper's "per-scene M" ablation: the same architecture trained **from random
  initialisation** on the scene's mapping data only (the finetune stage's data path,
  :func:`pipelines.stages.finetune.mapping_correspondences`, and the training loop
  :func:`pipelines.stages.train.train_worker`), with the main training's schedule (``regressor.optim``:
  one-cycle, batch, jitter) for ``--per-scene-epochs`` epochs (default ``regressor.optim.epochs``);
* ``marepo_true`` (with ``--true-regressor RUN``): the regressor of the upper-bound run below, trained
  on true coordinates, given the heads' coordinates: do they carry the pose for a regressor that has
  learned map-relative pose?
* ``constant``: every query gets the mean mapping pose (mean camera centre, chordal mean rotation).

Metrics (:mod:`marepo.metrics`): per-scene median cm / deg, % within 5cm/5deg, 10cm/5deg, 50cm/5deg,
fps (encoder + head + the method's solver on this device) and mapping time (ACE head training, plus
the fine-tuning / from-scratch training where the method needs it), averaged as the mean over scenes.

Noise robustness (paper supplement): uniform noise in [-h, h] metres per axis added to a random
fraction of each image's scene coordinates, for fractions 0..100 %, then marepo (no fine-tuning);
one table per h of ``--noise-m`` (0.10 and 0.50 m by default, the paper's two rows: our world is
metric at Map-free scale). Seeds derive from ``run.seed``: a rerun reproduces every number except
the timings. Beside it, :func:`query_coordinate_error` measures the heads' own coordinates on the
query scans in the same units (3D error against the rendered depth; share within 10 and 50 cm), so
the two read together: how much error marepo tolerates, and how much the heads hand it.

Training data: :func:`coordinate_quality` measures how well the generate stage's samples fit their
own true pose (share of valid cells reprojecting within ``ransac.threshold_px``; 100 % for true
coordinates), which tells a regressor that learned nothing apart from one that had nothing to learn,
also binned by the distance from the sample's camera to the nearest camera of its head's mapping scan.

Upper bound (``--coordinates depth``): the same comparisons with every method given the *true*
scene coordinates (from the rendered depth, :func:`marepo.geometry.scene_coordinates_from_depth`)
instead of a head's, in the run folder ``<run.name>-depth``: the generate stage writes the same
samples from depth (:func:`orchestration.executor.run_generate_from_depth`, no map stage), the train
stage trains on them unchanged, the per-scene regressor learns from its mapping scan's true
coordinates, and evaluation feeds the query frames' true coordinates (sky cells masked). No head
exists there, so marepo_S is left out. It separates what the regressor can learn on this world from
what the heads (the encoder) give it.

Prints markdown tables; writes JSON (``--out``, default ``bench_out/accuracy.json``) and the tables
next to it (``.md``). The per-scene models are kept under ``<run>/bench/`` so a rerun skips training.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import io
import json
import logging
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from marepo.ace.mapping import camera_centre_mean, camera_centres_n3  # noqa: E402
from marepo.ace.quality import reprojection_inlier_ratio, reprojection_inliers  # noqa: E402
from marepo.checkpoints import load_ace_encoder, load_ace_head  # noqa: E402
from marepo.datasets import read_scene  # noqa: E402
from marepo.image import orient_scene  # noqa: E402
from marepo.device import pick_device  # noqa: E402
from marepo.geometry import mean_pose_c2w  # noqa: E402
from marepo.metrics import THRESHOLDS, SceneMetrics, average_over_scenes, pose_errors, scene_metrics  # noqa: E402
from marepo.regressor.checkpoint import load_marepo_regressor, save_marepo_regressor  # noqa: E402
from pipelines.stages import evaluate, finetune  # noqa: E402
from pipelines.store.dataset_source import RunDatasets  # noqa: E402
from pipelines.stages.generate import ENCODER_KEY, head_key, nearest_camera_distance_m, run_depth_unit  # noqa: E402
from pipelines.store.manifest import manifest_key, read_manifest  # noqa: E402
from pipelines.stages.map_stage import report_key  # noqa: E402
from pipelines.store.shards import decode_batch  # noqa: E402
from pipelines.stages.train import TrainConfig, WorkerEnv, train_worker  # noqa: E402
from pipelines.store.units import (DIRECTIONS, Fingerprint, Unit, map_scan_index, query_scan_index,  # noqa: E402
                             resolve_scenes)

log = logging.getLogger("accuracy")

METHODS: dict[str, str] = {
    "ace": "ACE + RANSAC",
    "marepo": "marepo",
    "marepo_s": "marepo_S",
    "per_scene": "per-scene regressor (from scratch)",
    "marepo_true": "marepo trained on true coordinates, given the heads'",
    "constant": "constant pose (mean mapping pose)",
}
# Row names when every method gets the true coordinates (``--coordinates depth``).
DEPTH_METHODS: dict[str, str] = {
    "ace": "RANSAC on true coordinates",
    "marepo": "marepo (trained on true coordinates)",
    "per_scene": "per-scene regressor (from scratch, true coordinates)",
    "constant": METHODS["constant"],
}
NOISE_FRACTIONS: tuple[float, ...] = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)
NOISE_HALF_WIDTHS_M: tuple[float, ...] = (0.10, 0.50)  # the paper supplement's two rows
COORDINATE_ERROR_EDGES_M = (0.10, 0.50)  # heads' 3D errors on the query scans, at the same magnitudes
TABLE_THRESHOLDS = tuple(name for name, _, _ in THRESHOLDS[:3])
VIEW_DISTANCE_EDGES_M = (0.5, 1.0, 2.0)  # training data's coordinate quality by distance to the mapping scan


class UniformNoise:
    """Uniform noise in ``[-half_width_m, half_width_m]`` (each axis) on a random ``fraction`` of the
    cells of every scene-coordinate map ``[B, 3, H, W]``; the draws come from one seeded generator, so
    the same frames in the same order get the same noise."""

    def __init__(self, fraction: float, half_width_m: float, seed: int):
        if not 0.0 <= fraction <= 1.0 or half_width_m < 0:
            raise ValueError(f"fraction: expected 0..1, got {fraction}; half_width_m: expected >= 0")
        self.fraction, self.half_width_m = fraction, half_width_m
        self.generator = torch.Generator().manual_seed(seed)

    def __call__(self, sc_b3hw: torch.Tensor) -> torch.Tensor:
        b, _, h, w = sc_b3hw.shape
        chosen_b1hw = torch.rand((b, 1, h, w), generator=self.generator) < self.fraction
        noise_b3hw = (torch.rand((b, 3, h, w), generator=self.generator) * 2 - 1) * self.half_width_m
        return sc_b3hw + (noise_b3hw * chosen_b1hw).to(sc_b3hw.device, sc_b3hw.dtype)


def with_noise(coordinates, noise: UniformNoise):
    """A ``coordinates(frames)`` source (:func:`pipelines.stages.evaluate.head_coordinates`) with ``noise``."""
    def noisy(frames):
        sc_b3hw, K_b33, mask_b1hw = coordinates(frames)
        return noise(sc_b3hw), K_b33, mask_b1hw
    return noisy


def _seed(*parts) -> int:
    return int.from_bytes(hashlib.sha256("/".join(map(str, parts)).encode()).digest()[:4], "little")


def _load(storage, key: str):
    return io.BytesIO(storage.read_bytes(key))


def _with_methods(cfg, methods: list[str]):
    return dataclasses.replace(cfg, evaluate=dataclasses.replace(cfg.evaluate, methods=methods))


def per_scene_key(scene: str, epochs: int) -> str:
    return f"bench/per_scene_e{epochs}/{scene}/regressor.pt"


def depth_mapping_correspondences(cfg, run_storage, scene: str):
    """:func:`pipelines.stages.finetune.mapping_correspondences` with true coordinates from depth
    (:func:`pipelines.stages.generate.run_depth_unit` on the mapping scan); returns the data storage and index."""
    data = run_storage.child(f"{finetune.scene_prefix(scene)}/data")
    payload = {**RunDatasets(cfg.run).unit_payload(cfg.run, scene), "seed": cfg.run.seed, "query_scan": 0}
    unit = Unit(finetune.STAGE, scene, "orig", Fingerprint({"coordinates": "depth"}), payload)
    return data, finetune.write_unit_manifest(data, unit, run_depth_unit(cfg.generate, cfg.preprocess, unit, data, 1))


def per_scene_regressor(cfg, run_storage, scene: str, epochs: int,
                        correspondences=finetune.mapping_correspondences) -> tuple[nn.Module, float]:
    """The scene's from-scratch regressor (trained once, then read back) and its data + training
    seconds. Architecture and schedule: ``regressor`` of the config, for ``epochs`` epochs; data:
    ``correspondences(cfg, run_storage, scene) -> (storage, index)`` of its mapping scan."""
    key = per_scene_key(scene, epochs)
    info_key = key.removesuffix(".pt") + ".json"
    if run_storage.exists(key) and run_storage.exists(info_key):
        return load_marepo_regressor(_load(run_storage, key)), float(run_storage.read_json(info_key)["seconds"])
    t0 = time.perf_counter()
    data, index = correspondences(cfg, run_storage, scene)
    regressor_cfg = dataclasses.replace(cfg.regressor, optim=dataclasses.replace(cfg.regressor.optim, epochs=epochs))
    train_cfg = TrainConfig(name=f"per-scene-{scene}", num_workers=1, use_gpu=False, seed=cfg.run.seed,
                            shuffle_window=cfg.finetune.shuffle_window)
    model, _ = train_worker(regressor_cfg, train_cfg, data, index, WorkerEnv(device=pick_device(cfg.finetune.device)))
    seconds = time.perf_counter() - t0
    buf = io.BytesIO()
    save_marepo_regressor(model.cpu().eval(), buf, meta={"scene": scene, "frames": index.n_frames, "epochs": epochs})
    run_storage.write_bytes(key, buf.getvalue())
    run_storage.write_json(info_key, {"scene": scene, "epochs": epochs, "frames": index.n_frames, "seconds": seconds})
    return model.eval(), seconds


def coordinate_quality(storage, manifest, threshold_px: float, subsample: int, mapping_centres=None,
                       max_objects: int = 64) -> dict | None:
    """How well training samples' scene coordinates fit their own true pose: per sample, the fraction
    of its valid cells that reproject within ``threshold_px`` of their cell centre (the map stage's
    inlier ratio, here on the scan the regressor learns from). Reads up to ``max_objects`` shard
    objects of ``manifest`` (rows: ``key`` under ``storage``), evenly spaced; None for no manifest.

    ``mapping_centres(scene, direction) -> (N, 3)`` (the camera centres of the head's mapping scan,
    world frame) adds ``by_view_distance``: the same measure binned by the distance from the sample's
    camera centre to the nearest mapping camera, which separates what the encoder does not carry
    across scans (lighting, small viewpoint changes) from views the mapping scan never came near."""
    if manifest is None or manifest.num_rows == 0:
        return None
    keys = manifest.column("key").to_pylist()
    keys = [keys[int(i)] for i in np.unique(np.linspace(0, len(keys) - 1, min(max_objects, len(keys))).round())]
    ratios, originals, distances = [], [], []
    for key in keys:
        rows = decode_batch(storage.read_parquet(key))
        for i, (sc_3hw, valid_1hw, K_33, pose_c2w_44) in enumerate(zip(rows["sc_b3hw"], rows["mask_b1hw"],
                                                                       rows["K_b33"], rows["pose_c2w_b44"])):
            ratio = reprojection_inlier_ratio(torch.from_numpy(sc_3hw), K_33.astype(np.float64),
                                              pose_c2w_44.astype(np.float64), threshold_px, subsample, valid_1hw[0])
            ratios.append(ratio)
            if rows["variant"][i] < 0:
                originals.append(ratio)
            if mapping_centres is not None:
                # Shard poses are relative to the head's mean; the dataset's centres are in the world frame.
                centre_3 = pose_c2w_44[:3, 3].astype(np.float64) + rows["mean_b3"][i]
                scan_n3 = mapping_centres(rows["scene"][i], rows["direction"][i])
                distances.append(float(nearest_camera_distance_m(centre_3[None], scan_n3)[0]))
    p10, median, p90 = np.nanquantile(ratios, [0.1, 0.5, 0.9])
    out = {"threshold_px": threshold_px, "objects": len(keys), "samples": len(ratios), "median": float(median),
           "p10": float(p10), "p90": float(p90), "originals_median": float(np.nanmedian(originals))}
    if mapping_centres is not None:
        out["by_view_distance"] = _binned_medians(np.asarray(distances), np.asarray(ratios), VIEW_DISTANCE_EDGES_M)
    return out


def _binned_medians(x_n: np.ndarray, y_n: np.ndarray, edges: tuple[float, ...]) -> list[dict]:
    """Median of ``y`` in the bins ``[0, e0), [e0, e1), ..., [e_last, inf)`` of ``x``; empty bins left out.
    The open bin's ``to_m`` is None (JSON has no infinity)."""
    bounds = (0.0, *edges, float("inf"))
    bins = []
    for lo, hi in zip(bounds[:-1], bounds[1:]):
        inside = (x_n >= lo) & (x_n < hi)
        if inside.any():
            bins.append({"from_m": lo, "to_m": None if hi == float("inf") else hi, "samples": int(inside.sum()),
                         "median": float(np.nanmedian(y_n[inside]))})
    return bins


def scan_centres(cfg):
    """``(scene, direction) -> (N, 3)`` camera centres of the direction's mapping scan, from the dataset
    (each scene read once)."""
    cache: dict[tuple[str, str], np.ndarray] = {}

    def centres(scene: str, direction: str) -> np.ndarray:
        if (scene, direction) not in cache:
            scans = read_scene(Path(cfg.run.dataset) / scene, cfg.run.layout).scans
            cache.update({(scene, d): camera_centres_n3(scans[map_scan_index(d)].frames) for d in DIRECTIONS})
        return cache[scene, direction]
    return centres


def _finetune_seconds(run_storage) -> dict[str, float]:
    """Fine-tuning seconds (data + training) per scene, from the finetune stage's summary."""
    if not run_storage.exists("finetune/_SUCCESS"):
        return {}
    entries = run_storage.read_json("finetune/_SUCCESS").get("scenes", [])
    return {e["scene"]: float(e["data_s"]) + float(e["train_s"]) for e in entries if "train_s" in e}


def _metrics_dict(metrics: SceneMetrics, mapping_s: float | None) -> dict:
    out = metrics.to_dict()
    out["mapping_s"] = mapping_s
    return out


def _summarise(per_scene: list[SceneMetrics], mapping_s: list[float | None]) -> dict:
    avg = average_over_scenes(per_scene)
    known = [s for s in mapping_s if s is not None]
    avg["mapping_s"] = float(np.mean(known)) if len(known) == len(mapping_s) else None
    return {"scenes": [_metrics_dict(m, s) for m, s in zip(per_scene, mapping_s)], "average": avg}


def query_coordinate_error(cfg, source, frames, device: torch.device) -> dict:
    """How far ``source``'s scene coordinates (a head's, world frame) lie from the true ones of the same
    cells (rendered depth, :func:`pipelines.stages.evaluate.depth_coordinates`) on ``frames``, over the cells
    with depth: the median 3D error and the share within each of ``COORDINATE_ERROR_EDGES_M`` (the noise
    magnitudes of the paper's robustness table); and the share that reprojects within
    ``ransac.threshold_px`` under the true pose (what RANSAC can use) with the median depth error of
    those cells (error along the ray, which reprojection does not see)."""
    sc_b3hw, K_b33, _ = source(frames)
    true_b3hw, _, valid_b1hw = evaluate.depth_coordinates(cfg, device)(frames)
    if sc_b3hw.shape != true_b3hw.shape:
        raise ValueError(f"coordinate maps: head {tuple(sc_b3hw.shape)} vs depth {tuple(true_b3hw.shape)}")
    threshold_px, subsample = cfg.ransac.threshold_px, cfg.ransac.subsample
    errors, reprojected, depth_errors = [], [], []
    for sc_3hw, true_3hw, valid_1hw, K_33, frame in zip(sc_b3hw.cpu(), true_b3hw.cpu(), valid_b1hw.cpu().numpy(),
                                                        K_b33, frames):
        valid_n = valid_1hw.reshape(-1)
        inside_n, z_n = reprojection_inliers(sc_3hw, K_33, frame.pose_c2w_44, threshold_px, subsample)
        _, z_true_n = reprojection_inliers(true_3hw, K_33, frame.pose_c2w_44, threshold_px, subsample)
        errors.append(torch.linalg.vector_norm(sc_3hw.double() - true_3hw.double(), dim=0).reshape(-1).numpy()[valid_n])
        reprojected.append(inside_n[valid_n])
        depth_errors.append(np.abs(z_n - z_true_n)[valid_n & inside_n])
    error_n, reprojected_n, depth_error_n = (np.concatenate(x) for x in (errors, reprojected, depth_errors))
    return {"cells": int(error_n.size), "median_m": float(np.median(error_n)),
            "within": {f"{edge:g}": float((error_n < edge).mean()) for edge in COORDINATE_ERROR_EDGES_M},
            "within_px": float(reprojected_n.mean()),
            "within_px_depth_error_m": float(np.median(depth_error_n)) if depth_error_n.size else None}


def run_accuracy(cfg, run_storage, per_scene_epochs: int | None = None,
                 noise_half_widths_m: tuple[float, ...] = NOISE_HALF_WIDTHS_M,
                 noise_fractions: tuple[float, ...] = NOISE_FRACTIONS, coordinates: str = "head",
                 true_regressor: nn.Module | None = None) -> dict:
    """Every comparison of the module docstring on a finished run folder; returns the report.

    ``coordinates="depth"``: the run folder holds a regressor trained on true coordinates
    (:func:`orchestration.executor.run_generate_from_depth`) and every method gets the query frames'
    true coordinates; no head or encoder exists there, so marepo_S and the mapping time are left out
    and the per-scene regressor learns from the mapping scan's true coordinates.

    ``true_regressor`` (head coordinates only): a regressor trained on true coordinates (the
    ``--coordinates depth`` run's), localising from the heads' coordinates as a row ``marepo_true``:
    whether the heads' coordinates carry the pose for a regressor that learned map-relative pose."""
    if coordinates not in ("head", "depth"):
        raise ValueError(f"coordinates: expected 'head' or 'depth', got {coordinates!r}")
    if true_regressor is not None and coordinates == "depth":
        raise ValueError("true_regressor: only with head coordinates (the depth run's own marepo already is one)")
    _, eval_scenes = resolve_scenes(cfg.run)
    if not eval_scenes:
        raise ValueError("run.eval_scenes: the accuracy benchmark needs held-out evaluation scenes")
    epochs = per_scene_epochs or cfg.regressor.optim.epochs
    device = pick_device(cfg.evaluate.device)
    from_depth = coordinates == "depth"
    encoder = None if from_depth else load_ace_encoder(_load(run_storage, ENCODER_KEY)).to(device).eval()
    marepo = load_marepo_regressor(_load(run_storage, evaluate.regressor_key(cfg.train.name))).to(device).eval()
    finetune_s = _finetune_seconds(run_storage)
    metrics: dict[str, list[SceneMetrics]] = {m: [] for m in METHODS}
    mapping: dict[str, list[float | None]] = {m: [] for m in METHODS}
    noise: dict[tuple[float, float], list[SceneMetrics]] = {(h, f): [] for h in noise_half_widths_m
                                                             for f in noise_fractions}
    query_errors: list[dict] = []
    for scene_id in eval_scenes:
        scene = orient_scene(read_scene(Path(cfg.run.dataset) / scene_id, cfg.run.layout), cfg.preprocess)
        map_frames = scene.scans[map_scan_index("orig")].frames
        if from_depth:
            source = evaluate.depth_coordinates(cfg, device)
            mean_13 = torch.as_tensor(camera_centre_mean(map_frames), dtype=torch.float32).reshape(1, 3)
            head_s = None
        else:
            head = load_ace_head(_load(run_storage, head_key(scene_id, "orig"))).to(device).eval()
            source, mean_13 = evaluate.head_coordinates(head, encoder, cfg, device), head.mean.reshape(1, 3).float()
            head_s = float(run_storage.read_json(report_key(scene_id, "orig"))["train_s"])
            query_errors.append({"scene": scene_id, **query_coordinate_error(
                cfg, source, scene.scans[query_scan_index("orig")].frames, device)})
        regressors = {"marepo": marepo}
        if run_storage.exists(evaluate.finetuned_key(scene_id)):
            regressors["marepo_s"] = load_marepo_regressor(_load(run_storage, evaluate.finetuned_key(scene_id))).to(device).eval()
        scratch, scratch_s = per_scene_regressor(cfg, run_storage, scene_id, epochs,
                                                 depth_mapping_correspondences if from_depth
                                                 else finetune.mapping_correspondences)
        regressors["per_scene"] = scratch.to(device).eval()
        if true_regressor is not None:
            regressors["marepo_true"] = true_regressor.to(device).eval()
        ecfg = _with_methods(cfg, ["ace", "marepo"])
        result = evaluate.evaluate_frames(scene, source, mean_13, regressors, ecfg, device)
        extra_s = {"ace": 0.0, "marepo": 0.0, "marepo_s": finetune_s.get(scene_id), "per_scene": scratch_s,
                   "marepo_true": 0.0}
        for method in ("ace", *regressors):
            metrics[method].append(result.metrics(method)[0])
            # From depth there is no head: only the per-scene regressor's training counts as mapping.
            known = extra_s[method] is not None and (head_s is not None or method == "per_scene")
            mapping[method].append((head_s or 0.0) + extra_s[method] if known else None)

        constant_c2w_44 = mean_pose_c2w(np.stack([f.pose_c2w_44 for f in map_frames]))
        truth = result.poses_gt_c2w_n44
        t_err, r_err = pose_errors(np.broadcast_to(constant_c2w_44, truth.shape), truth)
        metrics["constant"].append(scene_metrics(scene_id, t_err, r_err))
        mapping["constant"].append(None)

        for half_width in noise_half_widths_m:
            for i, fraction in enumerate(noise_fractions):
                seed = _seed(cfg.run.seed, scene_id, half_width, i)
                noisy = with_noise(source, UniformNoise(fraction, half_width, seed))
                noisy_result = evaluate.evaluate_frames(scene, noisy, mean_13, {"marepo": marepo},
                                                        _with_methods(cfg, ["marepo"]), device)
                noise[half_width, fraction].append(noisy_result.metrics("marepo")[0])
        log.info("accuracy: scene %s done (query frames: %d)", scene_id, len(result.frame_names))

    methods = {m: _summarise(metrics[m], mapping[m]) for m in METHODS if metrics[m]}
    manifest = read_manifest(run_storage, "generate") if run_storage.exists(manifest_key("generate")) else None
    training_data = coordinate_quality(run_storage, manifest, cfg.ransac.threshold_px, cfg.ransac.subsample,
                                       scan_centres(cfg))
    return {
        "run": cfg.run.name, "scenes": eval_scenes, "query_scan": query_scan_index("orig"),
        "coordinates": coordinates, "per_scene_epochs": epochs, "methods": methods, "training_data": training_data,
        "noise": [{"half_width_m": h, "model": "marepo",
                   "rows": [{"fraction": f, **_summarise(noise[h, f], [None] * len(noise[h, f]))}
                            for f in noise_fractions]} for h in noise_half_widths_m],
        "query_coordinates": _mean_errors(query_errors) if query_errors else None,
    }


def _mean_errors(per_scene: list[dict]) -> dict:
    """Per-scene :func:`query_coordinate_error` entries and their means over scenes."""
    known = [e["within_px_depth_error_m"] for e in per_scene if e["within_px_depth_error_m"] is not None]
    return {"scenes": per_scene, "average": {
        "median_m": float(np.mean([e["median_m"] for e in per_scene])),
        "within": {k: float(np.mean([e["within"][k] for e in per_scene])) for k in per_scene[0]["within"]},
        "within_px": float(np.mean([e["within_px"] for e in per_scene])),
        "within_px_depth_error_m": float(np.mean(known)) if len(known) == len(per_scene) else None}}


def _cm_deg(entry: dict) -> str:
    return f"{entry['median_t_m'] * 100:.1f} / {entry['median_r_deg']:.2f}"


def _range_m(lo: float, hi: float | None) -> str:
    return f">= {lo:g} m" if hi is None else f"{lo:g}-{hi:g} m"


def _number(value: float | None, fmt: str) -> str:
    return "-" if value is None else format(value, fmt)


def markdown(report: dict) -> str:
    """Three tables: median cm / deg per scene and averaged; thresholds, fps and mapping time (means
    over scenes); marepo under coordinate noise."""
    scenes, methods = report["scenes"], report["methods"]
    names = DEPTH_METHODS if report.get("coordinates") == "depth" else METHODS
    lines = [f"Median error, translation (cm) / rotation (deg), query scan of each held-out scene "
             f"({len(scenes)} scenes):", "",
             "| method | " + " | ".join(scenes) + " | Avg. |", "|" + "---|" * (len(scenes) + 2)]
    for m, result in methods.items():
        per = {s["scene"]: s for s in result["scenes"]}
        cells = [_cm_deg(per[s]) if s in per else "-" for s in scenes]
        lines.append(f"| {names[m]} | " + " | ".join(cells) + f" | {_cm_deg(result['average'])} |")
    lines += ["", "Frames within thresholds (%), fps and mapping time (s), means over scenes:", "",
              "| method | " + " | ".join(f"{n.replace('cm5deg', ' cm')} / 5°" for n in TABLE_THRESHOLDS) +
              " | fps | mapping (s) |", "|" + "---|" * (len(TABLE_THRESHOLDS) + 3)]
    for m, result in methods.items():
        avg = result["average"]
        lines.append(f"| {names[m]} | " + " | ".join(f"{avg['pct'][n]:.1f}" for n in TABLE_THRESHOLDS) +
                     f" | {_number(avg['fps'], '.1f')} | {_number(avg['mapping_s'], '.0f')} |")
    for noise in report["noise"]:
        lines += ["", f"marepo under uniform noise of ±{noise['half_width_m'] * 100:.0f} cm on a fraction of the "
                  "scene coordinates (means over scenes):", "",
                  "| noisy coordinates | median cm / deg | " + " | ".join(f"{n.replace('cm5deg', ' cm')} / 5°"
                                                                   for n in TABLE_THRESHOLDS) + " |",
                  "|" + "---|" * (len(TABLE_THRESHOLDS) + 2)]
        for row in noise["rows"]:
            avg = row["average"]
            lines.append(f"| {row['fraction'] * 100:.0f}% | {_cm_deg(avg)} | " +
                         " | ".join(f"{avg['pct'][n]:.1f}" for n in TABLE_THRESHOLDS) + " |")
    query = report.get("query_coordinates")
    if query:
        edges = list(query["average"]["within"])
        lines += ["", "The heads' scene coordinates on the query scans against the true ones (rendered depth); "
                  "'reproject' = within the RANSAC threshold under the true pose, with those cells' median "
                  "depth error:", "",
                  "| scene | cells | median 3D error (cm) | " + " | ".join(f"within {float(e) * 100:.0f} cm"
                                                                      for e in edges) +
                  " | reproject | their depth error (cm) |", "|" + "---|" * (len(edges) + 5)]
        for e in [*query["scenes"], {"scene": "Avg.", "cells": None, **query["average"]}]:
            depth_cm = e["within_px_depth_error_m"] * 100 if e["within_px_depth_error_m"] is not None else None
            lines.append(f"| {e['scene']} | {_number(e['cells'], 'd')} | {e['median_m'] * 100:.1f} | " +
                         " | ".join(f"{e['within'][k] * 100:.1f} %" for k in edges) +
                         f" | {e['within_px'] * 100:.1f} % | {_number(depth_cm, '.1f')} |")
    data = report.get("training_data")
    if data:
        lines += ["", f"Training samples' scene coordinates under their true pose: median {data['median'] * 100:.1f} % "
                  f"of valid cells within {data['threshold_px']:g} px (10th-90th percentile "
                  f"{data['p10'] * 100:.1f}-{data['p90'] * 100:.1f} %; originals {data['originals_median'] * 100:.1f} %; "
                  f"{data['samples']} samples of {data['objects']} shard objects)."]
        if data.get("by_view_distance"):
            lines += ["", "By distance from the sample's camera to the nearest camera of its head's mapping scan:", "",
                      "| distance | samples | median share within threshold |", "|---|---|---|"]
            lines += [f"| {_range_m(b['from_m'], b['to_m'])} | {b['samples']} | {b['median'] * 100:.1f} % |"
                      for b in data["by_view_distance"]]
    return "\n".join(lines) + "\n"


def _half_widths(text: str) -> tuple[float, ...]:
    try:
        widths = tuple(float(h) for h in text.split(","))
    except ValueError:
        widths = ()
    if not widths or min(widths) < 0:
        raise argparse.ArgumentTypeError(f"expected comma-separated half-widths >= 0 in metres, e.g. 0.1,0.5; got {text!r}")
    return widths


def main(argv: list[str] | None = None) -> int:
    from marepo.logs import setup_logging
    from orchestration.pipeline import run_pipeline
    from pipelines.config import load_config
    from pipelines.store.storage import Storage

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("config", help="preset name (configs/<name>.yaml) or YAML path")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--storage", help="root of all runs (overrides run.storage)")
    parser.add_argument("--no-pipeline", action="store_true", help="use the run folder as it is")
    parser.add_argument("--per-scene-epochs", type=int, default=0,
                        help="epochs of the from-scratch per-scene regressor (default: regressor.optim.epochs)")
    parser.add_argument("--noise-m", type=_half_widths, default=NOISE_HALF_WIDTHS_M,
                        help="comma-separated noise half-widths in metres, one table each (default 0.1,0.5)")
    parser.add_argument("--coordinates", choices=["head", "depth"], default="head",
                        help="depth: the upper bound, every method on true coordinates from the rendered depth, "
                             "in the run folder <run.name>-depth (generate from depth + train; no map stage)")
    parser.add_argument("--true-regressor", metavar="RUN",
                        help="also localise from the heads' coordinates with the regressor of run folder RUN "
                             "(same storage), one trained on true coordinates, e.g. <run.name>-depth")
    parser.add_argument("--out", default=str(REPO / "bench_out" / "accuracy.json"))
    args = parser.parse_args(argv)
    setup_logging()
    cfg = load_config(args.config, args.overrides)
    if args.storage:
        cfg.run.storage = args.storage
    if args.coordinates == "depth":
        cfg.run.name = f"{cfg.run.name}-depth"
    t0 = time.monotonic()
    if args.no_pipeline:
        pass
    elif args.coordinates == "depth":
        from orchestration.executor import run_generate_from_depth
        from orchestration.train_runner import run_train
        print(run_generate_from_depth(cfg))
        print(run_train(cfg))
    else:
        result = run_pipeline(cfg)
        print(result.summary())
        if not result.ok:
            print("error: the pipeline did not complete; rerun to continue", file=sys.stderr)
            return 1
    pipeline_s = time.monotonic() - t0
    run_storage = Storage.from_uri(cfg.run.storage).child(cfg.run.name)
    true_regressor = None
    if args.true_regressor:
        key = evaluate.regressor_key(cfg.train.name)
        true_regressor = load_marepo_regressor(_load(Storage.from_uri(cfg.run.storage).child(args.true_regressor), key))
    report = run_accuracy(cfg, run_storage, args.per_scene_epochs or None,
                          args.noise_m,
                          coordinates=args.coordinates, true_regressor=true_regressor)
    report["meta"] = {"command": " ".join([Path(sys.argv[0]).name, *(argv if argv is not None else sys.argv[1:])]),
                      "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, torch {torch.__version__}",
                      "pipeline_s": pipeline_s, "benchmark_s": time.monotonic() - t0 - pipeline_s}
    table = markdown(report)
    print(table)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2) + "\n")
    out.with_suffix(".md").write_text(table)
    print(f"wrote {out} and {out.with_suffix('.md')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
