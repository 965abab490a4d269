"""Map-free leaderboard metrics on cases whose answers follow by hand from the official definitions."""

from __future__ import annotations

import numpy as np
import pytest

from marepo.geometry import make_K, make_pose, quat_wxyz_to_rotmat
from marepo.mapfree_metrics import (AVG_MEDIAN_T, AVG_MEDIAN_VCRE, ESTIMATES_PCT, POSE_AUC, POSE_PRECISION,
                                    VCRE_AUC, VCRE_PRECISION, VIRTUAL_POINTS_N3, leaderboard, precision_and_auc,
                                    scene_frames, vcre_px)

K = make_K(500.0, 500.0, 270.0, 360.0)
SIZE = (540, 720)  # the stored Map-free frame, W x H
XS = [-0.9, -0.6, -0.3, 0.0, 0.3, 0.6, 0.9]
YS = [-0.45, -0.15, 0.15, 0.45]
ZS = [1.8, 2.1, 2.4, 2.7, 3.0, 3.3, 3.6]
MEAN_INV_Z = sum(1 / z for z in ZS) / 7


def _gt() -> np.ndarray:
    q = np.array([0.8, 0.2, -0.4, 0.4])
    return make_pose(quat_wxyz_to_rotmat(q / np.linalg.norm(q)), np.array([1.0, 2.0, -0.5]))


def _moved(gt: np.ndarray, d_cam_3) -> np.ndarray:
    """``gt`` with its centre moved by ``d_cam_3`` along its own camera axes."""
    est = gt.copy()
    est[:3, 3] += gt[:3, :3] @ np.asarray(d_cam_3, float)
    return est


def test_the_virtual_grid_is_the_official_196_points_with_its_corners():
    assert VIRTUAL_POINTS_N3.shape == (196, 3)
    for axis, values in enumerate((XS, YS, ZS)):
        assert np.allclose(np.unique(VIRTUAL_POINTS_N3[:, axis]), values, atol=1e-12)
    corners = {tuple(p) for p in np.round(VIRTUAL_POINTS_N3, 12)
               if abs(p[0]) == 0.9 and abs(p[1]) == 0.45 and p[2] in (1.8, 3.6)}
    assert len(corners) == 8  # every corner of the box is a grid point


def test_vcre_of_a_pure_sideways_translation_is_f_d_mean_inverse_depth():
    gt = _gt()
    # Every point moves by fx * d / z pixels along u; no projection reaches the border (u in [17, 523]).
    got = vcre_px(np.stack([gt, _moved(gt, [0.01, 0, 0])]), np.stack([gt, gt]), K, SIZE)
    assert abs(got[0]) < 1e-9 and abs(got[1] - 500.0 * 0.01 * MEAN_INV_Z) < 1e-9


def test_vcre_of_a_camera_turned_around_mirrors_v_with_no_special_case_behind_it():
    gt = _gt()
    turned = gt @ make_pose(np.diag([-1.0, 1.0, -1.0]), np.zeros(3))  # every point behind the estimate
    # (x, y, z) -> (-x, y, -z): u unchanged, v mirrored about cy: |dv| = 2 fy |y| / z; mean |y| = 0.3.
    got = vcre_px(turned[None], gt[None], K, SIZE)[0]
    assert abs(got - 2 * 500.0 * 0.3 * MEAN_INV_Z) < 1e-9


def test_vcre_clips_both_projections_to_the_image():
    gt = _gt()
    K_small, size = make_K(500.0, 500.0, 50.0, 50.0), (100, 100)
    far = _moved(gt, [100.0, 100.0, 0.0])  # every estimated projection is left of and above the image: (0, 0)
    expected = np.mean([np.hypot(min(max(50 + 500 * x / z, 0), 100), min(max(50 + 500 * y / z, 0), 100))
                        for x in XS for y in YS for z in ZS])
    assert abs(vcre_px(far[None], gt[None], K_small, size)[0] - expected) < 1e-9
    assert 0 < expected < np.hypot(100, 100)  # some ground-truth projections clip, some do not
    assert np.isnan(vcre_px(np.full((1, 4, 4), np.nan), gt[None], K, SIZE)[0])


