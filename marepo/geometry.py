"""Pose and camera conventions, written once for the whole project.

Conventions (used by every module; names in signatures say which one a value follows):

* Camera axes are OpenCV's: x right, y down, z forward (the camera looks along +z).
* ``pose_c2w_44`` maps camera coordinates to world coordinates: ``X_w = R_c2w X_c + t_c2w``;
  its translation column is the camera centre in the world frame.
* ``pose_w2c_44`` is its inverse: ``X_c = R_w2c X_w + t_w2c`` (Map-free ``poses.txt`` stores this).
* Quaternions are w-first ``(qw, qx, qy, qz)`` and unit-norm, as in Map-free and in the ACE/marepo
  pose output files.
* Intrinsics ``K_33 = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` in pixels of the image they belong to;
  pixel ``(u, v)`` has ``u`` along the image width (x) and ``v`` along the height (y).
* Scene-coordinate maps ``sc_b3hw`` hold world coordinates at the ACE output cells; cell ``(i, j)``
  belongs to pixel centre ``(8 j + 4, 8 i + 4)`` (see :func:`cell_centres_uv`).

Functions accept numpy arrays and batch over leading dimensions where the shape names a batch.
"""

from __future__ import annotations

import numpy as np

ACE_SUBSAMPLE = 8  # encoder output stride


def _check_shape(name: str, array: np.ndarray, tail: tuple[int, ...]) -> None:
    if array.shape[-len(tail):] != tail:
        raise ValueError(f"{name}: expected shape (..., {', '.join(map(str, tail))}), got {array.shape}")


def invert_pose(pose_44: np.ndarray) -> np.ndarray:
    """Inverse of a rigid pose (c2w <-> w2c), exact for rotations: ``[R|t]^-1 = [R^T | -R^T t]``.

    Shape ``(..., 4, 4)``.
    """
    pose_44 = np.asarray(pose_44, dtype=np.float64)
    _check_shape("pose_44", pose_44, (4, 4))
    R = pose_44[..., :3, :3]
    t = pose_44[..., :3, 3:]
    out = np.zeros_like(pose_44)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3:] = -Rt @ t
    out[..., 3, 3] = 1.0
    return out


def make_pose(R_33: np.ndarray, t_3: np.ndarray) -> np.ndarray:
    """Homogeneous ``(..., 4, 4)`` pose from rotation ``(..., 3, 3)`` and translation ``(..., 3)``."""
    R_33 = np.asarray(R_33, dtype=np.float64)
    t_3 = np.asarray(t_3, dtype=np.float64)
    out = np.zeros(R_33.shape[:-2] + (4, 4))
    out[..., :3, :3] = R_33
    out[..., :3, 3] = t_3
    out[..., 3, 3] = 1.0
    return out


def mean_pose_c2w(poses_c2w_n44: np.ndarray) -> np.ndarray:
    """The constant-pose baseline: mean camera centre and the chordal L2 mean rotation (the rotation
    closest in Frobenius norm to the sum of the rotations), as a c2w ``(4, 4)``."""
    poses = np.asarray(poses_c2w_n44, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) == 0:
        raise ValueError(f"poses_c2w_n44: expected a non-empty (N, 4, 4) array, got {poses.shape}")
    u, _, vt = np.linalg.svd(poses[:, :3, :3].sum(axis=0))
    fix = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])  # a rotation, never a reflection
    return make_pose(u @ fix @ vt, poses[:, :3, 3].mean(axis=0))


def quat_wxyz_to_rotmat(q_4: np.ndarray) -> np.ndarray:
    """Rotation matrix ``(..., 3, 3)`` of unit quaternion(s) ``(..., 4)`` in ``(w, x, y, z)`` order.

    The quaternion is normalised first; callers that must reject non-unit input (dataset
    validation) check the norm themselves.
    """
    q = np.asarray(q_4, dtype=np.float64)
    _check_shape("q_4", q, (4,))
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - z * w)
    R[..., 0, 2] = 2 * (x * z + y * w)
    R[..., 1, 0] = 2 * (x * y + z * w)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - x * w)
    R[..., 2, 0] = 2 * (x * z - y * w)
    R[..., 2, 1] = 2 * (y * z + x * w)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def rotmat_to_quat_wxyz(R_33: np.ndarray) -> np.ndarray:
    """Unit quaternion ``(..., 4)`` (w, x, y, z) with ``w >= 0`` of rotation matrices ``(..., 3, 3)``.

    Shepperd's method: picks the numerically largest of the four candidate denominators.
    """
    R = np.asarray(R_33, dtype=np.float64)
    _check_shape("R_33", R, (3, 3))
    flat = R.reshape(-1, 3, 3)
    out = np.empty((flat.shape[0], 4))
    for n, m in enumerate(flat):
        tr = m[0, 0] + m[1, 1] + m[2, 2]
        cands = [tr, m[0, 0], m[1, 1], m[2, 2]]
        k = int(np.argmax(cands))
        if k == 0:
            s = np.sqrt(1.0 + tr) * 2
            q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
        elif k == 1:
            s = np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
            q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
        elif k == 2:
            s = np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
            q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
        else:
            s = np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
            q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
        q = np.asarray(q)
        q /= np.linalg.norm(q)
        out[n] = q if q[0] >= 0 else -q
    return out.reshape(R.shape[:-2] + (4,))


