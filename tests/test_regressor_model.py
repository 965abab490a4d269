"""Regressor architecture: released state-dict layout, rotation decodes, homogeneous translation, map-mean
handling, coarse-to-fine outputs."""

import math

import numpy as np
import pytest
import torch

from marepo.ace.head import decode_homogeneous
from marepo.config import ConfigError, from_dict
from marepo.regressor import MarepoRegressor, RegressorConfig
from marepo.regressor.pose_head import (homogeneous_buffers,
                                        rotation_6d_to_matrix_rows, rotation_9d_to_matrix_svd)
from marepo.regressor.synthetic import random_correspondences

SMALL = RegressorConfig(d_model=32, nhead=4, nlayers=6, groups=3)


def released_layout():
    """The ``aceformer_head`` keys and shapes of the spec (§2.12), in file order."""
    keys = [(n, (1, 1)) for n in ("max_scale", "min_scale", "max_inv_scale", "h_beta", "min_inv_scale")]
    keys += [("transformer_pose_mean", (1, 3, 1, 1)),
             ("pos_encoding.pre_pe_dim_manipulator.weight", (256, 33, 1, 1)),
             ("pos_encoding.pre_pe_dim_manipulator.bias", (256,))]
    for i in range(12):
        p = f"transformer.layers.{i}."
        keys += [(p + n, (256, 256)) for n in ("q_proj.weight", "k_proj.weight", "v_proj.weight", "merge.weight")]
        keys += [(p + "mlp.0.weight", (512, 512)), (p + "mlp.2.weight", (256, 512))]
        keys += [(p + n, (256,)) for n in ("norm1.weight", "norm1.bias", "norm2.weight", "norm2.bias")]
    for c in (1, 2, 3):
        keys += [(f"res_conv.0.res_conv{c}.weight", (256, 256, 1, 1)), (f"res_conv.0.res_conv{c}.bias", (256,))]
    keys += [("fc_t.weight", (4, 256)), ("fc_t.bias", (4,)), ("fc_rot.weight", (6, 256)), ("fc_rot.bias", (6,))]
    keys += [("more_mlps.0.weight", (256, 256)), ("more_mlps.0.bias", (256,)),
             ("more_mlps.2.weight", (256, 256)), ("more_mlps.2.bias", (256,))]
    return keys


def test_paper_model_has_the_released_state_dict():
    model = MarepoRegressor()
    state = model.state_dict()
    assert [(k, tuple(v.shape)) for k, v in state.items()] == released_layout()
    assert len(state) == 142
    assert sum(p.numel() for p in model.parameters()) == 8_216_842
    assert state["h_beta"].item() == pytest.approx(math.log(2) / 0.75)
    assert state["max_inv_scale"].item() == 0.25 and state["min_inv_scale"].item() == pytest.approx(100.0)
    # xavier-uniform on the transformer's matrices only: bound sqrt(6 / (fan_in + fan_out)).
    w = state["transformer.layers.3.mlp.2.weight"]
    assert w.abs().max() <= math.sqrt(6 / (512 + 256)) and w.abs().max() > 0.9 * math.sqrt(6 / 768)
    conv = state["res_conv.0.res_conv1.weight"]  # PyTorch default init: bound 1/sqrt(fan_in)
    assert conv.abs().max() <= 1 / math.sqrt(256) + 1e-7


def test_rotation_6d_rows_convention_known_case_and_orthonormality():
    # a1 = y axis, a2 = -x axis: rows (0,1,0), (-1,0,0), (0,0,1). The columns convention gives the transpose.
    R = rotation_6d_to_matrix_rows(torch.tensor([[0.0, 2.0, 0.0, -1.0, 0.3, 0.0]]))[0]
    assert torch.allclose(R, torch.tensor([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]), atol=1e-6)
    d6 = torch.randn(100, 6, generator=torch.Generator().manual_seed(0))
    R = rotation_6d_to_matrix_rows(d6)
    assert torch.allclose(R @ R.transpose(1, 2), torch.eye(3).expand(100, 3, 3), atol=1e-5)
    assert torch.allclose(torch.det(R), torch.ones(100), atol=1e-5)
    assert torch.allclose(R[:, 0], d6[:, :3] / d6[:, :3].norm(dim=1, keepdim=True), atol=1e-6)  # first ROW = a1


def test_rotation_9d_svd():
    M = torch.randn(50, 9, generator=torch.Generator().manual_seed(1))
    R = rotation_9d_to_matrix_svd(M)
    assert torch.allclose(R @ R.transpose(1, 2), torch.eye(3).expand(50, 3, 3), atol=1e-5)
    assert torch.allclose(torch.det(R), torch.ones(50), atol=1e-5)
    R0 = rotation_6d_to_matrix_rows(torch.randn(5, 6))
    assert torch.allclose(rotation_9d_to_matrix_svd(R0.reshape(5, 9)), R0, atol=1e-5)  # a rotation is kept


