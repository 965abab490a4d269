"""Speed of the marepo regressor (paper model, 60x80 map) against the reference's measured CPU figures and
this machine's hardware floor, at each precision; see docs/benchmarks/regressor.md.

Rows: forward at B=1 and B=8 (per frame) in fp32 and bf16, a B=8 training step in fp32. Columns: the
reference's figure (measured with the official code on a 2-core x86 CPU, fp32), ours, and the floor =
the model's FLOPs (counted by ``torch.utils.flop_counter``) at this CPU's sustained GEMM rate for the
layers' own GEMM shape, measured in the same run. Times are medians of ``--repeats`` (default 5) wall-clock
repeats with ``torch.get_num_threads()`` threads, with their min-max spread, and beside them process CPU
time per thread (what the code costs on the cores it gets: comparable between runs on a shared machine,
where wall clock is not). The precisions of one batch size, the two GEMM rates and the demo candidates
each run interleaved (A, B, A, B, ...: marepo.timing), so a slow minute hits every variant alike. The fp32
outputs are checked against the reference's computation path (re-implemented here only as a numerical
oracle: full 480x640 embedding table per frame, 3-operand attention einsum) to 1e-5.

Prints a table and writes ``bench_out/regressor.json``.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import platform
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.flop_counter import FlopCounterMode

from marepo.device import native_bf16, pick_device
from marepo.regressor import MarepoRegressor, RegressorConfig, build_optimizer, build_scheduler, train_step
from marepo.regressor.attention import linear_attention_reference
from marepo.regressor.embeddings import RAY_SCALE, ray_frequencies
from marepo.regressor.synthetic import random_correspondences
from marepo.timing import DEFAULT_REPEATS, interleaved

# Measured with the official code on a 2-core x86 CPU, torch 2.13, fp32, random weights (wall clock).
REFERENCE_S = {"forward_b1": 0.705, "forward_b8": 1.32, "train_step_b8": (33.0, 49.0)}
ORACLE_TOLERANCE = 1e-5  # max abs pose difference to the reference path (fp32)
TABLE_HW = (480, 640)  # the reference's default_img_HW for Map-free / 7-Scenes
MAP_HW = (60, 80)
DEMO_MAP_HW = (23, 30)  # the demo preset's 180x240 frames


def reference_pe_table(K_33: torch.Tensor, d_model: int) -> torch.Tensor:
    """The reference's full-resolution 2-D embedding ``[d_model, 480, 640]`` of one camera."""
    H, W = TABLE_HW
    u = torch.ones(H, W).cumsum(1) - 0.5  # 1-based pixel index - 0.5
    v = torch.ones(H, W).cumsum(0) - 0.5
    X = RAY_SCALE * (u - K_33[0, 2]) / K_33[0, 0]
    Y = RAY_SCALE * (v - K_33[1, 2]) / K_33[1, 1]
    omega = ray_frequencies(d_model)[:, None, None]
    pe = torch.zeros(d_model, H, W)
    pe[0::4] = torch.sin(omega * X)
    pe[1::4] = torch.cos(omega * X)
    pe[2::4] = torch.sin(omega * Y)
    pe[3::4] = torch.cos(omega * Y)
    return pe


