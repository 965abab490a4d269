"""ACE component speed on this machine, as ratios to the reference CPU figures
(docs/reference.md, 4).

    .venv/bin/python benchmarks/ace.py [--repeats 5] [--buffer-images 6] [--only ransac,head]

Measures, in one run: encoder forward at 480x640; one head training step at batch 5120 (ours: flat
matrix products; reference-style: the fake (b/512, 512, 16, 32) image through 1x1 convs, with the
optimiser built over encoder + head as the reference does; ours also in bf16, as
``mapping.precision: bf16`` runs it); buffer fill (augmented 480-px frames:
images/s and entries/s, ours vs reference-style per-entry K/K^-1/pose storage); RANSAC per frame on a
60x80 map with 40% outliers (ours vs OpenCV's solvePnPRansac + LM refinement, the pure-Python
alternative to a compiled DSAC*). Prints a table and writes bench_out/ace.json. Medians over ``--repeats``.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"  # one thread: CPU time then equals the uncontended wall-clock time

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402

from marepo.ace.buffer import AugmentConfig, augment_view, cell_mask, fill_buffer  # noqa: E402
from marepo.ace.encoder import Encoder  # noqa: E402
from marepo.ace.head import Head, HeadConfig  # noqa: E402
from marepo.ace.mapping import MappingConfig, make_optimizer, reprojection_loss  # noqa: E402
from marepo.ace.ransac import RansacConfig, relocalize  # noqa: E402
from marepo.datasets.scene import Frame  # noqa: E402
from marepo.device import autocast, native_bf16  # noqa: E402
from marepo.geometry import cell_centres_uv, make_K, make_pose, quat_wxyz_to_rotmat  # noqa: E402
from marepo.image import PreprocessConfig, load_gray  # noqa: E402

CPU = torch.device("cpu")

REFERENCE = {  # docs/reference.md, 4: a 2-core x86 CPU, torch 2.13 CPU, fp32, 2 threads
    "encoder_fwd_480x640_s": (0.255, 0.255),
    "head_train_step_b5120_s": (0.30, 0.39),
    "buffer_fill_s_per_image": (0.307, 0.307),  # "~40 min" for ~7,813 augmented passes
    "ransac_per_frame_s": (0.012, 0.012),       # compiled DSAC* (poselib 15-30 ms, OpenCV ~30 ms)
}


def median_time(fn, repeats: int, warmup: int = 1) -> float:
    """Median process CPU time of ``fn``: on a shared machine, what the code costs on the cores it gets
    (with one thread it is the uncontended wall-clock time); wall clock is at the mercy of other jobs."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.process_time()
        fn()
        times.append(time.process_time() - t0)
    return statistics.median(times)