def test_precision_and_auc_of_distinct_confidences():
    correct = np.array([True, True, False, False])
    # Kept precision 1, 1, 2/3, 1/2 at recall steps of 1/4.
    assert precision_and_auc(correct, np.array([0.9, 0.8, 0.2, 0.1])) == pytest.approx((0.5, (1 + 1 + 2 / 3 + 1 / 2) / 4),
                                                                                     abs=1e-12)
    # Correct ones least confident: 0, 0, 1/3, 1/2.
    assert precision_and_auc(correct, np.array([0.1, 0.2, 0.8, 0.9])) == pytest.approx((0.5, (1 / 3 + 1 / 2) / 4),
                                                                                     abs=1e-12)


def test_equal_confidences_form_one_group_whatever_the_frame_order():
    conf = np.array([0.5, 0.5, 0.9, 0.1])
    # Sorted: 0.9 (correct) | 0.5, 0.5 (one of two correct) | 0.1 (wrong):
    # 1 * 1/4 + 2/3 * 2/4 + 1/2 * 1/4.
    expected = 1 / 4 + (2 / 3) * (2 / 4) + (1 / 2) * (1 / 4)
    for correct in ([False, True, True, False], [True, False, True, False]):
        assert precision_and_auc(np.array(correct), conf)[1] == pytest.approx(expected, abs=1e-12)
    one_group = precision_and_auc(np.array([True, False, False]), np.zeros(3), n_failures=1)
    assert one_group == pytest.approx((1 / 4, (1 / 3) * (3 / 4)), abs=1e-12)


def test_failures_count_in_precision_and_recall():
    correct, conf = np.array([True, True, False, False]), np.array([0.9, 0.8, 0.2, 0.1])
    assert precision_and_auc(correct, conf, n_failures=2) == pytest.approx((2 / 6, (1 + 1 + 2 / 3 + 1 / 2) / 6),
                                                                           abs=1e-12)
    assert precision_and_auc(np.zeros(0, bool), np.zeros(0), n_failures=3) == (0.0, 0.0)
    with pytest.raises(ValueError, match="equal arrays"):
        precision_and_auc(correct, np.ones(3))


def test_leaderboard_pools_frames_averages_scene_medians_and_counts_failures():
    gt = _gt()
    K_wide = make_K(100.0, 100.0, 270.0, 360.0)  # shifts up to 3.9 m keep every projection inside
    shifts = [0.0, 0.05, 1.0, 3.0]  # translation errors; VCRE 100 * shift * mean(1/z): 0, 2.0, 39, 117 px
    a = scene_frames("s00000", np.stack([_moved(gt, [s, 0, 0]) for s in shifts]), np.stack([gt] * 4), K_wide, SIZE,
                     np.array([10.0, 9.0, 8.0, 7.0]))
    failed = np.stack([_moved(gt, [0.1, 0, 0]), np.full((4, 4), np.nan)])
    b = scene_frames("s00001", failed, np.stack([gt] * 2), K_wide, SIZE, np.array([1.0, 99.0]))
    assert (a.n_failures, b.n_failures, b.confidence.tolist()) == (0, 1, [1.0])
    numbers = leaderboard([a, b])
    assert numbers[AVG_MEDIAN_T] == pytest.approx(((0.05 + 1.0) / 2 + 0.1) / 2, abs=1e-12)
    px_per_m = 100.0 * MEAN_INV_Z
    assert numbers[AVG_MEDIAN_VCRE] == pytest.approx(((0.05 + 1.0) / 2 + 0.1) / 2 * px_per_m, abs=1e-9)
    # Six scored frames, one failure. Confidence order 10, 9, 8, 7, 1; recall step 1/6 each.
    assert numbers[ESTIMATES_PCT] == pytest.approx(500 / 6, abs=1e-12)
    # By pose (< 25 cm, 5 deg): shifts 0, 0.05 and 0.1 m -> correct, correct, wrong, wrong, correct.
    assert numbers[POSE_PRECISION] == pytest.approx(3 / 6, abs=1e-12)
    assert numbers[POSE_AUC] == pytest.approx((1 + 1 + 2 / 3 + 2 / 4 + 3 / 5) / 6, abs=1e-12)
    # By VCRE (< 90 px): only the 3 m shift (117 px) is wrong.
    assert numbers[VCRE_PRECISION] == pytest.approx(4 / 6, abs=1e-12)
    assert numbers[VCRE_AUC] == pytest.approx((1 + 1 + 1 + 3 / 4 + 4 / 5) / 6, abs=1e-12)
