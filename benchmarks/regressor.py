"""Benchmark of the marepo regressor: forward at B=1 and B=8 on a 60x80 map and a B=8 training step
(fwd + bwd + AdamW), this implementation against the reference's computation path, measured in the
same run, and as ratios to the reference's CPU figures of spec §5.

The reference path (here only) is the reference's way of computing the same numbers: a full
``[d_model, 480, 640]`` 2-D embedding table built and deep-copied per frame, then subsampled and
cropped, and the 3-operand einsum in the linear attention. Outputs are asserted bit-identical (over the
same chunks of a batch: CPU inference runs a batch in cache-sized chunks, ``MarepoRegressor.inference_chunk``).

    .venv/bin/python benchmarks/regressor.py                  # paper model, both paths
    .venv/bin/python benchmarks/regressor.py --demo           # also: candidate small models for the demo preset
    .venv/bin/python benchmarks/regressor.py --device cuda    # GPU fps (where a GPU is visible)

Prints a table and writes ``bench_out/regressor.json``.
"""

from __future__ import annotations

import argparse
import copy
import json
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from marepo.device import pick_device
from marepo.regressor import MarepoRegressor, RegressorConfig, build_optimizer, build_scheduler, train_step
from marepo.regressor.attention import linear_attention_reference
from marepo.regressor.embeddings import RAY_SCALE, ray_frequencies
from marepo.regressor.loss import coarse_to_fine_loss
from marepo.regressor.synthetic import random_correspondences

# Spec §5, measured with the reference on a 2-core x86 CPU, torch 2.13, fp32, random weights.
REFERENCE_S = {"forward_b1_per_frame": 0.705, "forward_b8_per_frame": 1.32, "train_step_b8": (33.0, 49.0)}
TABLE_HW = (480, 640)  # the reference's default_img_HW for Map-free / 7-Scenes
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


def timed(fn, repeats: int, warmup: bool = True) -> tuple[float, object]:
    if warmup:  # allocator, oneDNN primitives
        fn()
    times, result = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), result


def make_batch(b: int, h: int, w: int, seed: int = 0) -> dict[str, torch.Tensor]:
    data = random_correspondences(np.random.default_rng(seed), b, h, w)
    return {k: torch.from_numpy(v) for k, v in data.items()}


def bench_forward(model: MarepoRegressor, b: int, repeats: int, device) -> dict:
    data = make_batch(b, 60, 80)
    sc, K = data["sc_b3hw"].to(device), data["K_b33"].to(device)
    with torch.no_grad():
        fast_s, fast = timed(lambda: model(sc, K), repeats)
        row = {"batch": b, "ours_s_per_frame": fast_s / b}
        if device.type == "cpu":
            ref_s, ref = timed(lambda: reference_forward_all(model, sc, K)[-1], repeats)
            # Ours runs a CPU batch in chunks (MarepoRegressor.inference_chunk): the same frames through
            # the reference path in the same chunks must give the same bits; the whole-batch reference
            # differs by GEMM rounding only (a batch's size changes the reference's own bits as much).
            chunk = model.inference_chunk(b, 60, 80, device)
            ref_chunked = torch.cat([reference_forward_all(model, sc[i:i + chunk], K[i:i + chunk])[-1]
                                     for i in range(0, b, chunk)])
            if not torch.equal(fast, ref_chunked):
                raise AssertionError(f"B={b}: outputs differ from the reference path by {(fast - ref_chunked).abs().max()}")
            row.update(reference_path_s_per_frame=ref_s / b, identical_outputs=True, chunk=chunk,
                       max_abs_diff_vs_whole_batch_reference=float((fast - ref).abs().max()),
                       speedup_vs_reference_path=ref_s / fast_s)
    return row


