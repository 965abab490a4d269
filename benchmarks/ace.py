"""ACE component speed on this machine, as ratios to the reference CPU figures
(docs/reference.md, 4).

    .venv/bin/python benchmarks/ace.py [--repeats 5] [--buffer-images 6] [--only ransac,head]

Measures, in one run: encoder forward at 480x640; one head training step at batch 5120 in both of the
head's formulations (ours: flat matrix products, ``Head.forward_flat``; reference-style: the fake
(b/512, 512, 16, 32) image through 1x1 convs, ``Head.forward_conv``, with the optimiser built over
encoder + head as the reference does), each in fp32 and in bf16 (as ``mapping.precision: bf16`` runs
it), and the formulation ``mapping.head_formulation: auto`` would take from these timings (conv only
if faster beyond the spread); buffer fill (augmented 480-px frames:
images/s and entries/s, ours vs reference-style per-entry K/K^-1/pose storage); RANSAC per frame on a
60x80 map with 40% outliers (ours vs OpenCV's solvePnPRansac + LM refinement, the pure-Python
alternative to a compiled DSAC*). Prints a table and writes bench_out/ace.json. Every figure is the
median of ``--repeats`` (default 5; RANSAC 4x as many) process-CPU-time repeats with the min-max
spread, the variants of one measurement interleaved (marepo.timing).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"  # one thread: CPU time then equals the uncontended wall-clock time

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import tempfile  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from marepo.ace.buffer import AugmentConfig, augment_view, cell_mask, fill_buffer  # noqa: E402
from marepo.ace.encoder import Encoder  # noqa: E402
from marepo.ace.head import Head, HeadConfig  # noqa: E402
from marepo.ace.mapping import MappingConfig, make_optimizer, reprojection_loss  # noqa: E402
from marepo.ace.ransac import RansacConfig, relocalize  # noqa: E402
from marepo.datasets.scene import Frame  # noqa: E402
from marepo.device import autocast, native_bf16  # noqa: E402
from marepo.geometry import cell_centres_uv, make_K, make_pose, quat_wxyz_to_rotmat  # noqa: E402
from marepo.image import PreprocessConfig, load_gray  # noqa: E402
from marepo.timing import DEFAULT_REPEATS, faster_beyond_spread, interleaved, spread_text  # noqa: E402

CPU = torch.device("cpu")

REFERENCE = {  # docs/reference.md, 4: a 2-core x86 CPU, torch 2.13 CPU, fp32, 2 threads
    "encoder_fwd_480x640_s": (0.255, 0.255),
    "head_train_step_b5120_s": (0.30, 0.39),
    "buffer_fill_s_per_image": (0.307, 0.307),  # "~40 min" for ~7,813 augmented passes
    "ransac_per_frame_s": (0.012, 0.012),       # compiled DSAC* (poselib 15-30 ms, OpenCV ~30 ms)
}


def cpu_stats(variants: dict, repeats: int, warmup: int = 1, scale: float = 1.0) -> dict[str, dict]:
    """Interleaved repeats of each variant: ``{name: {median, min, max, repeats}}`` of process CPU time
    (times ``scale``): on a shared machine, what the code costs on the cores it gets (with one thread it
    is the uncontended wall-clock time); wall clock is at the mercy of other jobs."""
    timings = interleaved(variants, repeats, warmup)
    return {name: t.stats("cpu", scale) for name, t in timings.items()}


def bench_encoder(repeats: int) -> dict:
    enc = Encoder().eval()
    x = torch.randn(1, 1, 480, 640)
    with torch.no_grad():
        return cpu_stats({"ours": lambda: enc(x)}, repeats)


def _step_data(B: int):
    g = torch.Generator().manual_seed(0)
    f = torch.randn(B, 512, generator=g)
    uv = torch.rand(B, 2, generator=g) * torch.tensor([640.0, 480.0])
    w2c = torch.eye(4)[:3].expand(B, 3, 4).contiguous()
    K = torch.tensor(make_K(525.0, 525.0, 320.0, 240.0), dtype=torch.float32).expand(B, 3, 3).contiguous()
    return f, uv, w2c, K, torch.linalg.inv(K)


def bench_head_step(repeats: int) -> dict:
    cfg, B = MappingConfig(), 5120
    f, uv, w2c, K, K_inv = _step_data(B)
    f_bf16 = f.to(torch.bfloat16)  # bf16 as mapping.precision=bf16 runs it: features stored in bf16

    def step(forward, opt, precision: str):
        def run() -> None:
            with autocast(CPU, precision):
                sc = forward(f if precision == "fp32" else f_bf16)
            loss, _ = reprojection_loss(sc.float(), uv, w2c, K, K_inv, 25.0, cfg)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        return run

    head, ref_head, enc = Head(HeadConfig()), Head(HeadConfig()), Encoder()
    opt, _ = make_optimizer(head.parameters(), cfg, 1000)
    ref_opt, _ = make_optimizer(list(enc.parameters()) + list(ref_head.parameters()), cfg, 1000)
    variants = {"ours": step(head.forward_flat, opt, "fp32"),
                "reference_style": step(ref_head.forward_conv, ref_opt, "fp32"),
                "ours_bf16": step(head.forward_flat, opt, "bf16"),
                "reference_style_bf16": step(ref_head.forward_conv, ref_opt, "bf16")}
    stats = cpu_stats(variants, repeats)
    # mapping.head_formulation=auto's rule (marepo.ace.formulation) applied to these timings
    stats["formulation"] = {p: "conv" if faster_beyond_spread(stats["reference_style" + s], stats["ours" + s]) else "flat"
                            for p, s in (("fp32", ""), ("bf16", "_bf16"))}
    return stats


def bench_buffer(repeats: int, images: int) -> dict:
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        frames = []
        for i in range(4):
            path = Path(tmp) / f"frame_{i}.jpg"
            noise = cv2.GaussianBlur(rng.integers(0, 255, (480, 640), dtype=np.uint8), (5, 5), 1.5)
            cv2.imwrite(str(path), noise)
            frames.append(Frame(f"frame_{i}", path, 640, 480, make_K(525.0, 525.0, 320.0, 240.0), np.eye(4)))
        enc = Encoder().eval()
        pre, aug = PreprocessConfig(short_side=480), AugmentConfig()
        size = images * 1024

        def ours():
            fill_buffer(frames, enc, pre, aug, size, 1024, np.random.default_rng(1), torch.Generator().manual_seed(1),
                        torch.device("cpu"), precision="fp32")

        def reference_style():
            # Per-entry K, K^-1 and pose copies, as the reference's buffer stores them.
            r, g = np.random.default_rng(1), torch.Generator().manual_seed(1)
            store = []
            for n in range(images):
                fr = frames[n % len(frames)]
                view = augment_view(load_gray(fr.image_path), fr.K_33, fr.pose_c2w_44, pre, aug, r)
                with torch.no_grad():
                    feat = enc(view.image_1hw[None])
                _, C, h, w = feat.shape
                valid = cell_mask(view.mask_hw, h, w).flatten()
                idx = torch.multinomial(valid.float(), 1024, replacement=True, generator=g)
                K = torch.tensor(view.K_33, dtype=torch.float32)
                store.append((feat[0].reshape(C, -1).T[idx], K.expand(1024, 3, 3).clone(),
                              torch.linalg.inv(K).expand(1024, 3, 3).clone(),
                              torch.tensor(view.pose_c2w_44[:3], dtype=torch.float32).expand(1024, 3, 4).clone()))
            torch.cat([s[0] for s in store]), torch.cat([s[1] for s in store])

        stats = cpu_stats({"ours": ours, "reference_style": reference_style}, repeats, warmup=0, scale=1 / images)
    stats["entries_per_s_ours"] = 1024 / stats["ours"]["median"]
    return stats


def bench_ransac(repeats: int) -> dict:
    rng = np.random.default_rng(0)
    h, w = 60, 80
    K = make_K(525.0, 525.0, 320.0, 240.0)
    q = rng.normal(size=4)
    pose = make_pose(quat_wxyz_to_rotmat(q / np.linalg.norm(q)), rng.uniform(-3, 3, 3))
    uv = cell_centres_uv(h, w).reshape(-1, 2)
    depth = rng.uniform(1.0, 10.0, h * w)
    X_c = np.concatenate([(uv - K[:2, 2]) / K[0, 0] * depth[:, None], depth[:, None]], axis=1)
    X_w = X_c @ pose[:3, :3].T + pose[:3, 3]
    bad = rng.random(h * w) < 0.4
    X_w[bad] += rng.normal(0, 2.0, (int(bad.sum()), 3))
    sc = X_w.T.reshape(3, h, w)

    def opencv():
        ok, rvec, tvec, inl = cv2.solvePnPRansac(X_w, uv, K, None, iterationsCount=64, reprojectionError=10.0,
                                                 flags=cv2.SOLVEPNP_P3P)
        cv2.solvePnPRefineLM(X_w[inl[:, 0]], uv[inl[:, 0]], K, None, rvec, tvec)

    return cpu_stats({"ours": lambda: relocalize(sc, K, RansacConfig()), "opencv_ransac_refine": opencv}, repeats)


def print_table(results: dict) -> None:
    """One row per variant: median (min-max) CPU time, the reference figure and the ratio to it; each
    measurement's ``ratio_to_reference`` is added to ``results``."""
    print(f"{'measurement':42s} {'median (min-max) CPU time':>30s} {'reference':>11s} {'ratio':>11s}")
    for name, res in results.items():
        lo, hi = REFERENCE[name]
        ref_txt = f"{lo * 1e3:.0f}" + (f"-{hi * 1e3:.0f}" if hi != lo else "") + " ms"
        res["reference_s"], res["ratio_to_reference"] = [lo, hi], [res["ours"]["median"] / hi, res["ours"]["median"] / lo]
        for variant, stats in res.items():
            if not isinstance(stats, dict) or "median" not in stats:
                continue
            ratio = f"{stats['median'] / hi:.2f}" + (f"-{stats['median'] / lo:.2f}" if hi != lo else "")
            print(f"{name + ' ' + variant:42s} {spread_text(stats):>30s} {ref_txt:>11s} {ratio:>11s}")
        if "formulation" in res:
            print(f"head formulation by the auto rule (conv only if faster beyond the spread): "
                  f"fp32 {res['formulation']['fp32']}, bf16 {res['formulation']['bf16']} "
                  f"(native bf16: {native_bf16()['native']})")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=DEFAULT_REPEATS, help="timed repeats per variant (median, min-max)")
    parser.add_argument("--buffer-images", type=int, default=6)
    parser.add_argument("--only", default="", help="comma-separated subset: encoder,head,buffer,ransac")
    args = parser.parse_args()
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    benches = {"encoder": ("encoder_fwd_480x640_s", lambda: bench_encoder(args.repeats)),
               "head": ("head_train_step_b5120_s", lambda: bench_head_step(args.repeats)),
               "buffer": ("buffer_fill_s_per_image", lambda: bench_buffer(args.repeats, args.buffer_images)),
               "ransac": ("ransac_per_frame_s", lambda: bench_ransac(args.repeats * 4))}
    chosen = args.only.split(",") if args.only else list(benches)
    unknown = set(chosen) - set(benches)
    if unknown:
        parser.error(f"--only: unknown {sorted(unknown)}; expected a subset of {list(benches)}")
    results = {benches[name][0]: benches[name][1]() for name in chosen}
    print_table(results)
    out = Path("bench_out")
    out.mkdir(exist_ok=True)
    meta = {"threads": 1, "timer": "process CPU time", "repeats": args.repeats, "interleaved": True,
            "load": os.getloadavg(), "torch": torch.__version__, "machine": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(), "cpu": native_bf16()}
    (out / "ace.json").write_text(json.dumps({"meta": meta, "results": results}, indent=2) + "\n")


if __name__ == "__main__":
    main()