def reference_forward_all(model: MarepoRegressor, sc_b3hw, K_b33, mask_b1hw=None, map_mean_b3=None):
    """The regressor's outputs computed along the reference's path (see the module docstring)."""
    b, _, h, w = sc_b3hw.shape
    mean = model.transformer_pose_mean if map_mean_b3 is None else map_mean_b3.reshape(b, 3, 1, 1)
    pe = torch.stack([copy.deepcopy(reference_pe_table(K_b33[i], model.cfg.d_model))[:, 0::8, 0::8][:, :h, :w]
                      for i in range(b)])
    x = (model.pos_encoding(sc_b3hw - mean) + pe).flatten(2).transpose(1, 2)
    mask_bl = None if mask_b1hw is None else mask_b1hw.reshape(b, h * w)
    outputs, skip = [], x
    for i, layer in enumerate(model.transformer.layers):
        q = layer.q_proj(x).view(b, -1, layer.nhead, layer.dim)
        k = layer.k_proj(x).view(b, -1, layer.nhead, layer.dim)
        v = layer.v_proj(x).view(b, -1, layer.nhead, layer.dim)
        message = linear_attention_reference(q, k, v, mask_bl, mask_bl).reshape(b, -1, layer.nhead * layer.dim)
        message = layer.norm2(layer.mlp(torch.cat([x, layer.norm1(layer.merge(message))], dim=2)))
        x = x + message
        if (i + 1) % model.transformer.group_size == 0:
            x = skip = skip + x
            outputs.append(x)
    return [model._decode(*model._pose_logits(t, h, w), mean.reshape(-1, 3)) for t in outputs]


def timed(variants: dict, repeats: int, per: int = 1) -> dict[str, dict]:
    """Interleaved repeats: per variant, wall clock ``{median, min, max, repeats}`` and the median
    process CPU time per thread, each divided by ``per`` (frames of a batch)."""
    threads = torch.get_num_threads()
    out = {}
    for name, t in interleaved(variants, repeats).items():
        out[name] = {"wall": t.stats("wall", 1 / per), "cpu_per_thread": t.stats("cpu", 1 / (per * threads))}
    return out


def make_batch(b: int, h: int, w: int, seed: int = 0) -> dict[str, torch.Tensor]:
    data = random_correspondences(np.random.default_rng(seed), b, h, w)
    return {k: torch.from_numpy(v) for k, v in data.items()}


def forward_flops(model: MarepoRegressor, h: int, w: int) -> float:
    """FLOPs of one frame's forward (matrix products and convolutions, as torch counts them)."""
    data = make_batch(1, h, w)
    counter = FlopCounterMode(display=False)
    with torch.no_grad(), counter:
        model(data["sc_b3hw"], data["K_b33"])
    return float(counter.get_total_flops())


def gemm_rates(d_model: int, tokens: int, repeats: int) -> dict[str, dict[str, float]]:
    """Sustained FLOP/s of the layers' input GEMM (``[tokens, d] x [d, 5d]``) in fp32 and bf16, by wall
    clock and by CPU time per thread (medians of interleaved repeats): the shape that carries half of
    the model's FLOPs, so the floor is what this CPU's GEMM can do on this model."""
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(tokens, d_model, generator=gen)
    w = torch.randn(5 * d_model, d_model, generator=gen)
    operands = {"fp32": (x, w), "bf16": (x.bfloat16(), w.bfloat16())}
    stats = timed({name: (lambda a=a, b=b: F.linear(a, b)) for name, (a, b) in operands.items()}, repeats)
    flops = 2 * tokens * d_model * 5 * d_model
    return {name: {"wall": flops / st["wall"]["median"], "cpu": flops / st["cpu_per_thread"]["median"]}
            for name, st in stats.items()}


def bench_forward(model: MarepoRegressor, b: int, precisions: list[str], repeats: int, device) -> list[dict]:
    """Rows of the B=``b`` forward per frame, one per precision, the precisions interleaved."""
    data = make_batch(b, *MAP_HW)
    sc, K = data["sc_b3hw"].to(device), data["K_b33"].to(device)

    def forward_at(precision: str):
        model.cfg.precision = precision
        return model(sc, K)

    with torch.no_grad():
        stats = timed({p: (lambda p=p: forward_at(p)) for p in precisions}, repeats, per=b)
        fp32 = forward_at("fp32")
        rows = []
        for precision in precisions:
            poses = forward_at(precision)
            row = {"batch": b, "precision": precision, "wall_s_per_frame": stats[precision]["wall"]["median"],
                   "wall_s_per_frame_spread": [stats[precision]["wall"]["min"], stats[precision]["wall"]["max"]],
                   "repeats": repeats, "cpu_s_per_frame_per_thread": stats[precision]["cpu_per_thread"]["median"],
                   "max_pose_diff_vs_fp32": float((poses - fp32).abs().max())}
            if precision == "fp32" and device.type == "cpu":
                oracle = torch.cat([reference_forward_all(model, sc[i:i + 1], K[i:i + 1])[-1] for i in range(b)])
                row["max_pose_diff_vs_reference_path"] = diff = float((poses - oracle).abs().max())
                if diff > ORACLE_TOLERANCE:
                    raise AssertionError(f"B={b}: poses differ from the reference path by {diff:.2e} > {ORACLE_TOLERANCE}")
            rows.append(row)
        model.cfg.precision = "fp32"
    return rows