def bench_train_step(cfg: RegressorConfig, b: int, h: int, w: int, repeats: int, device, reference: bool) -> dict:
    data = make_batch(b, h, w, seed=1)

    def fresh():
        torch.manual_seed(0)
        model = MarepoRegressor(cfg).to(device)
        opt = build_optimizer(model, cfg.optim)
        return model, opt, build_scheduler(opt, cfg.optim, 1000)

    model, opt, sched = fresh()
    gen = torch.Generator().manual_seed(0)
    ours_s, _ = timed(lambda: train_step(model, data, opt, sched, gen, cfg.optim), repeats)
    row = {"batch": b, "map": f"{h}x{w}", "ours_s_per_step": ours_s}
    if reference:
        # One step each from the same start, no jitter: losses must agree exactly.
        plain = copy.deepcopy(cfg.optim)
        plain.augment = False
        m1, o1, s1 = fresh()
        ours = train_step(m1, data, o1, s1, gen, plain)
        m2, o2, _ = fresh()

        def reference_step(model=m2, opt=o2):
            poses = reference_forward_all(model, data["sc_b3hw"], data["K_b33"], data["mask_b1hw"], torch.zeros(b, 3))
            terms = coarse_to_fine_loss(poses, data["pose_c2w_b44"])
            opt.zero_grad(set_to_none=True)
            terms["loss"].backward()
            opt.step()
            return {k: float(v) for k, v in terms.items()}

        ref_first = reference_step()
        if any(ours[k] != ref_first[k] for k in ref_first):
            raise AssertionError(f"training step differs from the reference path: {ours} vs {ref_first}")
        ref_s, _ = timed(reference_step, repeats, warmup=False)  # the first step above warmed it up
        row.update(reference_path_s_per_step=ref_s, identical_losses=True, speedup_vs_reference_path=ref_s / ours_s)
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=3, help="timed forwards (median reported)")
    parser.add_argument("--step-repeats", type=int, default=2, help="timed paper-size training steps")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--demo", action="store_true", help="also time small candidate models for the demo preset")
    parser.add_argument("--no-train-step", action="store_true", help="skip the (slow) paper-size training step")
    parser.add_argument("--out", default="bench_out/regressor.json")
    args = parser.parse_args()
    device = pick_device(args.device)
    torch.manual_seed(0)
    paper = RegressorConfig()
    model = MarepoRegressor(paper).to(device).eval()
    result = {"device": str(device), "threads": torch.get_num_threads(), "torch": torch.__version__,
              "forward": [bench_forward(model, b, args.repeats, device) for b in (1, 8)],
              "train_step": [] if args.no_train_step else [
                  bench_train_step(paper, 8, 60, 80, args.step_repeats, device, reference=device.type == "cpu")]}
    for row in result["forward"]:
        key = "forward_b1_per_frame" if row["batch"] == 1 else "forward_b8_per_frame"
        row["speedup_vs_spec_reference"] = REFERENCE_S[key] / row["ours_s_per_frame"]
    for step in result["train_step"]:
        step["speedup_vs_spec_reference"] = [r / step["ours_s_per_step"] for r in REFERENCE_S["train_step_b8"]]
    if args.demo:
        result["demo_candidates"] = []
        for d, layers, heads in ((64, 3, 4), (64, 6, 4), (128, 6, 8)):
            cfg = RegressorConfig(d_model=d, nlayers=layers, nhead=heads, groups=3)
            row = bench_train_step(cfg, 8, *DEMO_MAP_HW, args.repeats, device, reference=False)
            row.update(d_model=d, nlayers=layers, nhead=heads)
            result["demo_candidates"].append(row)
    print(f"device {device}, {result['threads']} threads, torch {torch.__version__}")
    print(f"{'measure':34s} {'ours':>10s} {'ref path':>10s} {'x path':>7s} {'x spec':>12s}")
    for row in result["forward"]:
        print(f"{'forward B=%d (s/frame)' % row['batch']:34s} {row['ours_s_per_frame']:10.3f} "
              f"{row.get('reference_path_s_per_frame', float('nan')):10.3f} "
              f"{row.get('speedup_vs_reference_path', float('nan')):7.2f} {row['speedup_vs_spec_reference']:12.2f}")
    for step in result["train_step"]:
        spec = step["speedup_vs_spec_reference"]
        print(f"{'train step B=8 (s/step)':34s} {step['ours_s_per_step']:10.3f} "
              f"{step.get('reference_path_s_per_step', float('nan')):10.3f} "
              f"{step.get('speedup_vs_reference_path', float('nan')):7.2f} {spec[0]:5.1f}-{spec[1]:<5.1f}")
    for row in result.get("demo_candidates", []):
        print(f"demo candidate d={row['d_model']} L={row['nlayers']} h={row['nhead']} map {row['map']}: "
              f"{row['ours_s_per_step']:.3f} s per B=8 step")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
