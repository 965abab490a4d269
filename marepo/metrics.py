"""Pose-error metrics shared by every stage (ACE + RANSAC, marepo, marepo_S, baselines).

Errors are computed on camera-to-world poses (OpenCV axes, see :mod:`marepo.geometry`):

* translation error = distance between estimated and true camera centres, in metres;
* rotation error = angle of ``R_est R_gt^T`` in degrees.

Thresholds are strict (``err < threshold``), as in the reference evaluation. Scene-level numbers are
per-scene medians and percentages, and dataset-level numbers are their **mean over scenes** (not pooled
over frames), as marepo's log aggregation does. The median is ``numpy.median``. The Map-free
leaderboard's own numbers (VCRE, pooled precision and AUC) are in :mod:`marepo.mapfree_metrics`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from marepo.geometry import rotation_angle_deg

# (name, metres, degrees); the paper's tables report the first three.
THRESHOLDS: tuple[tuple[str, float, float], ...] = (
    ("5cm5deg", 0.05, 5.0),
    ("10cm5deg", 0.10, 5.0),
    ("50cm5deg", 0.50, 5.0),
    ("25cm2deg", 0.25, 2.0),
    ("2cm2deg", 0.02, 2.0),
    ("1cm1deg", 0.01, 1.0),
    ("5m10deg", 5.0, 10.0),
)


def pose_errors(pose_est_c2w_n44: np.ndarray, pose_gt_c2w_n44: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame ``(t_err_m_n, r_err_deg_n)`` of estimated vs true c2w poses ``(N, 4, 4)``."""
    est = np.asarray(pose_est_c2w_n44, dtype=np.float64)
    gt = np.asarray(pose_gt_c2w_n44, dtype=np.float64)
    if est.shape != gt.shape or est.shape[-2:] != (4, 4):
        raise ValueError(f"pose_errors: expected two (N, 4, 4) arrays, got {est.shape} and {gt.shape}")
    t_err = np.linalg.norm(est[..., :3, 3] - gt[..., :3, 3], axis=-1)
    r_err = rotation_angle_deg(est[..., :3, :3], gt[..., :3, :3])
    # A failed estimate (NaN pose) counts as an infinitely wrong one, never as a missing frame.
    t_err = np.where(np.isfinite(t_err), t_err, np.inf)
    r_err = np.where(np.isfinite(r_err), r_err, 180.0)
    return t_err, r_err


@dataclass
class SceneMetrics:
    """Metrics of one scene's query frames."""

    scene: str
    n_frames: int
    median_t_m: float
    median_r_deg: float
    mean_t_m: float
    mean_r_deg: float
    pct: dict[str, float]  # threshold name -> percentage of frames within it
    fps: float | None = None

    def to_dict(self) -> dict:
        return {
            "scene": self.scene, "n_frames": self.n_frames,
            "median_t_m": self.median_t_m, "median_r_deg": self.median_r_deg,
            "mean_t_m": self.mean_t_m, "mean_r_deg": self.mean_r_deg,
            "pct": dict(self.pct), "fps": self.fps,
        }


def scene_metrics(scene: str, t_err_m: np.ndarray, r_err_deg: np.ndarray, fps: float | None = None) -> SceneMetrics:
    t = np.asarray(t_err_m, dtype=np.float64)
    r = np.asarray(r_err_deg, dtype=np.float64)
    if t.size == 0 or t.shape != r.shape:
        raise ValueError(f"scene_metrics({scene}): need equal, non-empty error arrays, got {t.shape}, {r.shape}")
    pct = {name: float(100.0 * np.mean((t < tm) & (r < rd))) for name, tm, rd in THRESHOLDS}
    finite_t = t[np.isfinite(t)]
    return SceneMetrics(
        scene=scene, n_frames=int(t.size),
        median_t_m=float(np.median(t)), median_r_deg=float(np.median(r)),
        mean_t_m=float(finite_t.mean()) if finite_t.size else float("inf"), mean_r_deg=float(r.mean()),
        pct=pct, fps=fps,
    )


def average_over_scenes(scenes: list[SceneMetrics]) -> dict:
    """Dataset summary: mean over scenes of the per-scene medians and percentages."""
    if not scenes:
        raise ValueError("average_over_scenes: no scenes")
    fps = [s.fps for s in scenes if s.fps is not None]
    return {
        "n_scenes": len(scenes),
        "n_frames": int(sum(s.n_frames for s in scenes)),
        "median_t_m": float(np.mean([s.median_t_m for s in scenes])),
        "median_r_deg": float(np.mean([s.median_r_deg for s in scenes])),
        "pct": {name: float(np.mean([s.pct[name] for s in scenes])) for name, _, _ in THRESHOLDS},
        "fps": float(np.mean(fps)) if fps else None,
    }