def bench_train_steps(cfgs: dict[str, RegressorConfig], b: int, h: int, w: int, repeats: int, device) -> dict:
    """B=``b`` training steps of each config (interleaved when there are several): ``{name: row}``."""
    data = make_batch(b, h, w, seed=1)
    steps = {}
    for name, cfg in cfgs.items():
        torch.manual_seed(0)
        model = MarepoRegressor(cfg).to(device)
        opt = build_optimizer(model, cfg.optim)
        sched = build_scheduler(opt, cfg.optim, 1000)
        gen = torch.Generator().manual_seed(0)
        steps[name] = (lambda m=model, o=opt, s=sched, g=gen, c=cfg: train_step(m, data, o, s, g, c.optim))
    stats = timed(steps, repeats)
    return {name: {"batch": b, "map": f"{h}x{w}", "precision": cfgs[name].precision,
                   "wall_s_per_step": st["wall"]["median"], "wall_s_per_step_spread": [st["wall"]["min"], st["wall"]["max"]],
                   "repeats": repeats, "cpu_s_per_step_per_thread": st["cpu_per_thread"]["median"]}
            for name, st in stats.items()}


def add_ratios(row: dict, reference_s: float | None, flops: float, rate: dict[str, float]) -> None:
    """The floor (wall clock and CPU time per thread) and the ratios of ours to it and to the reference."""
    row.update(reference_s=reference_s, floor_s=flops / rate["wall"], floor_cpu_s=flops / rate["cpu"])
    row.update(ours_over_floor=row["wall_s_per_frame"] / row["floor_s"],
               ours_over_floor_cpu=row["cpu_s_per_frame_per_thread"] / row["floor_cpu_s"],
               reference_over_ours=None if reference_s is None else reference_s / row["wall_s_per_frame"])


def _spread(row: dict, key: str) -> str:
    lo, hi = row[key + "_spread"]
    return f"{row[key]:.3f} ({lo:.3f}-{hi:.3f})"


