"""The ACE head's two formulations (flat matrix products, the ACE code's fake-image convs) and the
mapping run's choice between them (marepo.ace.formulation)."""

from __future__ import annotations

import pytest
import torch

from marepo.ace import formulation
from marepo.ace.buffer import TrainingBuffer
from marepo.ace.head import Head, HeadConfig
from marepo.ace.mapping import MappingConfig, optimise_head
from marepo.config import ConfigError, from_dict
from test_timing import StepClock

CPU = torch.device("cpu")


def small_head(seed: int = 0) -> Head:
    torch.manual_seed(seed)
    return Head(HeadConfig(width=32), in_channels=16, mean_3=torch.tensor([1.0, -2.0, 3.0]))


def test_conv_formulation_is_the_same_map_with_the_same_gradients():
    head = small_head()
    f_nC = torch.randn(1024, 16, generator=torch.Generator().manual_seed(1))
    outputs, grads = [], []
    for forward in (head.forward_flat, head.forward_conv):
        sc_n3 = forward(f_nC)
        sc_n3.square().sum().backward()
        outputs.append(sc_n3.detach())
        grads.append(head.fc3.weight.grad.clone())
        head.zero_grad(set_to_none=True)
    assert outputs[0].shape == (1024, 3)
    torch.testing.assert_close(outputs[1], outputs[0], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(grads[1], grads[0], rtol=1e-4, atol=1e-4)


def test_conv_formulation_needs_whole_fake_images():
    with pytest.raises(ValueError, match="multiple of 512"):
        small_head().forward_conv(torch.randn(600, 16))


def measured_choice(flat_s: list[float], conv_s: list[float]) -> dict:
    """``measure`` on a real head, its clock driven: one warm-up round, then flat, conv, flat, conv..."""
    durations = [d for pair in zip(flat_s, conv_s) for d in pair]
    wall = StepClock(durations)
    return formulation.measure(small_head(), torch.randn(512, 16), CPU, "fp32", repeats=len(flat_s),
                               wall_clock=wall, cpu_clock=StepClock([0.0]))


def test_conv_is_chosen_only_beyond_the_spread():
    clear = measured_choice([1.00, 0.95, 1.10, 1.02, 0.98], [0.60, 0.70, 0.62, 0.65, 0.61])
    assert clear["choice"] == "conv"
    assert clear["wall_s"]["conv"]["median"] == pytest.approx(0.62)
    within_noise = measured_choice([1.00, 0.95, 1.10, 1.02, 0.98], [0.80, 0.96, 0.82, 0.85, 0.81])
    assert within_noise["choice"] == "flat"  # conv's median is faster, but its slowest repeat is not
    assert measured_choice([0.6] * 5, [1.0] * 5)["choice"] == "flat"


def test_auto_falls_back_to_flat_without_a_measurement():
    head, f_nC = small_head(), torch.randn(1024, 16)
    assert formulation.resolve("conv", head, f_nC, 1024, CPU, "fp32")["choice"] == "conv"
    no_fake_image = formulation.resolve("auto", head, f_nC, 1000, CPU, "fp32")
    assert no_fake_image["choice"] == "flat" and "not a multiple of 512" in no_fake_image["reason"]
    with pytest.raises(ValueError, match="mapping.head_formulation"):
        formulation.resolve("fastest", head, f_nC, 1024, CPU, "fp32")


def test_auto_measures_once_per_process_and_key(monkeypatch):
    calls = []

    def fake_measure(head, features_nC, device, precision):
        calls.append(features_nC.shape[0])
        stats = {"median": 0.0, "min": 0.0, "max": 0.0, "repeats": 5}
        return {"choice": "conv", "entries": features_nC.shape[0], "wall_s": {"flat": stats, "conv": stats}}

    monkeypatch.setattr(formulation, "measure", fake_measure)
    monkeypatch.setattr(formulation, "_CHOICES", {})
    head = small_head()
    f_nC = torch.randn(4096, 16)
    first = formulation.resolve("auto", head, f_nC, 4096, CPU, "fp32")
    again = formulation.resolve("auto", small_head(seed=1), f_nC, 4096, CPU, "fp32")
    assert first["choice"] == again["choice"] == "conv" and first["measured"]["entries"] == formulation.MEASURE_BATCH
    assert calls == [formulation.MEASURE_BATCH]  # the second head reuses the measurement
    formulation.resolve("auto", head, f_nC, 1024, CPU, "fp32")
    assert calls == [formulation.MEASURE_BATCH, 1024]  # another batch is another key


def test_config_rejects_an_unknown_formulation():
    with pytest.raises((ConfigError, ValueError), match="head_formulation"):
        cfg = from_dict(MappingConfig, {"head_formulation": "fastest"})
        cfg.validate()


def synthetic_buffer(n: int = 1024, channels: int = 16) -> TrainingBuffer:
    gen = torch.Generator().manual_seed(2)
    K_33 = torch.tensor([[100.0, 0, 64], [0, 100.0, 48], [0, 0, 1]])
    w2c_v34 = torch.cat([torch.eye(3).expand(4, 3, 3), torch.tensor([0.0, 0.0, 4.0]).expand(4, 3)[:, :, None]], dim=2)
    return TrainingBuffer(torch.randn(n, channels, generator=gen), torch.rand(n, 2, generator=gen) * 96,
                          torch.randint(0, 4, (n,), generator=gen), w2c_v34, K_33.expand(4, 3, 3).contiguous(),
                          torch.linalg.inv(K_33).expand(4, 3, 3).contiguous())


def test_mapping_trains_the_same_head_with_either_formulation():
    buffer, heads = synthetic_buffer(), {}
    for name in ("flat", "conv"):
        cfg = MappingConfig(buffer_size=1024, batch_size=512, epochs=3, head_formulation=name)
        heads[name] = small_head()
        stats = optimise_head(heads[name], buffer, cfg, torch.Generator().manual_seed(0), CPU)
        assert stats["head_formulation"] == {"choice": name, "reason": "configured"}
    flat, conv = heads["flat"].state_dict(), heads["conv"].state_dict()
    assert not torch.equal(flat["fc3.weight"], small_head().state_dict()["fc3.weight"])  # it trained
    for key in flat:
        torch.testing.assert_close(conv[key], flat[key], rtol=1e-4, atol=1e-5)