def pose_w2c_from_quat_t(q_wxyz_4: np.ndarray, t_3: np.ndarray) -> np.ndarray:
    """World-to-camera pose from a Map-free ``qw qx qy qz tx ty tz`` record."""
    return make_pose(quat_wxyz_to_rotmat(q_wxyz_4), t_3)


def quat_t_from_pose_w2c(pose_w2c_44: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`pose_w2c_from_quat_t`: ``(q_wxyz_4, t_3)``."""
    pose_w2c_44 = np.asarray(pose_w2c_44, dtype=np.float64)
    return rotmat_to_quat_wxyz(pose_w2c_44[..., :3, :3]), pose_w2c_44[..., :3, 3].copy()


def rotation_z_33(angle_rad: float) -> np.ndarray:
    """Rotation about the camera z axis, ``[[cos, -sin, 0], [sin, cos, 0], [0, 0, 1]]``.

    ACE's in-plane augmentation right-multiplies the c2w pose with this (``pose_c2w @ Rz``).
    """
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_angle_deg(R_a_33: np.ndarray, R_b_33: np.ndarray) -> np.ndarray:
    """Angle in degrees of ``R_a R_b^T`` (batched ``(..., 3, 3)``), robust near 0 and 180 degrees."""
    R_a_33 = np.asarray(R_a_33, dtype=np.float64)
    R_b_33 = np.asarray(R_b_33, dtype=np.float64)
    R = R_a_33 @ np.swapaxes(R_b_33, -1, -2)
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


# Camera rotation of one clockwise quarter turn of the image: the turned image's x axis is the
# stored image's -y axis and its y axis the stored x axis (X_c' = R X_c), z unchanged.
_QUARTER_TURN_33 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def quarter_turn_intrinsics(K_33: np.ndarray, width: int, height: int, turns: int) -> np.ndarray:
    """``K_33`` of a ``width x height`` image turned ``turns`` times 90 degrees clockwise (negative:
    counter-clockwise). One clockwise turn maps pixel ``(u, v)`` to ``(height - v, u)``, so
    ``fx' = fy, fy' = fx, cx' = height - cy, cy' = cx``."""
    K = np.asarray(K_33, dtype=np.float64).copy()
    _check_shape("K_33", K, (3, 3))
    w, h = width, height
    for _ in range(turns % 4):
        K = make_K(K[1, 1], K[0, 0], h - K[1, 2], K[0, 2])
        w, h = h, w
    return K


def quarter_turn_pose(pose_c2w_44: np.ndarray, turns: int) -> np.ndarray:
    """Camera-to-world pose of the same camera after its image is turned ``turns`` x 90 degrees
    clockwise (negative undoes it): ``pose @ [R^T | 0]``, the camera centre unchanged."""
    pose = np.asarray(pose_c2w_44, dtype=np.float64)
    _check_shape("pose_c2w_44", pose, (4, 4))
    R_33 = np.linalg.matrix_power(_QUARTER_TURN_33, turns % 4)
    return pose @ make_pose(R_33.T, np.zeros(3))


def make_K(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """Pinhole intrinsics ``K_33``."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def project_points(points_w_n3: np.ndarray, pose_w2c_44: np.ndarray, K_33: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Project world points into an image: returns pixel coordinates ``uv_n2`` and depths ``z_n``.

    Depth is the camera-frame z; points with ``z <= 0`` get ``uv`` of ``nan``.
    """
    points_w_n3 = np.asarray(points_w_n3, dtype=np.float64)
    _check_shape("points_w_n3", points_w_n3, (3,))
    X_c = points_w_n3 @ pose_w2c_44[:3, :3].T + pose_w2c_44[:3, 3]
    z = X_c[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (X_c @ np.asarray(K_33, dtype=np.float64).T)[..., :2] / z[..., None]
    uv[z <= 0] = np.nan
    return uv, z


def backproject_depth(depth_hw: np.ndarray, K_33: np.ndarray, pose_c2w_44: np.ndarray,
                      uv_n2: np.ndarray | None = None) -> np.ndarray:
    """World points ``(H, W, 3)`` (or ``(N, 3)`` at ``uv_n2``) of a z-depth map seen from ``pose_c2w_44``.

    Pixel ``(u, v)`` means the pixel's centre when ``uv_n2`` is None (``u = col + 0.5``), matching
    how the synthetic renderer casts its rays.
    """
    depth_hw = np.asarray(depth_hw, dtype=np.float64)
    if uv_n2 is None:
        H, W = depth_hw.shape
        v, u = np.mgrid[0:H, 0:W].astype(np.float64)
        uv = np.stack([u + 0.5, v + 0.5], axis=-1)
        z = depth_hw
    else:
        uv = np.asarray(uv_n2, dtype=np.float64)
        z = depth_hw
    K_inv = np.linalg.inv(np.asarray(K_33, dtype=np.float64))
    rays = np.concatenate([uv, np.ones(uv.shape[:-1] + (1,))], axis=-1) @ K_inv.T
    X_c = rays * z[..., None]
    return X_c @ pose_c2w_44[:3, :3].T + pose_c2w_44[:3, 3]


def cell_centres_uv(h: int, w: int, subsample: int = ACE_SUBSAMPLE) -> np.ndarray:
    """Pixel centres ``(h, w, 2)`` of the ACE output cells: cell ``(i, j)`` -> ``(8 j + 4, 8 i + 4)``."""
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    return np.stack([u * subsample + subsample / 2, v * subsample + subsample / 2], axis=-1)


def scene_coordinates_from_depth(depth_hw: np.ndarray, K_depth_33: np.ndarray, pose_depth_c2w_44: np.ndarray,
                                 K_view_33: np.ndarray, pose_view_c2w_44: np.ndarray, map_hw: tuple[int, int],
                                 subsample: int = ACE_SUBSAMPLE) -> tuple[np.ndarray, np.ndarray]:
    """True scene coordinates ``sc_3hw`` (world frame, float64) and ``valid_hw`` at the ACE cells of a
    *view* of a z-depth frame: the depth camera resized, rotated about its centre and/or cropped (the
    mapping and the generate stage augmentations), so both share the camera centre.

    The view's cell centre ``(8 j + 4, 8 i + 4)`` is cast as a ray, rotated into the depth camera
    (``R_depth^T R_view``), looked up at the depth pixel it hits (``floor`` of its coordinates), and the
    point put on the ray at that z-depth. Invalid (coordinates 0): rays that leave the depth image or
    point backwards, and pixels without depth (0).
    """
    depth = np.asarray(depth_hw, dtype=np.float64)
    if depth.ndim != 2:
        raise ValueError(f"depth_hw: expected shape (H, W), got {depth.shape}")
    for name, array in (("K_depth_33", K_depth_33), ("K_view_33", K_view_33)):
        _check_shape(name, np.asarray(array), (3, 3))
    for name, array in (("pose_depth_c2w_44", pose_depth_c2w_44), ("pose_view_c2w_44", pose_view_c2w_44)):
        _check_shape(name, np.asarray(array), (4, 4))
    pose_d, pose_v = np.asarray(pose_depth_c2w_44, np.float64), np.asarray(pose_view_c2w_44, np.float64)
    if not np.allclose(pose_d[:3, 3], pose_v[:3, 3], rtol=0.0, atol=1e-6 * max(1.0, np.abs(pose_d[:3, 3]).max())):
        raise ValueError(f"pose_view_c2w_44: expected the depth camera's centre {pose_d[:3, 3]}, got {pose_v[:3, 3]}")
    h, w = map_hw
    uv_n2 = cell_centres_uv(h, w, subsample).reshape(-1, 2)
    rays_view_n3 = np.concatenate([uv_n2, np.ones((len(uv_n2), 1))], axis=1) @ np.linalg.inv(K_view_33).T
    rays_n3 = rays_view_n3 @ (pose_d[:3, :3].T @ pose_v[:3, :3]).T  # in the depth camera's frame
    p_n3 = rays_n3 @ np.asarray(K_depth_33, np.float64).T
    H, W = depth.shape
    with np.errstate(divide="ignore", invalid="ignore"):  # +1e-6 px: integer coordinates survive K^-1 then K
        col, row = np.floor(p_n3[:, 0] / p_n3[:, 2] + 1e-6), np.floor(p_n3[:, 1] / p_n3[:, 2] + 1e-6)
    inside = (p_n3[:, 2] > 1e-9) & (col >= 0) & (col < W) & (row >= 0) & (row < H)
    z_n = np.zeros(len(uv_n2))
    z_n[inside] = depth[row[inside].astype(int), col[inside].astype(int)]
    valid_n = inside & (z_n > 0)
    rays_v3 = rays_n3[valid_n]
    X_w_n3 = np.zeros((len(uv_n2), 3))
    X_w_n3[valid_n] = rays_v3 / rays_v3[:, 2:] * z_n[valid_n, None] @ pose_d[:3, :3].T + pose_d[:3, 3]
    return X_w_n3.T.reshape(3, h, w), valid_n.reshape(h, w)
