"""End-to-end inference: image -> encoder -> head -> regressor, batched by size, order kept."""

import numpy as np
import torch

from marepo.ace.encoder import Encoder
from marepo.ace.head import Head, HeadConfig
from marepo.geometry import make_K
from marepo.image import PreprocessConfig, native_pose, orient_image, preprocess
from marepo.inference import localize_batch, localize_images
from marepo.regressor import MarepoRegressor, RegressorConfig


def networks(mean):
    torch.manual_seed(0)
    head = Head(HeadConfig(width=32, num_blocks=1), mean_3=torch.tensor(mean))
    return Encoder().eval(), head.eval(), MarepoRegressor(RegressorConfig(d_model=32, nhead=4, nlayers=3, groups=3))


def test_localize_images_batches_by_size_and_keeps_order():
    rng = np.random.default_rng(0)
    sizes = [(32, 40), (40, 32), (32, 40), (32, 40)]
    images = [rng.integers(0, 256, s, dtype=np.uint8) for s in sizes]
    Ks = [make_K(60.0 + i, 60.0 + i, s[1] / 2, s[0] / 2) for i, s in enumerate(sizes)]
    cfg = PreprocessConfig(short_side=32)
    encoder, head, regressor = networks([5.0, -2.0, 30.0])
    poses = localize_images(images, Ks, encoder, head, regressor, cfg, batch_size=2)
    assert poses.shape == (4, 4, 4) and poses.dtype == np.float64
    for i in (1, 3):  # the odd-sized (portrait: turned to landscape, pose turned back), the last of a batch
        gray, K_turned, turns = orient_image(images[i], Ks[i], cfg)
        assert turns == (-1 if i == 1 else 0)  # landscape_ccw, the default
        image_1hw, K_33 = preprocess(gray, K_turned, cfg)
        one = localize_batch(image_1hw[None], torch.tensor(K_33, dtype=torch.float32)[None], encoder, head, regressor)
        assert np.allclose(poses[i], native_pose(one[0].double().numpy(), turns), atol=1e-5)
    R = poses[:, :3, :3]
    assert np.allclose(R @ np.transpose(R, (0, 2, 1)), np.eye(3), atol=1e-5)
    assert len({tuple(np.round(p[:3, 3], 6)) for p in poses}) == 4


def test_head_mean_is_the_map_mean():
    rng = np.random.default_rng(1)
    images = [rng.integers(0, 256, (32, 40), dtype=np.uint8)]
    Ks = [make_K(40.0, 40.0, 20.0, 16.0)]
    cfg = PreprocessConfig(short_side=32)
    near = localize_images(images, Ks, *networks([0.0, 0.0, 0.0]), cfg)
    far = localize_images(images, Ks, *networks([100.0, -50.0, 20.0]), cfg)
    # The head adds its mean to every coordinate; the regressor removes it and adds it to the pose.
    assert np.allclose(far[:, :3, :3], near[:, :3, :3], atol=1e-4)
    assert np.allclose(far[:, :3, 3] - near[:, :3, 3], [100.0, -50.0, 20.0], atol=1e-3)
