"""Pose from a scene-coordinate map with DSAC*'s RANSAC semantics (spec §1.8), in Python + OpenCV.

1. Hypotheses: 4 random cells (uniform, repeats possible) -> ``cv2.solvePnP(P3P)``; a hypothesis is
   kept only if all 4 points reproject within the inlier threshold (retry up to ``max_tries``).
2. Reprojection errors of every cell under every hypothesis at once (L2 px, clamped at
   ``max_pixel_error``; points behind the camera get the clamp value).
3. Soft inlier score ``alpha/N * sum(1 - sigmoid(beta (e - tau)))``; the best hypothesis wins (argmax).
4. Refinement: refit on the inliers with ``solvePnP(ITERATIVE)`` warm-started from the current pose,
   up to ``max_refine_steps`` times, until the inlier count stops growing.

Cell ``(i, j)`` is pixel ``(8j+4, 8i+4)``. The result is a camera-to-world pose.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from marepo.geometry import ACE_SUBSAMPLE, cell_centres_uv, invert_pose, make_pose


@dataclass
class RansacConfig:
    """DSAC* defaults: 64 hypotheses, tau 10 px, beta 5/tau, alpha 100, errors clamped at 100 px."""

    hypotheses: int = 64
    threshold_px: float = 10.0
    inlier_beta: float = 0.5
    inlier_alpha: float = 100.0
    max_pixel_error: float = 100.0
    max_refine_steps: int = 100
    # Per hypothesis, as DSAC*. A map with almost no consistent cells (an untrained head) costs up to
    # hypotheses * max_tries P3P solves, so small presets lower it.
    max_tries: int = 1_000_000
    subsample: int = ACE_SUBSAMPLE
    seed: int = 0

    def validate(self) -> None:
        for name in ("hypotheses", "max_tries", "subsample"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: expected >= 1, got {getattr(self, name)}")
        if self.threshold_px <= 0 or self.max_pixel_error < self.threshold_px:
            raise ValueError(f"threshold_px/max_pixel_error: expected 0 < threshold_px <= max_pixel_error, "
                             f"got {self.threshold_px}, {self.max_pixel_error}")


def _reprojection_errors(R_k33: np.ndarray, t_k3: np.ndarray, X_n3: np.ndarray, uv_n2: np.ndarray,
                         K_33: np.ndarray, max_error: float) -> np.ndarray:
    """L2 pixel errors ``[k, n]`` of world points under w2c poses ``(R, t)``, clamped at ``max_error``."""
    # u, v, z rows for all hypotheses as three GEMMs: homogeneous points [n, 4] against K [R | t].
    P_k34 = K_33[None] @ np.concatenate([R_k33, t_k3[:, :, None]], axis=2)
    Xh_4n = np.concatenate([X_n3, np.ones((X_n3.shape[0], 1))], axis=1).T
    z_kn = P_k34[:, 2] @ Xh_4n
    front = z_kn > 1e-6
    safe_z = np.where(front, z_kn, 1.0)
    du = (P_k34[:, 0] @ Xh_4n) / safe_z - uv_n2[None, :, 0]
    dv = (P_k34[:, 1] @ Xh_4n) / safe_z - uv_n2[None, :, 1]
    err = np.sqrt(du * du + dv * dv)
    return np.minimum(np.where(front, err, max_error), max_error)


def _passes_check(rvec: np.ndarray, tvec: np.ndarray, X_43: np.ndarray, uv_42: np.ndarray, K_33: np.ndarray,
                  threshold: float) -> bool:
    """DSAC*'s self-check: all 4 sample points in front of the camera and within the threshold."""
    p_43 = (X_43 @ cv2.Rodrigues(rvec)[0].T + tvec.reshape(1, 3)) @ K_33.T
    if p_43[:, 2].min() <= 1e-6:
        return False
    d_42 = p_43[:, :2] / p_43[:, 2:] - uv_42
    return bool((d_42 * d_42).sum(axis=1).max() < threshold * threshold)