def test_homogeneous_translation_decode():
    buffers = homogeneous_buffers()
    t4 = torch.tensor([[1.0, -2.0, 3.0, 0.0], [1.0, 1.0, 1.0, -1e4], [1.0, 1.0, 1.0, 1e4]])
    t = decode_homogeneous(t4, buffers["h_beta"], buffers["max_inv_scale"], buffers["min_inv_scale"])
    assert torch.allclose(t[0], torch.tensor([1.0, -2.0, 3.0]))  # softplus(0; beta) + 0.25 = 1
    assert torch.allclose(t[1], torch.full((3,), 4.0))  # scale capped at max_scale 4
    assert torch.allclose(t[2], torch.full((3,), 0.01))  # ... and at min_scale 0.01


def test_map_mean_is_subtracted_and_added_back():
    torch.manual_seed(0)
    model = MarepoRegressor(SMALL).eval()
    data = random_correspondences(np.random.default_rng(0), 3, 6, 8)
    sc, K, mask = (torch.from_numpy(data[k]) for k in ("sc_b3hw", "K_b33", "mask_b1hw"))
    mean = torch.tensor([12.0, -3.5, 40.0])
    with torch.no_grad():
        centred = model(sc, K)
        model.set_map_mean(mean)
        world = model(sc + mean.reshape(1, 3, 1, 1), K)
        per_sample = model(sc + mean.reshape(1, 3, 1, 1), K, map_mean_b3=mean.expand(3, 3))
    assert torch.allclose(world[:, :3, :3], centred[:, :3, :3], atol=1e-5)
    assert torch.allclose(world[:, :3, 3], centred[:, :3, 3] + mean, atol=1e-4)
    assert torch.equal(per_sample, world)
    assert torch.equal(world[:, 3], torch.tensor([0.0, 0.0, 0.0, 1.0]).expand(3, 4))
    with torch.no_grad():
        outs = model.forward_all(sc, K, mask)
        assert len(outs) == 3 and torch.equal(outs[-1], model(sc, K, mask))
        assert not torch.allclose(outs[0], outs[-1])
        assert not torch.allclose(model(sc, K, mask), world)  # the mask changes the attention


def test_config_and_input_validation():
    with pytest.raises(ConfigError, match="nlayers"):
        from_dict(RegressorConfig, {"nlayers": 7, "groups": 3})
    with pytest.raises(ConfigError, match="rotation"):
        from_dict(RegressorConfig, {"rotation": "quat"})
    model = MarepoRegressor(SMALL)
    with pytest.raises(ValueError, match=r"K_b33: expected shape \[2, 3, 3\]"):
        model(torch.zeros(2, 3, 4, 4), torch.zeros(3, 3, 3))
    with pytest.raises(ValueError, match=r"mask_b1hw: expected shape \[2, 1, 4, 4\]"):
        model(torch.zeros(2, 3, 4, 4), torch.eye(3).expand(2, 3, 3), torch.ones(2, 4, 4, dtype=torch.bool))
    assert MarepoRegressor(RegressorConfig(d_model=32, nhead=4, nlayers=3, groups=3, rotation="9d")).fc_rot.out_features == 9


def test_cpu_inference_in_chunks_matches_the_whole_batch():
    """Without autograd on CPU a batch runs in chunks (cache); the poses are the whole batch's, masks and
    per-sample means included, and training (autograd on) never chunks."""
    torch.manual_seed(0)
    model = MarepoRegressor(SMALL).eval()
    b, h, w = 12, 60, 80
    cpu = torch.device("cpu")
    assert model.inference_chunk(b, h, w, cpu) == b  # autograd on
    data = {k: torch.from_numpy(v) for k, v in random_correspondences(np.random.default_rng(0), b, h, w).items()}
    args = (data["sc_b3hw"], data["K_b33"], data["mask_b1hw"].bool(), torch.randn(b, 3))
    whole = model(*args, all_outputs=True)
    assert whole[-1].requires_grad
    with torch.no_grad():
        assert model.inference_chunk(b, h, w, cpu) == 9  # 1.5 M activations / (4800 tokens x 32): 9 + 3
        assert MarepoRegressor().inference_chunk(8, 60, 80, cpu) == 1  # the paper model: a frame at a time
        chunked = model(*args, all_outputs=True)
        final = model(*args)
    assert len(chunked) == len(whole) == 3
    for a, c in zip(whole, chunked):
        assert c.shape == (b, 4, 4)
        torch.testing.assert_close(c, a.detach(), rtol=0, atol=1e-5)
    assert torch.equal(final, chunked[-1])
