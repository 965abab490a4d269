"""Analyses of a run's scene coordinates: how well the training samples fit their own pose
(:func:`coordinate_quality`) and how far a head's query-scan coordinates lie from the true ones
(:func:`query_coordinate_error`). The accuracy benchmark (``benchmarks/accuracy.py``) reports both
beside its pose tables (docs/benchmarks/accuracy.md)."""

from __future__ import annotations

import numpy as np
import torch

from marepo.ace.quality import reprojection_inlier_ratio, reprojection_inliers
from pipelines.stages import evaluate
from pipelines.stages.generate import nearest_camera_distance_m
from pipelines.store.shards import decode_batch

COORDINATE_ERROR_EDGES_M = (0.10, 0.50)  # heads' 3D errors on the query scans, at the paper's noise magnitudes
VIEW_DISTANCE_EDGES_M = (0.5, 1.0, 2.0)  # training data's coordinate quality by distance to the mapping scan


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