def bench_encoder(repeats: int) -> dict:
    enc = Encoder().eval()
    x = torch.randn(1, 1, 480, 640)
    with torch.no_grad():
        return {"ours": median_time(lambda: enc(x), repeats)}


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
    head = Head(HeadConfig())
    opt, _ = make_optimizer(head.parameters(), cfg, 1000)

    def ours(precision: str = "fp32", features=f):
        with autocast(CPU, precision):
            sc = head.forward_flat(features)
        loss, _ = reprojection_loss(sc.float(), uv, w2c, K, K_inv, 25.0, cfg)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    ref_head, enc = Head(HeadConfig()), Encoder()
    ref_opt, _ = make_optimizer(list(enc.parameters()) + list(ref_head.parameters()), cfg, 1000)

    def conv_relu(name, x):
        layer = getattr(ref_head, name)
        return F.relu(F.conv2d(x, layer.weight, layer.bias))

    def reference_style():
        res = f.view(B // 512, 16, 32, 512).permute(0, 3, 1, 2)  # the reference's fake image
        res = res + conv_relu("res3_conv3", conv_relu("res3_conv2", conv_relu("res3_conv1", res)))
        res = res + conv_relu("0c2", conv_relu("0c1", conv_relu("0c0", res)))
        s = F.conv2d(conv_relu("fc2", conv_relu("fc1", res)), ref_head.fc3.weight, ref_head.fc3.bias)
        h = torch.clamp(F.softplus(s[:, 3:], beta=float(ref_head.h_beta)) + 0.25, max=100.0)
        sc = (s[:, :3] / h + ref_head.mean).permute(0, 2, 3, 1).reshape(-1, 3)
        loss, _ = reprojection_loss(sc, uv, w2c, K, K_inv, 25.0, cfg)
        ref_opt.zero_grad(set_to_none=True)
        loss.backward()
        ref_opt.step()

    # bf16 as mapping.precision=bf16 runs it: features stored in bf16, head under autocast, fp32 weights.
    f_bf16 = f.to(torch.bfloat16)
    return {"ours": median_time(ours, repeats), "reference_style": median_time(reference_style, repeats),
            "ours_bf16": median_time(lambda: ours("bf16", f_bf16), repeats)}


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

        t_ours = median_time(ours, repeats, warmup=0) / images
        t_ref = median_time(reference_style, repeats, warmup=0) / images
    return {"ours": t_ours, "reference_style": t_ref, "entries_per_s_ours": 1024 / t_ours}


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

    return {"ours": median_time(lambda: relocalize(sc, K, RansacConfig()), repeats),
            "opencv_ransac_refine": median_time(opencv, repeats)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--buffer-images", type=int, default=6)
    parser.add_argument("--only", default="", help="comma-separated subset: encoder,head,buffer,ransac")
    args = parser.parse_args()
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    benches = {"encoder": ("encoder_fwd_480x640_s", lambda: bench_encoder(args.repeats)),
               "head": ("head_train_step_b5120_s", lambda: bench_head_step(args.repeats)),
               "buffer": ("buffer_fill_s_per_image", lambda: bench_buffer(max(1, args.repeats // 2), args.buffer_images)),
               "ransac": ("ransac_per_frame_s", lambda: bench_ransac(args.repeats * 4))}
    chosen = args.only.split(",") if args.only else list(benches)
    unknown = set(chosen) - set(benches)
    if unknown:
        parser.error(f"--only: unknown {sorted(unknown)}; expected a subset of {list(benches)}")
    results = {benches[name][0]: benches[name][1]() for name in chosen}
    print(f"{'measurement':28s} {'ours':>10s} {'ref-style':>10s} {'reference':>13s} {'ours/ref':>12s}")
    for name, res in results.items():
        lo, hi = REFERENCE[name]
        other = res.get("reference_style", res.get("opencv_ransac_refine", float("nan")))
        ref_txt = f"{lo * 1e3:.0f}" + (f"-{hi * 1e3:.0f}" if hi != lo else "") + " ms"
        ratio = f"{res['ours'] / hi:.2f}" + (f"-{res['ours'] / lo:.2f}" if hi != lo else "")
        res["reference_s"], res["ratio_to_reference"] = [lo, hi], [res["ours"] / hi, res["ours"] / lo]
        print(f"{name:28s} {res['ours'] * 1e3:8.1f}ms {other * 1e3:8.1f}ms {ref_txt:>13s} {ratio:>12s}")
        if "ours_bf16" in res:
            print(f"{name + ' bf16':28s} {res['ours_bf16'] * 1e3:8.1f}ms {'':>10s} {ref_txt:>13s} "
                  f"{res['ours_bf16'] / hi:.2f}-{res['ours_bf16'] / lo:.2f}   (native bf16: {native_bf16()['native']})")
    out = Path("bench_out")
    out.mkdir(exist_ok=True)
    meta = {"threads": 1, "timer": "process CPU time", "torch": torch.__version__, "machine": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(), "cpu": native_bf16()}
    (out / "ace.json").write_text(json.dumps({"meta": meta, "results": results}, indent=2) + "\n")


if __name__ == "__main__":
    main()
