"""Batched perspective-three-point (P3P) poses in NumPy: all samples of a RANSAC block at once.

Grunert's quartic, in the notation of Haralick et al. (IJCV 1994, "Review and analysis of solutions
of the three point perspective pose estimation problem"): world points ``P1, P2, P3`` are seen along
unit bearings ``j1, j2, j3`` at unknown distances ``s1, s2 = u s1, s3 = v s1``; the three laws of
cosines reduce to a quartic in ``v``, solved in closed form (Ferrari) and polished by Newton steps.
Each positive real root gives the camera-frame points, and the world-to-camera transform follows
from the two triangles' orthonormal frames (exact for three points).

Why not ``cv2.solvePnP(SOLVEPNP_P3P)`` per sample: RANSAC solves hundreds of samples per frame, and
a call per sample costs far more in Python overhead than its arithmetic (docs/benchmarks/ace.md).

Conventions: world-to-camera poses ``x_cam = R_w2c @ x_world + t_w2c``, OpenCV camera axes
(x right, y down, z forward).
"""

from __future__ import annotations

import numpy as np

_OMEGA = np.exp(2j * np.pi / 3)  # the cube roots of unity are 1, w, w^2


def bearings(uv_n2: np.ndarray, K_33: np.ndarray) -> np.ndarray:
    """Unit viewing rays ``[n, 3]`` in the camera frame of pixels ``uv_n2`` under intrinsics ``K_33``."""
    rays_n3 = np.concatenate([uv_n2, np.ones_like(uv_n2[:, :1])], axis=1) @ np.linalg.inv(K_33).T
    return rays_n3 / np.linalg.norm(rays_n3, axis=1, keepdims=True)


def quartic_roots(coeffs_m5: np.ndarray) -> np.ndarray:
    """Complex roots ``[m, 4]`` of ``c4 x^4 + c3 x^3 + c2 x^2 + c1 x + c0`` (rows ``[c4, ..., c0]``), by
    Ferrari's method on the depressed quartic. Rows with ``c4 = 0`` or non-finite values give NaNs."""
    c = coeffs_m5.astype(np.complex128)
    with np.errstate(all="ignore"):
        a, b, cc, d = (c[:, i] / c[:, 0] for i in range(1, 5))
        # x = y - a/4:  y^4 + p y^2 + q y + r = 0
        p = b - 3 * a * a / 8
        q = cc - a * b / 2 + a ** 3 / 8
        r = d - a * cc / 4 + a * a * b / 16 - 3 * a ** 4 / 256
        # A root m != 0 of the resolvent m^3 + p m^2 + (p^2/4 - r) m - q^2/8 splits the quartic into two
        # quadratics; by Cardano on its depressed form t^3 + P t + Q (m = t - p/3).
        B, C = p, p * p / 4 - r
        P = C - B * B / 3
        Q = 2 * B ** 3 / 27 - B * C / 3 - q * q / 8
        s = np.sqrt(Q * Q / 4 + P ** 3 / 27)
        u = np.where(np.abs(-Q / 2 + s) >= np.abs(-Q / 2 - s), -Q / 2 + s, -Q / 2 - s)  # the stabler sign
        cube = u ** (1 / 3)
        ms = []
        for k in range(3):
            ck = cube * _OMEGA ** k
            ms.append(np.where(ck != 0, ck - P / (3 * ck), 0) - B / 3)
        ms_m3 = np.stack(ms, axis=1)
        m = ms_m3[np.arange(len(ms_m3)), np.argmax(np.abs(ms_m3), axis=1)]  # largest |m|: best conditioned
        root_2m = np.sqrt(2 * m)
        roots = []
        for s1 in (1, -1):
            disc = np.sqrt(-(2 * p + 2 * m + s1 * np.sqrt(2) * q / np.sqrt(m)))
            for s2 in (1, -1):
                roots.append((s1 * root_2m + s2 * disc) / 2 - a / 4)
    return np.stack(roots, axis=1)


