"""ACE encoder/head: reference layer tables, key layout, official-format round trips (upstream ACE layout)."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from marepo.ace.encoder import Encoder
from marepo.ace.head import Head, HeadConfig
from marepo.checkpoints import (CheckpointError, load_ace_encoder, load_ace_head, save_ace_encoder,
                                save_ace_head)

# Written out from the spec's tables, independently of the module code.
ENCODER_SHAPES = {
    "conv1": (32, 1, 3), "conv2": (64, 32, 3), "conv3": (128, 64, 3), "conv4": (256, 128, 3),
    "res1_conv1": (256, 256, 3), "res1_conv2": (256, 256, 1), "res1_conv3": (256, 256, 3),
    "res2_conv1": (512, 256, 3), "res2_conv2": (512, 512, 1), "res2_conv3": (512, 512, 3),
    "res2_skip": (512, 256, 1),
}
HEAD_BUFFERS = ["max_scale", "min_scale", "max_inv_scale", "h_beta", "min_inv_scale", "mean"]
HEAD_LAYERS = ["res3_conv1", "res3_conv2", "res3_conv3", "0c0", "0c1", "0c2", "fc1", "fc2", "fc3"]


def reference_encoder_state(gen: torch.Generator) -> dict[str, torch.Tensor]:
    state = {}
    for name, (out, inp, k) in ENCODER_SHAPES.items():
        state[f"{name}.weight"] = torch.randn(out, inp, k, k, generator=gen) * 0.05
        state[f"{name}.bias"] = torch.randn(out, generator=gen) * 0.05
    return state


def reference_head_state(gen: torch.Generator) -> dict[str, torch.Tensor]:
    state = {"max_scale": torch.tensor([4.0]), "min_scale": torch.tensor([0.01]),
             "max_inv_scale": torch.tensor([0.25]), "h_beta": torch.tensor([math.log(2) / 0.75]),
             "min_inv_scale": torch.tensor([100.0]), "mean": torch.tensor([1.5, -2.25, 7.125]).reshape(1, 3, 1, 1)}
    for name in HEAD_LAYERS:
        out = 4 if name == "fc3" else 512
        state[f"{name}.weight"] = torch.randn(out, 512, 1, 1, generator=gen) * 0.05
        state[f"{name}.bias"] = torch.randn(out, generator=gen) * 0.05
    return {k: v.half() for k, v in state.items()}


def test_encoder_matches_reference_table():
    enc = Encoder()
    assert sum(p.numel() for p in enc.parameters()) == 5_568_000
    assert list(enc.state_dict()) == list(reference_encoder_state(torch.Generator().manual_seed(0)))
    with torch.no_grad():
        feats = enc(torch.zeros(2, 1, 61, 83))
    assert feats.shape == (2, 512, math.ceil(61 / 8), math.ceil(83 / 8))


def test_head_matches_reference_table():
    head = Head()
    assert sum(p.numel() for p in head.parameters()) == 2_103_300
    keys = list(head.state_dict())
    assert keys == HEAD_BUFFERS + [f"{n}.{p}" for n in HEAD_LAYERS for p in ("weight", "bias")]
    assert float(head.h_beta) == pytest.approx(0.92420, abs=1e-5)


def test_encoder_round_trip_strict(tmp_path):
    state = reference_encoder_state(torch.Generator().manual_seed(1))
    src = tmp_path / "ace_encoder_pretrained.pt"
    torch.save(state, src)
    enc = load_ace_encoder(src)
    out = tmp_path / "again.pt"
    save_ace_encoder(enc, out)
    again = torch.load(out, weights_only=True)
    assert list(again) == list(state)
    assert all(again[k].dtype == torch.float32 and torch.equal(again[k], state[k]) for k in state)


def test_head_round_trip_strict_and_bit_identical(tmp_path):
    state = reference_head_state(torch.Generator().manual_seed(2))
    src = tmp_path / "scene.pt"
    torch.save(state, src)
    head = load_ace_head(src)
    assert (head.cfg.width, head.cfg.num_blocks, head.cfg.homogeneous) == (512, 1, True)
    out = tmp_path / "again.pt"
    save_ace_head(head, out)
    again = torch.load(out, weights_only=True)
    assert list(again) == list(state)  # same keys in the same order, buffers included
    assert all(again[k].dtype == torch.float16 and torch.equal(again[k], state[k]) for k in state)


def test_non_homogeneous_reference_head_loads_strictly(tmp_path):
    """The reference head with use_homogeneous=False: fc3 has 3 outputs and there are no scale buffers."""
    state = reference_head_state(torch.Generator().manual_seed(4))
    for key in HEAD_BUFFERS[:-1]:
        del state[key]
    state["fc3.weight"], state["fc3.bias"] = state["fc3.weight"][:3].clone(), state["fc3.bias"][:3].clone()
    src = tmp_path / "plain.pt"
    torch.save(state, src)
    head = load_ace_head(src)
    assert head.cfg.homogeneous is False and "max_scale" not in head.state_dict()
    feats = torch.randn(1, 512, 2, 3, generator=torch.Generator().manual_seed(5))
    with torch.no_grad():
        x = F.relu(F.conv2d(feats, state["res3_conv1.weight"].float(), state["res3_conv1.bias"].float()))
        for name in ("res3_conv2", "res3_conv3"):
            x = F.relu(F.conv2d(x, state[f"{name}.weight"].float(), state[f"{name}.bias"].float()))
        res = feats + x
        x = res
        for name in ("0c0", "0c1", "0c2"):
            x = F.relu(F.conv2d(x, state[f"{name}.weight"].float(), state[f"{name}.bias"].float()))
        x = res + x
        for name in ("fc1", "fc2"):
            x = F.relu(F.conv2d(x, state[f"{name}.weight"].float(), state[f"{name}.bias"].float()))
        expected = F.conv2d(x, state["fc3.weight"].float(), state["fc3.bias"].float()) + state["mean"].float()
        assert torch.allclose(head(feats), expected, atol=1e-4)
    out = tmp_path / "again.pt"
    save_ace_head(head, out)
    assert list(torch.load(out, weights_only=True)) == list(state)


def test_head_loader_infers_small_layouts(tmp_path):
    torch.manual_seed(3)
    head = Head(HeadConfig(width=128, num_blocks=2, homogeneous=False), mean_3=torch.tensor([1.0, 2.0, 3.0]))
    path = tmp_path / "small.pt"
    save_ace_head(head, path)
    stored = torch.load(path, weights_only=True)
    assert all(v.dtype == torch.float16 for v in stored.values())
    assert "head_skip.weight" in stored and "1c2.weight" in stored
    loaded = load_ace_head(path)
    assert (loaded.cfg.width, loaded.cfg.num_blocks, loaded.cfg.homogeneous) == (128, 2, False)
    feats = torch.randn(1, 512, 3, 4)
    with torch.no_grad():
        expected = head.half().float()(feats)  # the fp16-rounded values are what the file holds
        assert torch.equal(loaded(feats), expected)


def test_head_flat_forward_equals_reference_conv_forward():
    torch.manual_seed(4)
    head = Head(HeadConfig(width=64, num_blocks=1), mean_3=torch.tensor([0.5, -1.0, 2.0]))
    feats = torch.randn(2, 512, 5, 6)

    def conv(name, x):
        layer = getattr(head, name)
        return F.conv2d(x, layer.weight, layer.bias)

    with torch.no_grad():
        x = F.relu(conv("res3_conv3", F.relu(conv("res3_conv2", F.relu(conv("res3_conv1", feats))))))
        res = conv("head_skip", feats) + x
        x = F.relu(conv("0c2", F.relu(conv("0c1", F.relu(conv("0c0", res))))))
        res = res + x
        s = conv("fc3", F.relu(conv("fc2", F.relu(conv("fc1", res)))))
        h = torch.clamp(F.softplus(s[:, 3:], beta=math.log(2) / 0.75) + 0.25, max=100.0)
        expected = s[:, :3] / h + head.mean
        assert torch.allclose(head(feats), expected, atol=1e-5)


def test_homogeneous_scale_is_one_at_zero_logit():
    head = Head(HeadConfig(width=16, num_blocks=0), mean_3=torch.tensor([10.0, 20.0, 30.0]))
    with torch.no_grad():
        head.fc3.weight.zero_()
        head.fc3.bias.copy_(torch.tensor([1.0, 2.0, 3.0, 0.0]))
        sc = head.forward_flat(torch.randn(5, 512))
    assert torch.allclose(sc, torch.tensor([11.0, 22.0, 33.0]).expand(5, 3), atol=1e-6)


def test_bad_files_name_the_file(tmp_path):
    missing = tmp_path / "nope.pt"
    with pytest.raises(CheckpointError, match="nope.pt"):
        load_ace_head(missing)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a torch file")
    with pytest.raises(CheckpointError, match="junk.pt"):
        load_ace_encoder(junk)
    enc_file = tmp_path / "enc.pt"
    torch.save(reference_encoder_state(torch.Generator().manual_seed(5)), enc_file)
    with pytest.raises(CheckpointError, match="enc.pt.*missing key"):
        load_ace_head(enc_file)
    head_file = tmp_path / "head.pt"
    torch.save(reference_head_state(torch.Generator().manual_seed(6)), head_file)
    with pytest.raises(CheckpointError, match="head.pt.*reference key layout"):
        load_ace_encoder(head_file)
