"""Pose from a scene-coordinate map with DSAC*'s RANSAC semantics (docs/reference.md, 1.4), in NumPy + OpenCV.

1. Hypotheses: 4 random cells (uniform, repeats possible) -> P3P on three of them, the solution that
   best reprojects the fourth; a hypothesis is kept only if all 4 points reproject within the inlier
   threshold (retry up to ``max_tries``). Samples are solved in blocks (:mod:`marepo.ace.p3p`).
2. Reprojection errors of every cell under every hypothesis (L2 px, clamped at ``max_pixel_error``;
   points behind the camera get the clamp value), in float32 blocks of hypotheses.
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

from marepo.ace.p3p import bearings, p3p_w2c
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


def _homogeneous(X_n3: np.ndarray, dtype) -> np.ndarray:
    """World points as homogeneous columns ``[4, n]``."""
    return np.concatenate([X_n3.T, np.ones((1, X_n3.shape[0]))], axis=0).astype(dtype)


def _reprojection_errors(R_k33: np.ndarray, t_k3: np.ndarray, Xh_4n: np.ndarray, uv_n2: np.ndarray,
                         K_33: np.ndarray, max_error: float) -> np.ndarray:
    """L2 pixel errors ``[k, n]`` of homogeneous world points ``Xh_4n`` under w2c poses ``(R, t)``,
    clamped at ``max_error``, computed in the dtype of ``Xh_4n`` (``K [R | t]`` formed in float64 first)."""
    k = R_k33.shape[0]
    # Image-plane rows u, v, z of every point under every hypothesis as one GEMM: K [R | t] against
    # homogeneous points; the element-wise steps below work in place (this is RANSAC's hot loop).
    P_k34 = (K_33[None] @ np.concatenate([R_k33, t_k3[:, :, None]], axis=2)).astype(Xh_4n.dtype)
    p_k3n = (P_k34.reshape(3 * k, 4) @ Xh_4n).reshape(k, 3, -1)
    behind_kn = p_k3n[:, 2] <= 1e-6
    with np.errstate(divide="ignore", invalid="ignore"):  # points behind the camera are overwritten below
        inv_z_kn = np.reciprocal(p_k3n[:, 2])
        du_kn = p_k3n[:, 0] * inv_z_kn
        du_kn -= uv_n2[:, 0]
        dv_kn = p_k3n[:, 1] * inv_z_kn
        dv_kn -= uv_n2[:, 1]
        du_kn *= du_kn
        dv_kn *= dv_kn
        du_kn += dv_kn
        err_kn = np.sqrt(du_kn, out=du_kn)
    np.copyto(err_kn, max_error, where=behind_kn)
    return np.minimum(err_kn, max_error, out=err_kn)


# Hypotheses scored per block: a block's [k, n] errors stay in cache through the element-wise steps.
_SCORE_BLOCK = 8


def _soft_inlier_scores(R_k33: np.ndarray, t_k3: np.ndarray, X_n3: np.ndarray, uv_n2: np.ndarray,
                        K_33: np.ndarray, cfg: RansacConfig) -> np.ndarray:
    """DSAC*'s soft inlier score ``alpha/N * sum_n (1 - sigmoid(beta (e_kn - tau)))`` of every hypothesis.

    Errors in float32 (pixel coordinates of a few hundred carry ~1e-4 px of rounding, far below any
    threshold) and in blocks of hypotheses: scoring 64 hypotheses against every cell is RANSAC's
    largest cost, and this is ~3x faster than float64 over the whole [k, n] at once."""
    Xh32_4n, uv32_n2 = _homogeneous(X_n3, np.float32), uv_n2.astype(np.float32)
    scores_k = np.empty(len(R_k33))
    for s in range(0, len(R_k33), _SCORE_BLOCK):
        x_kn = _reprojection_errors(R_k33[s:s + _SCORE_BLOCK], t_k3[s:s + _SCORE_BLOCK], Xh32_4n, uv32_n2, K_33,
                                    cfg.max_pixel_error)
        # 1 - sigmoid(x) = (1 - tanh(x / 2)) / 2, without overflow for large errors.
        x_kn -= cfg.threshold_px
        x_kn *= 0.5 * cfg.inlier_beta
        np.tanh(x_kn, out=x_kn)
        scores_k[s:s + _SCORE_BLOCK] = 0.5 * (X_n3.shape[0] - x_kn.sum(axis=1))  # pairwise: exact enough
    return scores_k * cfg.inlier_alpha / X_n3.shape[0]


def _pose_rt(rvec: np.ndarray, tvec: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return cv2.Rodrigues(rvec)[0], tvec.reshape(3)


def _checked_p3p(X_m43: np.ndarray, f_m43: np.ndarray, uv_m42: np.ndarray, K_33: np.ndarray,
                 threshold: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """P3P on the first three points of each 4-point sample, the solution that best reprojects the
    fourth (as ``cv2.solvePnP(SOLVEPNP_P3P)`` picks it), and DSAC*'s self-check of that pose: all four
    points in front of the camera and within ``threshold`` px. Returns ``passed_m``, ``R_m33``, ``t_m3``."""
    R_m433, t_m43, valid_m4 = p3p_w2c(X_m43[:, :3], f_m43[:, :3])
    m = len(X_m43)
    # The 4 sample points under each of the 4 solutions, in pixels: [m, solution, point, 3]; a sample's
    # solutions stacked as one (12, 3) matrix, and K applied as one flat GEMM (tiny batched ones are slow).
    x_m434 = np.matmul(R_m433.reshape(m, 12, 3), np.swapaxes(X_m43, 1, 2)).reshape(m, 4, 3, 4)
    p_m443 = ((np.swapaxes(x_m434, 2, 3) + t_m43[:, :, None]).reshape(-1, 3) @ K_33.T).reshape(m, 4, 4, 3)
    z_m44 = p_m443[..., 2]
    with np.errstate(all="ignore"):
        d_m442 = p_m443[..., :2] / z_m44[..., None] - uv_m42[:, None]
    err2_m44 = np.where(z_m44 > 1e-6, (d_m442 * d_m442).sum(-1), np.inf)
    fourth_m4 = np.where(valid_m4, err2_m44[..., 3], np.inf)
    best_m = np.argmin(fourth_m4, axis=1)
    rows = np.arange(len(best_m))
    passed_m = valid_m4[rows, best_m] & np.all(err2_m44[rows, best_m] < threshold * threshold, axis=1)
    return passed_m, R_m433[rows, best_m], t_m43[rows, best_m]


def _sample_hypotheses(X_n3: np.ndarray, uv_n2: np.ndarray, K_33: np.ndarray, cfg: RansacConfig,
                       rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """DSAC*'s hypothesis loop over a stream of random 4-point samples, solved a block at a time:
    hypothesis ``k`` is the first sample after hypothesis ``k-1``'s that passes :func:`_checked_p3p`,
    and is given up after ``max_tries`` samples without one. Returns w2c ``R_k33``, ``t_k3``."""
    n, H = X_n3.shape[0], cfg.hypotheses
    Rs, ts = [], []
    resolved, tries = 0, 0  # hypotheses found or given up; samples spent on the current one
    drawn, passed = 0, 0
    block = 4 * H
    while resolved < H:
        size = min(block, (H - resolved) * cfg.max_tries - tries)
        idx_m4 = rng.integers(0, n, size=(size, 4))
        uv_m42 = uv_n2[idx_m4]
        f_m43 = bearings(uv_m42.reshape(-1, 2), K_33).reshape(size, 4, 3)
        ok_m, R_m33, t_m3 = _checked_p3p(X_n3[idx_m4], f_m43, uv_m42, K_33, cfg.threshold_px)
        passes = np.flatnonzero(ok_m)
        drawn, passed = drawn + size, passed + len(passes)
        cursor, next_pass = 0, 0
        while resolved < H:
            budget = cfg.max_tries - tries
            if next_pass < len(passes) and passes[next_pass] - cursor < budget:
                q = passes[next_pass]
                Rs.append(R_m33[q])
                ts.append(t_m3[q])
                cursor, next_pass, tries, resolved = q + 1, next_pass + 1, 0, resolved + 1
            elif size - cursor >= budget:
                cursor, tries, resolved = cursor + budget, 0, resolved + 1
            else:
                tries += size - cursor
                break
        # Size the next block for the hypotheses still missing at the pass rate seen so far.
        block = int(np.clip(1.25 * (H - resolved) * drawn / max(passed, 1), 64, 4096))
    if not Rs:
        return np.zeros((0, 3, 3)), np.zeros((0, 3))
    return np.stack(Rs), np.stack(ts)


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
    R_k33, t_k3 = _sample_hypotheses(X_n3, uv_n2, K, cfg, rng)
    if not len(R_k33):
        return failed
    best = int(np.argmax(_soft_inlier_scores(R_k33, t_k3, X_n3, uv_n2, K, cfg)))
    rvec, tvec = cv2.Rodrigues(R_k33[best])[0], t_k3[best].reshape(3, 1).copy()
    Xh_4n = _homogeneous(X_n3, np.float64)
    err_n = _reprojection_errors(R_k33[best:best + 1], t_k3[best:best + 1], Xh_4n, uv_n2, K, cfg.max_pixel_error)[0]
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
        err_n = _reprojection_errors(R[None], t[None], Xh_4n, uv_n2, K, cfg.max_pixel_error)[0]
    R, t = _pose_rt(rvec, tvec)
    return invert_pose(make_pose(R, t)), int((err_n < cfg.threshold_px).sum())
