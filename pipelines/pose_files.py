"""Pose output files, from camera-to-world estimates (conversions through :mod:`marepo.geometry`).

* Reference format (ACE / marepo test logs): one line per frame
  ``name qw qx qy qz tx ty tz [r_err_deg t_err_m]`` with the pose written **world-to-camera**.
* Map-free submission format: ``frame_path qw qx qy qz tx ty tz confidence``, world-to-camera.

A failed estimate (non-finite pose) is written as the identity rotation at the origin with confidence
0, so a file always has one line per frame.
"""

from __future__ import annotations

import numpy as np

from marepo.geometry import invert_pose, quat_t_from_pose_w2c


def _w2c_records(poses_c2w_n44: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    poses = np.asarray(poses_c2w_n44, np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"poses_c2w_n44: expected shape (N, 4, 4), got {poses.shape}")
    ok = np.isfinite(poses).all(axis=(1, 2))
    safe = np.where(ok[:, None, None], poses, np.eye(4))
    q_n4, t_n3 = quat_t_from_pose_w2c(invert_pose(safe))
    return q_n4.reshape(-1, 4), t_n3.reshape(-1, 3), ok


def _check_names(names: list[str], n: int) -> None:
    if len(names) != n:
        raise ValueError(f"names: expected {n} entries (one per pose), got {len(names)}")
    bad = [name for name in names if not name or any(c.isspace() for c in name)]
    if bad:
        raise ValueError(f"frame names must be non-empty and contain no whitespace: {bad[:3]}")


def reference_pose_lines(names: list[str], poses_c2w_n44: np.ndarray,
                         errors: tuple[np.ndarray, np.ndarray] | None = None) -> str:
    """``name qw qx qy qz tx ty tz`` (w2c) per frame, plus ``r_err_deg t_err_m`` when ``errors`` =
    ``(t_err_m_n, r_err_deg_n)`` are known."""
    q, t, _ = _w2c_records(poses_c2w_n44)
    _check_names(names, len(q))
    lines = []
    for i, name in enumerate(names):
        fields = [name, *(f"{v:.9f}" for v in q[i]), *(f"{v:.9f}" for v in t[i])]
        if errors is not None:
            fields += [f"{float(errors[1][i]):.6f}", f"{float(errors[0][i]):.6f}"]
        lines.append(" ".join(fields))
    return "\n".join(lines) + "\n"


def mapfree_submission_lines(frame_paths: list[str], poses_c2w_n44: np.ndarray,
                             confidence_n: np.ndarray) -> str:
    """``frame_path qw qx qy qz tx ty tz confidence`` (w2c) per frame (Map-free submission)."""
    q, t, ok = _w2c_records(poses_c2w_n44)
    _check_names(frame_paths, len(q))
    confidence = np.where(ok, np.asarray(confidence_n, np.float64).reshape(-1), 0.0)
    if confidence.shape != (len(q),):
        raise ValueError(f"confidence_n: expected {len(q)} values, got {np.asarray(confidence_n).shape}")
    return "".join(" ".join([path, *(f"{v:.9f}" for v in q[i]), *(f"{v:.9f}" for v in t[i]), f"{confidence[i]:.6f}"])
                   + "\n" for i, path in enumerate(frame_paths))
