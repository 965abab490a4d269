"""The Map-free leaderboard's numbers, as its public evaluation defines them.

Every definition below is the benchmark's (Map-free Relocalization, Arnold et al., ECCV 2022, and its
evaluation code), computed on the **stored** query cameras (portrait 540 x 720 for Map-free: estimates
made on turned frames are turned back first, :func:`marepo.image.native_pose`):

* **VCRE** (virtual correspondence reprojection error): a fixed grid of 196 virtual points in the
  ground-truth camera (x in {-0.9, -0.6, ..., 0.9} m, y in {-0.45, -0.15, 0.15, 0.45} m, z in
  {1.8, 2.1, ..., 3.6} m) is projected with the ground-truth and with the estimated pose, both with
  the frame's ``K`` at the stored resolution ``W x H``; each projection is clipped to ``u in [0, W]``,
  ``v in [0, H]`` (no special case for points behind the estimated camera: the clip bounds their
  error); VCRE is the mean L2 distance of the two projections, correct below 90 px.
* **Pose error** correct below 25 cm and 5 deg (:func:`marepo.metrics.pose_errors`).
* **Precision and AUC** pool the scored frames of all scenes. ``F`` counts the scored frames without
  an estimate (no line in the submission, or a non-finite pose), ``N`` those with one.
  ``precision = correct / (N + F)``. AUC: frames sorted by confidence, descending; frames of equal
  confidence form one group; at each group's end (rank ``k``, 1-based, among the N) the precision of
  the first ``k`` frames times the recall step, recall ``k / (N + F)``, is summed.
* **Medians**: per scene, the median of each error over its frames with estimates; the reported number
  is the mean of those medians over the scenes that have estimates.
* **Estimates for % of frames**: ``100 N / (N + F)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from marepo.metrics import pose_errors

VCRE_THRESHOLD_PX = 90.0
POSE_THRESHOLD = (0.25, 5.0)  # metres, degrees
# The leaderboard's metric names (the keys of its JSON result), in its order.
AVG_MEDIAN_T = "Average Median Translation Error"
AVG_MEDIAN_R = "Average Median Rotation Error"
AVG_MEDIAN_VCRE = "Average Median Reprojection Error"
POSE_PRECISION = "Precision @ Pose Error < (25.0cm, 5deg)"
POSE_AUC = "AUC @ Pose Error < (25.0cm, 5deg)"
VCRE_PRECISION = "Precision @ VCRE < 90px"
VCRE_AUC = "AUC @ VCRE < 90px"
ESTIMATES_PCT = "Estimates for % of frames"
METRIC_NAMES = (AVG_MEDIAN_T, AVG_MEDIAN_R, AVG_MEDIAN_VCRE, POSE_PRECISION, POSE_AUC, VCRE_PRECISION, VCRE_AUC,
                ESTIMATES_PCT)

_GRID_X = np.linspace(-0.9, 0.9, 7)
_GRID_Y = np.array([-0.45, -0.15, 0.15, 0.45])
_GRID_Z = np.linspace(1.8, 3.6, 7)
VIRTUAL_POINTS_N3 = np.stack(np.meshgrid(_GRID_X, _GRID_Y, _GRID_Z, indexing="ij"), axis=-1).reshape(-1, 3)


def _project_clipped(X_cam_n3: np.ndarray, K_33: np.ndarray, width: int, height: int) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (X_cam_n3 @ K_33.T)[:, :2] / X_cam_n3[:, 2:]
    return np.stack([np.clip(uv[:, 0], 0.0, width), np.clip(uv[:, 1], 0.0, height)], axis=1)


def vcre_px(pose_est_c2w_n44: np.ndarray, pose_gt_c2w_n44: np.ndarray, K_n33: np.ndarray,
            size_n2: np.ndarray) -> np.ndarray:
    """Per-frame VCRE in pixels (module docstring) of c2w estimates against the ground truth, with each
    frame's stored ``K_n33`` and ``size_n2 = (W, H)``; ``nan`` for a frame without an estimate."""
    est = np.asarray(pose_est_c2w_n44, np.float64)
    gt = np.asarray(pose_gt_c2w_n44, np.float64)
    if est.shape != gt.shape or est.ndim != 3 or est.shape[1:] != (4, 4):
        raise ValueError(f"vcre_px: expected two (N, 4, 4) arrays, got {est.shape} and {gt.shape}")
    K = np.broadcast_to(np.asarray(K_n33, np.float64), (len(est), 3, 3))
    size = np.broadcast_to(np.asarray(size_n2, np.float64), (len(est), 2))
    out = np.full(len(est), np.nan)
    for i in range(len(est)):
        if not np.isfinite(est[i]).all():
            continue
        X_w = VIRTUAL_POINTS_N3 @ gt[i, :3, :3].T + gt[i, :3, 3]
        X_est = (X_w - est[i, :3, 3]) @ est[i, :3, :3]  # world -> estimated camera (c2w inverse)
        uv_gt = _project_clipped(VIRTUAL_POINTS_N3, K[i], *size[i])
        uv_est = _project_clipped(X_est, K[i], *size[i])
        out[i] = float(np.linalg.norm(uv_est - uv_gt, axis=1).mean())
    return out