def _pose_rt(rvec: np.ndarray, tvec: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return cv2.Rodrigues(rvec)[0], tvec.reshape(3)


def _sample_hypotheses(X_n3: np.ndarray, uv_n2: np.ndarray, K_33: np.ndarray, cfg: RansacConfig,
                       rng: np.random.Generator) -> list[tuple[np.ndarray, np.ndarray]]:
    n = X_n3.shape[0]
    hyps: list[tuple[np.ndarray, np.ndarray]] = []
    chunk = 256  # random indices are drawn in blocks; the sequence is the same as one draw at a time
    for _ in range(cfg.hypotheses):
        tries = 0
        while tries < cfg.max_tries:
            block = rng.integers(0, n, size=(min(chunk, cfg.max_tries - tries), 4))
            found = None
            for idx in block:
                tries += 1
                ok, rvec, tvec = cv2.solvePnP(X_n3[idx], uv_n2[idx], K_33, None, flags=cv2.SOLVEPNP_P3P)
                if not ok:
                    continue
                if _passes_check(rvec, tvec, X_n3[idx], uv_n2[idx], K_33, cfg.threshold_px):
                    found = (rvec, tvec)
                    break
            if found is not None:
                hyps.append(found)
                break
    return hyps


def relocalize(sc_3hw, K_33, cfg: RansacConfig | None = None) -> tuple[np.ndarray, int]:
    """Camera pose ``pose_c2w_44`` (float64) and the inlier count from scene coordinates ``[3, h, w]``.

    ``K_33`` are the intrinsics of the image the map was computed from (cell ``(i, j)`` = pixel
    ``(8j+4, 8i+4)``). Cells with non-finite coordinates are ignored. If no hypothesis passes the
    4-point check, the pose is all NaN and the inlier count 0 (metrics count that as a failure).
    """
    cfg = cfg or RansacConfig()
    sc = sc_3hw.detach().cpu().double().numpy() if isinstance(sc_3hw, torch.Tensor) else np.asarray(sc_3hw, np.float64)
    K = np.asarray(K_33, dtype=np.float64)
    if sc.ndim != 3 or sc.shape[0] != 3:
        raise ValueError(f"relocalize: expected sc_3hw of shape (3, h, w), got {sc.shape}")
    if K.shape != (3, 3):
        raise ValueError(f"relocalize: expected K_33 of shape (3, 3), got {K.shape}")
    _, h, w = sc.shape
    X_n3 = sc.reshape(3, -1).T
    uv_n2 = cell_centres_uv(h, w, cfg.subsample).reshape(-1, 2)
    finite = np.all(np.isfinite(X_n3), axis=1)
    X_n3, uv_n2 = np.ascontiguousarray(X_n3[finite]), np.ascontiguousarray(uv_n2[finite])
    failed = np.full((4, 4), np.nan), 0
    if X_n3.shape[0] < 4:
        return failed
    rng = np.random.default_rng(cfg.seed)
    hyps = _sample_hypotheses(X_n3, uv_n2, K, cfg, rng)
    if not hyps:
        return failed
    R_k33 = np.stack([_pose_rt(r, t)[0] for r, t in hyps])
    t_k3 = np.stack([_pose_rt(r, t)[1] for r, t in hyps])
    err_kn = _reprojection_errors(R_k33, t_k3, X_n3, uv_n2, K, cfg.max_pixel_error)
    # 1 - sigmoid(x) = (1 - tanh(x / 2)) / 2, without overflow for large errors.
    soft_inliers_kn = 0.5 * (1.0 - np.tanh(0.5 * cfg.inlier_beta * (err_kn - cfg.threshold_px)))
    scores_k = soft_inliers_kn.sum(axis=1) * cfg.inlier_alpha / X_n3.shape[0]
    best = int(np.argmax(scores_k))
    rvec, tvec = hyps[best]
    err_n = err_kn[best]
    prev_inliers = 0
    for _ in range(cfg.max_refine_steps):
        inliers = err_n < cfg.threshold_px
        n_inl = int(inliers.sum())
        if n_inl <= prev_inliers or n_inl < 4:
            break
        prev_inliers = n_inl
        ok, rvec_new, tvec_new = cv2.solvePnP(X_n3[inliers], uv_n2[inliers], K, None, rvec.copy(), tvec.copy(),
                                              useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
        if not ok:
            break
        rvec, tvec = rvec_new, tvec_new
        R, t = _pose_rt(rvec, tvec)
        err_n = _reprojection_errors(R[None], t[None], X_n3, uv_n2, K, cfg.max_pixel_error)[0]
    R, t = _pose_rt(rvec, tvec)
    return invert_pose(make_pose(R, t)), int((err_n < cfg.threshold_px).sum())
