"""GPU check of the paper-size models (random weights): fp32 agreement with the CPU, then speed and memory.

Run through ``benchmarks/gpu_check.sh`` (bounded to 8 minutes). Models: ACE encoder, a 512-wide head
(one residual block), the 256/12/8 regressor; input one 480x640 grayscale image (60x80 coordinates).

1. correctness (fp32, TF32 off): max abs / max rel difference GPU vs CPU of the encoder features, the
   head's scene coordinates and the regressor's pose for the same input and weights;
2. end-to-end fps (:func:`marepo.inference.localize_batch`: encoder + head + regressor) at batch 1 and
   16, each model at fp32, bf16 and fp16 (``precision`` of ``marepo.device``), with the pose's largest
   difference from fp32 on the same input; the median fps of 5 equal windows of 2 s, with their min-max;
3. ACE head training iterations/s at batch 5120 (:func:`marepo.ace.mapping.optimise_head` on a
   synthetic buffer) at fp32, bf16 and fp16 (GradScaler), as ``mapping.precision`` selects; the
   median of 5 runs of 20 iterations, with their min-max;
4. peak GPU memory (``torch.cuda.max_memory_allocated``) of each measurement.

Without CUDA it says so, runs the CPU side of step 1 at a reduced size to exercise the code path,
and records every GPU part as skipped. Writes ``gpu_check.json`` to ``$OUT`` if set, else ``bench_out/``.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from marepo.ace.buffer import TrainingBuffer  # noqa: E402
from marepo.ace.encoder import Encoder  # noqa: E402
from marepo.ace.head import Head, HeadConfig  # noqa: E402
from marepo.ace.mapping import MappingConfig, optimise_head  # noqa: E402
from marepo.device import autocast_dtype  # noqa: E402
from marepo.inference import localize_batch  # noqa: E402
from marepo.regressor import MarepoRegressor, RegressorConfig  # noqa: E402
from marepo.timing import DEFAULT_REPEATS  # noqa: E402

PRECISIONS = ("fp32", "bf16", "fp16")

H, W = 480, 640
CPU_MODE_SIZE = (120, 160)  # what the CPU-only run exercises (the paper size takes minutes there)
FPS_BATCHES = (1, 16)
HEAD_BATCH = 5120


def build_models(seed: int = 0) -> tuple[Encoder, Head, MarepoRegressor]:
    torch.manual_seed(seed)
    encoder = Encoder().eval()
    head = Head(HeadConfig(width=512, num_blocks=1), mean_3=torch.tensor([0.5, -0.3, 2.0])).eval()
    regressor = MarepoRegressor(RegressorConfig()).eval()
    return encoder, head, regressor


def make_input(b: int, h: int, w: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """A normalised random image batch ``[b, 1, h, w]`` and its intrinsics ``[b, 3, 3]`` (fx = fy = 525
    at 480 rows, principal point at the centre)."""
    gen = torch.Generator().manual_seed(seed)
    image_b1hw = (torch.rand((b, 1, h, w), generator=gen) - 0.4) / 0.25
    f = 525.0 * h / 480
    K_33 = torch.tensor([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
    return image_b1hw, K_33.expand(b, 3, 3).clone()


@torch.no_grad()
def forward_parts(models, image_b1hw, K_b33) -> dict[str, torch.Tensor]:
    encoder, head, regressor = models
    features = encoder(image_b1hw)
    sc_b3hw = head(features)
    pose_c2w_b44 = regressor(sc_b3hw, K_b33, None, head.mean.reshape(1, 3).expand(len(K_b33), 3))
    return {"encoder_features": features, "head_sc": sc_b3hw, "regressor_pose": pose_c2w_b44}


def differences(cpu: dict[str, torch.Tensor], gpu: dict[str, torch.Tensor]) -> dict[str, dict]:
    out = {}
    for name, ref in cpu.items():
        other = gpu[name].detach().double().cpu()
        ref = ref.double()
        diff = (other - ref).abs()
        out[name] = {"max_abs": float(diff.max()), "max_rel": float((diff / ref.abs().clamp_min(1e-6)).max()),
                     "ref_max_abs_value": float(ref.abs().max())}
    return out


def peak_mib(device: torch.device) -> float:
    return torch.cuda.max_memory_allocated(device) / 2**20


def fps_run(models, device, batch: int, precision: str, seconds: float = 10.0) -> dict:
    """End-to-end fps with encoder, head and regressor all at ``precision``, and the pose's largest
    difference from the fp32 pipeline on the same input."""
    image_b1hw, K_b33 = make_input(batch, H, W, seed=batch)
    image_b1hw, K_b33 = image_b1hw.to(device), K_b33.to(device)
    encoder, head, regressor = models
    regressor.cfg.precision = "fp32"
    pose_fp32 = localize_batch(image_b1hw, K_b33, *models, precision="fp32")
    regressor.cfg.precision = precision
    torch.cuda.reset_peak_memory_stats(device)
    for _ in range(3):  # warm-up: cuDNN algorithm choice, allocator
        pose = localize_batch(image_b1hw, K_b33, *models, precision=precision)
    window_fps, n = [], 0
    for _ in range(DEFAULT_REPEATS):  # the median of equal windows, with their min-max
        torch.cuda.synchronize(device)
        k, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds / DEFAULT_REPEATS:
            localize_batch(image_b1hw, K_b33, *models, precision=precision)
            k += 1
        torch.cuda.synchronize(device)
        window_fps.append(k * batch / (time.perf_counter() - t0))
        n += k
    regressor.cfg.precision = "fp32"
    fps = statistics.median(window_fps)
    return {"batch": batch, "precision": precision, "iterations": n, "fps": fps,
            "fps_spread": [min(window_fps), max(window_fps)], "windows": len(window_fps),
            "ms_per_batch": 1000 * batch / fps, "peak_mib": peak_mib(device),
            "max_pose_diff_vs_fp32": float((pose.float() - pose_fp32).abs().max())}


def synthetic_buffer(n: int, views: int, device: torch.device, dtype: torch.dtype, seed: int = 0) -> TrainingBuffer:
    """Random features with plausible targets: cells of 480x640 views, cameras 2-10 m in front."""
    gen = torch.Generator().manual_seed(seed)
    f = 525.0
    K_33 = torch.tensor([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
    w2c_v34 = torch.cat([torch.eye(3).expand(views, 3, 3),
                         torch.rand((views, 3, 1), generator=gen) * torch.tensor([[1.0], [1.0], [8.0]]) + 2.0], dim=2)
    features = torch.randn((n, 512), generator=gen)
    return TrainingBuffer(
        features_nC=features.to(device=device, dtype=dtype),
        uv_n2=(torch.rand((n, 2), generator=gen) * torch.tensor([W, H])).to(device),
        view_n=torch.randint(0, views, (n,), generator=gen).to(device),
        w2c_v34=w2c_v34.to(device), K_v33=K_33.expand(views, 3, 3).contiguous().to(device),
        K_inv_v33=torch.linalg.inv(K_33).expand(views, 3, 3).contiguous().to(device))


def head_training(device: torch.device, precision: str, iterations: int = 20) -> dict:
    cfg = MappingConfig(buffer_size=HEAD_BATCH * iterations, batch_size=HEAD_BATCH, epochs=1, precision=precision)
    dtype = autocast_dtype(device, precision) or torch.float32  # the buffer stores features in it
    buffer = synthetic_buffer(cfg.buffer_size, 64, device, dtype)
    torch.manual_seed(0)
    head = Head(HeadConfig(width=512, num_blocks=1), mean_3=torch.tensor([0.0, 0.0, 5.0]))
    warm = MappingConfig(buffer_size=HEAD_BATCH * 5, batch_size=HEAD_BATCH, epochs=1, precision=precision)
    optimise_head(head, synthetic_buffer(warm.buffer_size, 8, device, dtype, seed=1), warm,
                  torch.Generator().manual_seed(1), device)
    torch.cuda.synchronize(device)
    torch.cuda.reset_peak_memory_stats(device)
    rates = []
    for r in range(DEFAULT_REPEATS):  # the median of equal runs, with their min-max
        stats = optimise_head(head, buffer, cfg, torch.Generator().manual_seed(r), device)
        torch.cuda.synchronize(device)
        rates.append(stats["it_per_s"])
    return {"batch": HEAD_BATCH, "precision": precision, "iterations": stats["iterations"], "runs": len(rates),
            "it_per_s": statistics.median(rates), "it_per_s_spread": [min(rates), max(rates)],
            "peak_mib": peak_mib(device)}


def main() -> int:
    out_dir = Path(os.environ.get("OUT") or REPO / "bench_out")
    out_dir.mkdir(parents=True, exist_ok=True)
    result: dict = {"machine": f"{platform.machine()}, {os.cpu_count()} CPUs, torch {torch.__version__}",
                    "cuda": torch.cuda.is_available(), "input": [H, W], "regressor": "256/12/8", "head_width": 512}
    torch.set_num_threads(max(1, min(os.cpu_count() or 1, 8)))
    if not torch.cuda.is_available():
        print("no CUDA device: skipped the GPU parts (correctness vs CPU, fps, head training, peak memory)")
        h, w = CPU_MODE_SIZE
        models = build_models()
        parts = forward_parts(models, *make_input(1, h, w))
        result.update({"skipped": ["correctness_vs_cpu", "fps", "head_training", "peak_memory"],
                       "cpu_smoke": {"input": [h, w], **{k: list(v.shape) for k, v in parts.items()},
                                     "pose_finite": bool(torch.isfinite(parts["regressor_pose"]).all())}})
        print(f"CPU code path at {h}x{w}: " + ", ".join(f"{k} {tuple(v.shape)}" for k, v in parts.items()))
    else:
        device = torch.device("cuda")
        result["gpu"] = torch.cuda.get_device_name(device)
        torch.backends.cuda.matmul.allow_tf32 = False
        torch.backends.cudnn.allow_tf32 = False
        models = build_models()
        image_b1hw, K_b33 = make_input(1, H, W)
        cpu = forward_parts(models, image_b1hw, K_b33)
        gpu_models = tuple(m.to(device) for m in models)
        gpu = forward_parts(gpu_models, image_b1hw.to(device), K_b33.to(device))
        result["correctness_fp32"] = differences(cpu, gpu)
        result["fps"] = [fps_run(gpu_models, device, b, p) for p in PRECISIONS for b in FPS_BATCHES]
        result["head_training"] = [head_training(device, p) for p in PRECISIONS]
        print_tables(result)
    path = out_dir / "gpu_check.json"
    path.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {path}")
    return 0


def print_tables(result: dict) -> None:
    print(f"GPU: {result['gpu']}; input {H}x{W}; random weights\n")
    print("| fp32 GPU vs CPU | max abs | max rel | max abs value |\n|---|---|---|---|")
    for name, d in result["correctness_fp32"].items():
        print(f"| {name} | {d['max_abs']:.2e} | {d['max_rel']:.2e} | {d['ref_max_abs_value']:.2e} |")
    print("\n| end to end | batch | fps | ms / batch | peak MiB | pose diff vs fp32 |\n|---|---|---|---|---|---|")
    for r in result["fps"]:
        lo, hi = r["fps_spread"]
        print(f"| {r['precision']} | {r['batch']} | {r['fps']:.1f} ({lo:.1f}-{hi:.1f}) | {r['ms_per_batch']:.2f} "
              f"| {r['peak_mib']:.0f} | {r['max_pose_diff_vs_fp32']:.1e} |")
    print("\n| ACE head training | batch | it/s | peak MiB |\n|---|---|---|---|")
    for r in result["head_training"]:
        print(f"| {r['precision']} | {r['batch']} | {r['it_per_s']:.1f} ({r['it_per_s_spread'][0]:.1f}-{r['it_per_s_spread'][1]:.1f}) "
              f"| {r['peak_mib']:.0f} |")


if __name__ == "__main__":
    sys.exit(main())