def precision_and_auc(correct_n: np.ndarray, confidence_n: np.ndarray, n_failures: int = 0) -> tuple[float, float]:
    """``(precision, auc)`` of the frames with estimates (``correct_n``, ``confidence_n``) and
    ``n_failures`` scored frames without one (module docstring)."""
    correct = np.asarray(correct_n, bool).reshape(-1)
    confidence = np.asarray(confidence_n, np.float64).reshape(-1)
    if confidence.shape != correct.shape or n_failures < 0:
        raise ValueError(f"precision_and_auc: need equal arrays and n_failures >= 0, got {correct.shape}, "
                         f"{confidence.shape}, {n_failures}")
    total = correct.size + n_failures
    if total == 0:
        raise ValueError("precision_and_auc: no scored frames")
    if correct.size == 0:
        return 0.0, 0.0
    order = np.argsort(-confidence, kind="stable")
    conf_sorted = confidence[order]
    rank_k = np.arange(1, correct.size + 1)
    kept_precision = np.cumsum(correct[order]) / rank_k
    group_end = np.append(conf_sorted[1:] != conf_sorted[:-1], True)
    recall = rank_k[group_end] / total
    auc = float(np.sum(kept_precision[group_end] * np.diff(recall, prepend=0.0)))
    return float(correct.sum() / total), auc


@dataclass
class MapfreeFrames:
    """One scene's scored frames: the errors of those with an estimate and the count of those without."""

    scene: str
    t_err_m: np.ndarray
    r_err_deg: np.ndarray
    vcre_px: np.ndarray
    confidence: np.ndarray
    n_failures: int


def scene_frames(scene: str, pose_est_c2w_n44: np.ndarray, pose_gt_c2w_n44: np.ndarray, K_n33: np.ndarray,
                 size_n2: np.ndarray, confidence_n: np.ndarray) -> MapfreeFrames:
    """A scene's scored frames, stored cameras; a frame whose estimate is not finite is a failure."""
    est = np.asarray(pose_est_c2w_n44, np.float64)
    gt = np.asarray(pose_gt_c2w_n44, np.float64)
    ok = np.isfinite(est).all(axis=(1, 2))
    K = np.broadcast_to(np.asarray(K_n33, np.float64), (len(est), 3, 3))[ok]
    size = np.broadcast_to(np.asarray(size_n2, np.float64), (len(est), 2))[ok]
    t_err, r_err = pose_errors(est[ok], gt[ok])
    return MapfreeFrames(scene, t_err, r_err, vcre_px(est[ok], gt[ok], K, size),
                         np.asarray(confidence_n, np.float64).reshape(-1)[ok], int((~ok).sum()))


def leaderboard(scenes: list[MapfreeFrames]) -> dict[str, float]:
    """The leaderboard's numbers (:data:`METRIC_NAMES`) pooled over ``scenes``; medians are ``nan`` when
    no scene has an estimate."""
    if not scenes:
        raise ValueError("leaderboard: no scenes")
    with_estimates = [s for s in scenes if s.t_err_m.size]

    def avg_median(values) -> float:
        return float(np.mean([np.median(v) for v in values])) if with_estimates else float("nan")

    t_err = np.concatenate([s.t_err_m for s in scenes])
    r_err = np.concatenate([s.r_err_deg for s in scenes])
    vcre = np.concatenate([s.vcre_px for s in scenes])
    confidence = np.concatenate([s.confidence for s in scenes])
    failures = sum(s.n_failures for s in scenes)
    t_max, r_max = POSE_THRESHOLD
    pose_precision, pose_auc = precision_and_auc((t_err < t_max) & (r_err < r_max), confidence, failures)
    vcre_precision, vcre_auc = precision_and_auc(vcre < VCRE_THRESHOLD_PX, confidence, failures)
    return {AVG_MEDIAN_T: avg_median(s.t_err_m for s in with_estimates),
            AVG_MEDIAN_R: avg_median(s.r_err_deg for s in with_estimates),
            AVG_MEDIAN_VCRE: avg_median(s.vcre_px for s in with_estimates),
            POSE_PRECISION: pose_precision, POSE_AUC: pose_auc,
            VCRE_PRECISION: vcre_precision, VCRE_AUC: vcre_auc,
            ESTIMATES_PCT: 100.0 * t_err.size / (t_err.size + failures)}


def leaderboard_table(numbers: dict[str, float]) -> str:
    """The numbers as a two-column markdown table (metres, degrees, pixels; precision and AUC in [0, 1])."""
    lines = ["| metric | value |", "|---|---|"]
    lines += [f"| {name} | {numbers[name]:.4f} |" for name in METRIC_NAMES]
    return "\n".join(lines) + "\n"
