"""ACE preprocessing: luma, shorter-side resize, normalisation and intrinsics scaling."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from marepo.datasets import DatasetError
from marepo.geometry import make_K
from marepo.image import ACE_MEAN, ACE_STD, PreprocessConfig, load_gray, preprocess


def test_load_gray_is_itu_601_luma(tmp_path):
    bgr = np.zeros((4, 6, 3), np.uint8)
    bgr[:, :2] = (0, 0, 255)    # red
    bgr[:, 2:4] = (0, 255, 0)   # green
    bgr[:, 4:] = (255, 0, 0)    # blue
    cv2.imwrite(str(tmp_path / "c.png"), bgr)
    gray = load_gray(tmp_path / "c.png")
    assert gray.dtype == np.uint8 and gray.shape == (4, 6)
    assert [gray[0, 0], gray[0, 2], gray[0, 4]] == [76, 150, 29]  # 0.299, 0.587, 0.114 of 255


def test_load_gray_names_the_bad_file(tmp_path):
    bad = tmp_path / "bad.jpg"
    bad.write_bytes(b"garbage")
    with pytest.raises(DatasetError, match="bad.jpg: unreadable or corrupt image"):
        load_gray(bad)


@pytest.mark.parametrize("width,height,out_w,out_h", [(540, 720, 480, 640), (720, 540, 640, 480),
                                                      (640, 480, 640, 480), (100, 250, 480, 1200)])
def test_shorter_side_and_intrinsics_scale(width, height, out_w, out_h):
    gray = np.full((height, width), 128, np.uint8)
    K = make_K(500.0, 501.0, width / 2 + 3, height / 2 - 2)
    image, K_out = preprocess(gray, K, PreprocessConfig())
    assert image.dtype == torch.float32 and tuple(image.shape) == (1, out_h, out_w)
    scale = 480 / min(width, height)
    assert np.allclose(K_out, [[500 * scale, 0, (width / 2 + 3) * scale], [0, 501 * scale, (height / 2 - 2) * scale],
                               [0, 0, 1]])
    assert np.allclose(K, make_K(500.0, 501.0, width / 2 + 3, height / 2 - 2))  # input untouched


def test_normalisation_constants():
    gray = np.array([[0, 102, 255, 255] * 4], np.uint8).repeat(16, 0)
    image, _ = preprocess(gray, np.eye(3), PreprocessConfig(short_side=16))
    expected = (np.array([0, 102, 255, 255] * 4) / 255 - ACE_MEAN) / ACE_STD
    assert np.allclose(image[0, 0].numpy(), expected, atol=1e-6)
    assert ACE_MEAN == 0.4 and ACE_STD == 0.25


@pytest.mark.parametrize("short_side", [320, 480, 720])
def test_per_call_short_side_keeps_points_on_their_pixels(short_side):
    """A bright dot stays where the scaled intrinsics project its 3-D point (pixel-centre convention)."""
    width, height = 540, 720
    K = make_K(600.0, 600.0, 270.0, 360.0)
    point_c = np.array([0.4, -0.7, 3.0])
    uv = (K @ point_c)[:2] / point_c[2]
    gray = np.zeros((height, width), np.uint8)
    col, row = int(uv[0]), int(uv[1])
    gray[row - 3:row + 4, col - 3:col + 4] = 255  # centred on pixel (col, row), centre (col + .5, row + .5)
    image, K_out = preprocess(gray, K, PreprocessConfig(short_side=480), short_side=short_side)
    assert image.shape[-1] == short_side
    uv_out = (K_out @ point_c)[:2] / point_c[2]
    weights = image[0].numpy() - image[0].numpy().min()
    rows, cols = np.mgrid[0:image.shape[1], 0:image.shape[2]]
    centroid = np.array([(weights * (cols + 0.5)).sum(), (weights * (rows + 0.5)).sum()]) / weights.sum()
    expected = (np.array([col, row]) + 0.5) * short_side / width
    # Short axis: exact. Long axis: its size is truncated to an integer (as torchvision does) while K keeps one
    # factor (fx == fy), so the image drifts from K by at most one pixel across the whole long side.
    assert abs(centroid[0] - expected[0]) < 0.15
    drift_bound = (short_side * height / width - image.shape[1]) * (row + 0.5) / height
    assert abs(centroid[1] - expected[1]) < 0.15 + drift_bound
    assert np.allclose(uv_out, uv * short_side / width)


def test_rejects_bad_input():
    with pytest.raises(ValueError, match="uint8"):
        preprocess(np.zeros((8, 8), np.float32), np.eye(3), PreprocessConfig())
    with pytest.raises(ValueError, match="K_33"):
        preprocess(np.zeros((8, 8), np.uint8), np.eye(4), PreprocessConfig())