def print_table(result: dict) -> None:
    cpu = result["cpu"]
    print(f"{result['machine']}; torch {result['torch']}, {result['threads']} threads; SIMD {cpu['torch_cpu_capability']}, "
          f"native bf16: {'yes' if cpu['native'] else 'no (emulated)'}; load {result['load_before']} -> {result['load_after']}")
    rates = result["gemm_tflops"]
    print(f"GEMM rate (wall / CPU per thread): fp32 {rates['fp32']['wall']:.3f} / {rates['fp32']['cpu']:.3f}, "
          f"bf16 {rates['bf16']['wall']:.3f} / {rates['bf16']['cpu']:.3f} TFLOP/s; "
          f"forward {result['forward_gflop_per_frame']:.1f} GFLOP/frame")
    print("| measure | reference (s) | ours wall (s): median (min-max) | floor (s) | reference / ours | ours / floor "
          "| ours / floor by CPU time | pose diff |")
    print("|---|---|---|---|---|---|---|---|")
    for row in result["forward"]:
        ref = "-" if row["reference_s"] is None else f"{row['reference_s']:.3f}"
        speedup = "-" if row["reference_over_ours"] is None else f"{row['reference_over_ours']:.2f}x"
        diff = row.get("max_pose_diff_vs_reference_path", row["max_pose_diff_vs_fp32"])
        print(f"| forward B={row['batch']} {row['precision']}, per frame | {ref} | {_spread(row, 'wall_s_per_frame')} | "
              f"{row['floor_s']:.3f} | {speedup} | {row['ours_over_floor']:.2f} | {row['ours_over_floor_cpu']:.2f} "
              f"| {diff:.1e} |")
    for row in result["train_step"]:
        lo, hi = REFERENCE_S["train_step_b8"]
        print(f"| train step B={row['batch']} {row['precision']} | {lo:.0f}-{hi:.0f} | {_spread(row, 'wall_s_per_step')} | - | "
              f"{lo / row['wall_s_per_step']:.1f}-{hi / row['wall_s_per_step']:.1f}x | - | - | - |")
    for row in result.get("demo_candidates", []):
        print(f"demo candidate d={row['d_model']} L={row['nlayers']} h={row['nhead']} map {row['map']}: "
              f"{_spread(row, 'wall_s_per_step')} s per B=8 step")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=DEFAULT_REPEATS,
                        help="timed forwards per precision, interleaved (median and min-max reported)")
    parser.add_argument("--step-repeats", type=int, default=DEFAULT_REPEATS, help="timed paper-size training steps")
    parser.add_argument("--precisions", default="fp32,bf16", help="forward precisions (fp16: CUDA only)")
    parser.add_argument("--batches", default="1,8", help="forward batch sizes (the reference figures: 1 and 8)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--demo", action="store_true", help="also time small candidate models for the demo preset")
    parser.add_argument("--no-train-step", action="store_true", help="skip the (slow) paper-size training step")
    parser.add_argument("--out", default="bench_out/regressor.json")
    args = parser.parse_args()
    device = pick_device(args.device)
    torch.manual_seed(0)
    paper = RegressorConfig()
    model = MarepoRegressor(paper).to(device).eval()
    flops = forward_flops(model, *MAP_HW)
    tokens = MAP_HW[0] * MAP_HW[1]
    rates = gemm_rates(paper.d_model, tokens, 2 * args.repeats)
    result = {"machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(), "torch": torch.__version__,
              "threads": torch.get_num_threads(), "device": str(device), "cpu": native_bf16(),
              "load_before": os.getloadavg()[0], "forward_gflop_per_frame": flops / 1e9,
              "gemm_tflops": {k: {t: r / 1e12 for t, r in v.items()} for k, v in rates.items()},
              "forward": [], "train_step": []}
    for b in (int(v) for v in args.batches.split(",")):
        for row in bench_forward(model, b, args.precisions.split(","), args.repeats, device):
            reference = REFERENCE_S.get(f"forward_b{b}") if row["precision"] == "fp32" else None
            add_ratios(row, reference, flops, rates.get(row["precision"], rates["fp32"]))
            result["forward"].append(row)
    if not args.no_train_step:
        result["train_step"].append(bench_train_steps({"paper": paper}, 8, *MAP_HW, args.step_repeats, device)["paper"])
    if args.demo:
        shapes = {f"d{d}-L{layers}-h{heads}": (d, layers, heads) for d, layers, heads in ((64, 3, 4), (64, 6, 4), (128, 6, 8))}
        cfgs = {name: RegressorConfig(d_model=d, nlayers=layers, nhead=heads, groups=3)
                for name, (d, layers, heads) in shapes.items()}
        rows = bench_train_steps(cfgs, 8, *DEMO_MAP_HW, args.repeats, device)
        result["demo_candidates"] = [dict(rows[name], d_model=d, nlayers=layers, nhead=heads)
                                     for name, (d, layers, heads) in shapes.items()]
    result["load_after"] = os.getloadavg()[0]
    result["repeats"] = {"forward": args.repeats, "train_step": args.step_repeats, "interleaved": True}
    print_table(result)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