def real_roots(coeffs_m5: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Real roots ``[m, 4]`` of the quartics and which of them are real (``[m, 4]`` bool); two Newton
    steps recover the digits the closed form loses on nearly repeated roots."""
    roots_m4 = quartic_roots(coeffs_m5)
    x = roots_m4.real.copy()
    real = np.abs(roots_m4.imag) <= 1e-6 * np.maximum(1.0, np.abs(x))
    c = coeffs_m5[:, :, None]
    with np.errstate(all="ignore"):
        for _ in range(2):
            f = (((c[:, 0] * x + c[:, 1]) * x + c[:, 2]) * x + c[:, 3]) * x + c[:, 4]
            df = ((4 * c[:, 0] * x + 3 * c[:, 1]) * x + 2 * c[:, 2]) * x + c[:, 3]
            x = x - np.where(np.abs(df) > 1e-300, f / df, 0.0)
    return x, real & np.isfinite(x)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    # np.cross spends most of its time moving axes around on arrays this small.
    a0, a1, a2, b0, b1, b2 = a[..., 0], a[..., 1], a[..., 2], b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def _triangle_frames(p1: np.ndarray, p2: np.ndarray, p3: np.ndarray) -> np.ndarray:
    """Orthonormal frames ``[..., 3, 3]`` (columns e1, e2, e3) of triangles ``p1 p2 p3`` (``[..., 3]``)."""
    e1 = p2 - p1
    e1 = e1 / np.linalg.norm(e1, axis=-1, keepdims=True)
    e3 = _cross(e1, p3 - p1)
    e3 = e3 / np.linalg.norm(e3, axis=-1, keepdims=True)
    return np.stack([e1, _cross(e3, e1), e3], axis=-1)


def p3p_w2c(X_m33: np.ndarray, f_m33: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every P3P solution of ``m`` samples: world points ``X_m33[i, k]`` seen along the unit bearings
    ``f_m33[i, k]`` (camera frame, k = 0..2). Returns w2c rotations ``R_m433``, translations ``t_m43``
    and ``valid_m4``: up to four solutions per sample, none for a degenerate sample (repeated or
    collinear points)."""
    if X_m33.ndim != 3 or X_m33.shape[1:] != (3, 3) or f_m33.shape != X_m33.shape:
        raise ValueError(f"p3p_w2c: expected X_m33 and f_m33 of shape (m, 3, 3), got {X_m33.shape}, {f_m33.shape}")
    P1, P2, P3 = X_m33[:, 0], X_m33[:, 1], X_m33[:, 2]
    j1, j2, j3 = f_m33[:, 0], f_m33[:, 1], f_m33[:, 2]
    ca, cb, cg = (j2 * j3).sum(1), (j1 * j3).sum(1), (j1 * j2).sum(1)  # cos alpha, beta, gamma
    a2, b2, c2 = ((P2 - P3) ** 2).sum(1), ((P1 - P3) ** 2).sum(1), ((P1 - P2) ** 2).sum(1)
    with np.errstate(all="ignore"):
        amc, apc = (a2 - c2) / b2, (a2 + c2) / b2
        coeffs_m5 = np.stack([
            (amc - 1) ** 2 - 4 * c2 / b2 * ca ** 2,
            4 * (amc * (1 - amc) * cb - (1 - apc) * ca * cg + 2 * c2 / b2 * ca ** 2 * cb),
            2 * (amc ** 2 - 1 + 2 * amc ** 2 * cb ** 2 + 2 * (b2 - c2) / b2 * ca ** 2
                 - 4 * apc * ca * cb * cg + 2 * (b2 - a2) / b2 * cg ** 2),
            4 * (-amc * (1 + amc) * cb + 2 * a2 / b2 * cg ** 2 * cb - (1 - apc) * ca * cg),
            (1 + amc) ** 2 - 4 * a2 / b2 * cg ** 2], axis=1)
        v_m4, valid_m4 = real_roots(coeffs_m5)
        amc, ca, cb, cg = amc[:, None], ca[:, None], cb[:, None], cg[:, None]
        u_m4 = ((amc - 1) * v_m4 ** 2 - 2 * amc * cb * v_m4 + 1 + amc) / (2 * (cg - v_m4 * ca))
        s1_m4 = np.sqrt(b2[:, None] / (1 + v_m4 ** 2 - 2 * v_m4 * cb))
        valid_m4 &= np.isfinite(s1_m4) & np.isfinite(u_m4) & (u_m4 > 0) & (v_m4 > 0)  # points in front
        Q1 = s1_m4[..., None] * j1[:, None]
        Q2 = (s1_m4 * u_m4)[..., None] * j2[:, None]
        Q3 = (s1_m4 * v_m4)[..., None] * j3[:, None]
        # R maps the world triangle's frame onto the camera triangle's: R F_world = F_cam. The products
        # stack a sample's 4 solutions as one (12, 3) matrix: one small GEMM per sample, not four.
        m = len(P1)
        F_cam_m433 = _triangle_frames(Q1, Q2, Q3)
        R_m433 = np.matmul(F_cam_m433.reshape(m, 12, 3), np.swapaxes(_triangle_frames(P1, P2, P3), -1, -2))
        R_m433 = R_m433.reshape(m, 4, 3, 3)
        t_m43 = Q1 - np.matmul(R_m433.reshape(m, 12, 3), P1[:, :, None]).reshape(m, 4, 3)
    valid_m4 &= np.isfinite(R_m433).all(axis=(-1, -2)) & np.isfinite(t_m43).all(axis=-1)
    return R_m433, t_m43, valid_m4
