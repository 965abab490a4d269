"""Pose output files in the official tools' formats, from camera-to-world estimates.

Every format writes the pose **world-to-camera** as ``qw qx qy qz tx ty tz`` (conversions through
:mod:`marepo.geometry`), one line per frame:

* ACE (``test_ace.py`` output, read by ACE's ``eval_poses.py``): :data:`ACE_FIELDS`, 11 fields,
  ``name`` the image file name with its extension, the RANSAC inlier count last.
* marepo (``test_marepo.py`` output): :data:`MAREPO_FIELDS`, 10 fields, no inlier count.
* Map-free submission (``pose_sXXXXX.txt`` in the leaderboard's zip): ``frame_path qw qx qy qz tx ty tz
  confidence`` with ``frame_path`` relative to the scene (``seq1/frame_00000.jpg``).

Errors (``r_err_deg``, ``t_err_m``) are ``nan`` where no ground truth is known (``marepo localize``).
In the ACE and marepo files a failed estimate (non-finite pose) is written as the identity rotation at
the origin with inlier count 0, so the file has one line per frame. A Map-free submission has **no
line** for such a frame: the leaderboard counts a missing frame as a failure, whereas the identity is
the reference camera's pose and could pass its thresholds.
"""

from __future__ import annotations

import numpy as np

from marepo.geometry import invert_pose, quat_t_from_pose_w2c

ACE_FIELDS = ("name", "qw", "qx", "qy", "qz", "tx", "ty", "tz", "r_err_deg", "t_err_m", "inliers")
MAREPO_FIELDS = ACE_FIELDS[:-1]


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


def _per_frame(values, n: int, what: str) -> np.ndarray:
    array = np.full(n, np.nan) if values is None else np.asarray(values, np.float64).reshape(-1)
    if array.shape != (n,):
        raise ValueError(f"{what}: expected {n} values, got {np.asarray(values).shape}")
    return array


def _lines(names: list[str], poses_c2w_n44: np.ndarray, extra: list[np.ndarray], formats: list[str]) -> str:
    q, t, _ = _w2c_records(poses_c2w_n44)
    _check_names(names, len(q))
    return "".join(" ".join([name, *(f"{v:.9f}" for v in q[i]), *(f"{v:.9f}" for v in t[i]),
                             *(fmt.format(float(col[i])) for col, fmt in zip(extra, formats))]) + "\n"
                   for i, name in enumerate(names))


def marepo_pose_lines(names: list[str], poses_c2w_n44: np.ndarray,
                      errors: tuple[np.ndarray, np.ndarray] | None = None) -> str:
    """marepo's pose file (:data:`MAREPO_FIELDS`); ``errors = (t_err_m_n, r_err_deg_n)`` where known."""
    n = len(poses_c2w_n44)
    t_err, r_err = (None, None) if errors is None else errors
    return _lines(names, poses_c2w_n44, [_per_frame(r_err, n, "r_err"), _per_frame(t_err, n, "t_err")],
                  ["{:.6f}", "{:.6f}"])


def ace_pose_lines(names: list[str], poses_c2w_n44: np.ndarray, inliers_n: np.ndarray,
                   errors: tuple[np.ndarray, np.ndarray] | None = None) -> str:
    """ACE's pose file (:data:`ACE_FIELDS`); ``errors = (t_err_m_n, r_err_deg_n)`` where known."""
    n = len(poses_c2w_n44)
    t_err, r_err = (None, None) if errors is None else errors
    _, _, ok = _w2c_records(poses_c2w_n44)
    inliers = np.where(ok, _per_frame(inliers_n, n, "inliers_n"), 0.0)
    return _lines(names, poses_c2w_n44, [_per_frame(r_err, n, "r_err"), _per_frame(t_err, n, "t_err"), inliers],
                  ["{:.6f}", "{:.6f}", "{:.0f}"])


def mapfree_submission_lines(frame_paths: list[str], poses_c2w_n44: np.ndarray,
                             confidence_n: np.ndarray) -> str:
    """``frame_path qw qx qy qz tx ty tz confidence`` (w2c) per frame with an estimate (Map-free
    submission); frames whose pose is not finite are left out."""
    _, _, ok = _w2c_records(poses_c2w_n44)
    _check_names(frame_paths, len(ok))
    confidence = _per_frame(confidence_n, len(ok), "confidence_n")
    keep = np.flatnonzero(ok)
    return _lines([frame_paths[i] for i in keep], np.asarray(poses_c2w_n44)[keep], [confidence[keep]], ["{:.6f}"])
