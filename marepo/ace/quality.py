"""Head quality report, computed right after mapping so bad heads are flagged before generation.

* ``inlier_ratio``: over (up to ``max_mapping_frames`` evenly spaced) un-augmented mapping frames, the
  fraction of cells whose predicted scene coordinate reprojects within the RANSAC inlier threshold
  under the ground-truth pose: does the head explain the frames it was trained on?
* relocalisation accuracy on the held-out frames (a slice of the mapping scan never used for
  training; the mapping frames themselves when there is none): median errors in m/deg and the
  percentages within the metrics' thresholds, with RANSAC as at test time.
* ``passed`` / ``problems`` against :class:`QualityThresholds` (0 disables a gate).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from marepo.ace.encoder import Encoder
from marepo.ace.head import Head
from marepo.ace.predict import frame_scene_coordinates
from marepo.ace.ransac import RansacConfig, relocalize
from marepo.device import Precision
from marepo.geometry import cell_centres_uv, invert_pose, project_points
from marepo.image import PreprocessConfig
from marepo.metrics import pose_errors, scene_metrics


@dataclass
class QualityThresholds:
    max_median_t_m: float = 0.0
    max_median_r_deg: float = 0.0
    min_inlier_ratio: float = 0.0


def quality_problems(report: dict, thresholds: QualityThresholds) -> list[str]:
    """Human-readable reasons why ``report`` misses ``thresholds`` (empty: it passes)."""
    problems = []
    if thresholds.max_median_t_m and not report["median_t_m"] <= thresholds.max_median_t_m:
        problems.append(f"median translation error {report['median_t_m']:.3f} m > {thresholds.max_median_t_m} m")
    if thresholds.max_median_r_deg and not report["median_r_deg"] <= thresholds.max_median_r_deg:
        problems.append(f"median rotation error {report['median_r_deg']:.2f} deg > {thresholds.max_median_r_deg} deg")
    if thresholds.min_inlier_ratio and not report["inlier_ratio"] >= thresholds.min_inlier_ratio:
        problems.append(f"inlier ratio {report['inlier_ratio']:.3f} < {thresholds.min_inlier_ratio}")
    return problems


def _evenly_spaced(frames, k: int) -> list:
    if len(frames) <= k:
        return list(frames)
    return [frames[int(i)] for i in np.linspace(0, len(frames) - 1, k).round()]


def reprojection_inliers(sc_3hw: torch.Tensor, K_33: np.ndarray, pose_c2w_44: np.ndarray, threshold_px: float,
                         subsample: int) -> tuple[np.ndarray, np.ndarray]:
    """Per cell, row-major ``(h * w,)``: whether its scene coordinate projects within ``threshold_px`` of
    its cell centre under the camera-to-world ``pose_c2w_44`` (in front of the camera), and its depth
    (camera-frame z) there."""
    _, h, w = sc_3hw.shape
    uv_pred, z = project_points(sc_3hw.reshape(3, -1).T.double().numpy(), invert_pose(pose_c2w_44), K_33)
    err = np.linalg.norm(uv_pred - cell_centres_uv(h, w, subsample).reshape(-1, 2), axis=1)
    return (z > 0) & (err < threshold_px), z


def reprojection_inlier_ratio(sc_3hw: torch.Tensor, K_33: np.ndarray, pose_c2w_44: np.ndarray, threshold_px: float,
                              subsample: int, valid_hw: np.ndarray | None = None) -> float:
    """Fraction of cells whose scene coordinate projects within ``threshold_px`` of its cell centre
    under the camera-to-world ``pose_c2w_44``; over the ``valid_hw`` cells only where given (NaN if none)."""
    inlier_n, _ = reprojection_inliers(sc_3hw, K_33, pose_c2w_44, threshold_px, subsample)
    if valid_hw is None:
        return float(np.mean(inlier_n))
    valid_n = np.asarray(valid_hw, dtype=bool).reshape(-1)
    return float(np.mean(inlier_n[valid_n])) if valid_n.any() else float("nan")


def head_quality(head: Head, encoder: Encoder, mapping_frames, held_out_frames, preprocess_cfg: PreprocessConfig,
                 ransac_cfg: RansacConfig, device: torch.device, thresholds: QualityThresholds | None = None,
                 max_mapping_frames: int = 20, precision: Precision = "fp32") -> dict:
    """The report (plain dict, JSON-ready) of a freshly trained head; frames are dataset Frames.

    ``precision`` is the encoder and head's (the map stage passes the mapping's own). Without held-out
    frames the relocalised frames are the checked mapping frames, whose scene coordinates are computed
    once for both parts of the report.
    """
    head, encoder = head.to(device).eval(), encoder.to(device).eval()
    checked = [(frame, frame_scene_coordinates(encoder, head, frame, preprocess_cfg, device, precision))
               for frame in _evenly_spaced(mapping_frames, max_mapping_frames)]
    ratios = [reprojection_inlier_ratio(sc_3hw, K_33, frame.pose_c2w_44, ransac_cfg.threshold_px, ransac_cfg.subsample)
              for frame, (sc_3hw, K_33) in checked]
    relocalised = checked if not held_out_frames else [
        (frame, frame_scene_coordinates(encoder, head, frame, preprocess_cfg, device, precision))
        for frame in held_out_frames]
    est, gt, inliers = [], [], []
    for frame, (sc_3hw, K_33) in relocalised:
        pose_c2w_44, n_inliers = relocalize(sc_3hw, K_33, ransac_cfg)
        est.append(pose_c2w_44)
        gt.append(frame.pose_c2w_44)
        inliers.append(n_inliers)
    t_err, r_err = pose_errors(np.stack(est), np.stack(gt))
    metrics = scene_metrics("held_out" if held_out_frames else "mapping", t_err, r_err)
    report = {"inlier_ratio": float(np.mean(ratios)), "mapping_frames_checked": len(ratios),
              "relocalised_on": "held_out" if held_out_frames else "mapping", "frames": metrics.n_frames,
              "median_t_m": metrics.median_t_m, "median_r_deg": metrics.median_r_deg, "pct": metrics.pct,
              "mean_ransac_inliers": float(np.mean(inliers))}
    problems = quality_problems(report, thresholds or QualityThresholds())
    report.update(passed=not problems, problems=problems)
    return report
