"""Benchmark of the ``generate`` stage: where one worker's time goes, bytes per sample, scaling.

Runs one real generate unit (synthetic scene, random-weight encoder and head of the chosen size,
no Ray) and reports samples/s, the compute share (encoder + head forwards) against the rest
(decode/augment and encode/write threads overlap with it; the overhead is wall minus compute), bytes
per sample on disk, and the time for the paper's 900 heads x ~500 query frames x 17 samples on K
workers at the measured rate. Also measures the shard encoding on synthetic SC maps with known noise
(bytes/sample and max error), the evidence for the encoding in ``pipelines/store/shards.py``.

    .venv/bin/python benchmarks/generate.py                       # paper size: 480x640, 16 variants
    .venv/bin/python benchmarks/generate.py --short-side 96 --head-width 128 --frames 6

Prints a table and writes ``bench_out/generate.json``. The unit runs ``--repeats`` times (default 5):
the breakdown is the median run's, samples/s its median with the min-max over the runs.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch

from marepo.ace.encoder import Encoder
from marepo.ace.head import Head, HeadConfig
from marepo.checkpoints import save_ace_encoder, save_ace_head
from marepo.datasets import read_scene
from marepo.datasets.synth import SynthConfig, generate_dataset
from marepo.device import pick_device
from marepo.image import PreprocessConfig
from marepo.timing import DEFAULT_REPEATS
from pipelines.stages import generate
from pipelines.store import markers, shards
from pipelines.store.storage import Storage
from pipelines.store.units import Fingerprint, Unit

PAPER_HEADS = 900
PAPER_QUERY_FRAMES = 500  # ~500 query frames per scan (docs/reference.md, 2.3)
REFERENCE_BYTES_PER_VARIANT = 125_000  # the official .npy/.txt/.jpg files (docs/reference.md, 2.3)


def encoding_table(rng: np.random.Generator, h: int = 60, w: int = 80, n: int = 64) -> list[dict]:
    """Bytes/sample and max error of the shard encoding on SC maps of slanted planes with noise."""
    u, v = np.meshgrid(8 * np.arange(w) + 4.0, 8 * np.arange(h) + 4.0)
    out = []
    for noise in (0.005, 0.02, 0.10):
        maps, masks = [], []
        for k in range(n):
            depth = 3 + 10 * rng.random() + 0.02 * u + 0.01 * v
            depth = np.where(u > 320, 0.6 * depth, depth)
            pts = np.stack([(u - 320) / 525 * depth, (v - 240) / 525 * depth, depth])
            maps.append(pts + rng.uniform(-20, 20, (3, 1, 1)) + rng.normal(0, noise, pts.shape))
            mask = np.ones((1, h, w), bool)
            if k % 2:
                mask[:, :, : rng.integers(1, 20)] = False
            masks.append(mask)
        sc, mask = np.stack(maps), np.stack(masks)
        K = np.tile(np.array([[525.0, 0, 320], [0, 525.0, 240], [0, 0, 1]]), (n, 1, 1))
        table = shards.encode_rows("s", "orig", [str(i) for i in range(n)], np.zeros(n), sc, mask, K,
                                   np.tile(np.eye(4), (n, 1, 1)), np.zeros(3), "fp")
        data = shards.table_to_parquet_bytes(table)
        back = shards.decode_batch(shards.parquet_bytes_to_table(data))["sc_b3hw"]
        err = np.abs(back - sc * mask).max()
        out.append({"noise_m": noise, "bytes_per_sample": len(data) / n, "max_error_mm": float(err * 1000),
                    "raw_float32_bytes": 3 * h * w * 4})
    return out


def make_scene(root: Path, short_side: int, frames: int) -> Path:
    width, height = (540, 720) if short_side == 480 else (short_side, short_side * 4 // 3)
    generate_dataset(SynthConfig(scenes=1, frames_per_scan=frames, width=width, height=height), "mapfree", root)
    return root


def run(args) -> dict:
    torch.manual_seed(0)
    device = pick_device(args.device)
    work = Path(tempfile.mkdtemp(prefix="bench-generate-"))
    data_root = make_scene(work / "data", args.short_side, args.frames)
    scene = read_scene(data_root / "s00000", "mapfree")
    storage = Storage.from_uri(work / "run")
    enc_buf, head_buf = io.BytesIO(), io.BytesIO()
    save_ace_encoder(Encoder(), enc_buf)
    mean = np.mean([f.pose_c2w_44[:3, 3] for f in scene.scans[0].frames], axis=0)
    save_ace_head(Head(HeadConfig(width=args.head_width), mean_3=torch.as_tensor(mean, dtype=torch.float32)), head_buf)
    storage.write_bytes(generate.ENCODER_KEY, enc_buf.getvalue())
    storage.write_bytes(generate.head_key("s00000", "orig"), head_buf.getvalue())
    crop = (args.short_side, args.short_side * 4 // 3)
    gen = generate.GenerateConfig(variants=args.variants, crop_height=crop[0], crop_width=crop[1],
                                  batch_size=args.batch_size, rows_per_shard=args.rows_per_shard,
                                  num_cpus=args.threads, device=str(device), precision=args.precision)
    pre = PreprocessConfig(short_side=args.short_side)
    payload = {"dataset": str(data_root), "scene_prefix": "s00000", "layout": "mapfree", "seed": 0,
               "encoder_sha256": hashlib.sha256(enc_buf.getvalue()).hexdigest(),
               "head_sha256": hashlib.sha256(head_buf.getvalue()).hexdigest()}
    unit = Unit("generate", "s00000", "orig", Fingerprint({"bench": "1"}), payload)
    stage = generate.stage_def(SimpleNamespace(generate=gen, preprocess=pre))
    t0 = time.perf_counter()
    generate.cached_encoder(storage, payload["encoder_sha256"], device)
    encoder_load_s = time.perf_counter() - t0
    runs = []
    for _ in range(args.repeats):
        markers.clean_unit(storage, unit, stage.outputs(unit))
        markers.run_unit(stage, unit, storage)
        marker = storage.read_json(markers.marker_key("generate", unit.name))
        runs.append(marker)
    # The run of median wall clock gives the breakdown; the spread is the fastest and slowest runs'.
    walls = sorted(m["info"]["timings"]["wall_s"] for m in runs)
    median_run = sorted(runs, key=lambda m: m["info"]["timings"]["wall_s"])[(len(runs) - 1) // 2]
    t = median_run["info"]["timings"]
    samples = median_run["rows"]
    rate = samples / t["wall_s"]
    overhead = (t["wall_s"] - t["compute_s"]) / t["compute_s"]
    per_head = PAPER_QUERY_FRAMES * (1 + 16)
    scaling = {k: PAPER_HEADS * per_head / (k * rate) / 3600 for k in (1, 8, 64)}
    return {
        "device": str(device), "threads": args.threads, "short_side": args.short_side,
        "map_hw": list(shards.decode_batch(storage.read_parquet(median_run["objects"][0]["key"]))["sc_b3hw"].shape[2:]),
        "head_width": args.head_width, "variants": args.variants, "frames": args.frames, "samples": samples,
        "batch_size": args.batch_size, "precision": args.precision,
        "encoder_load_s": encoder_load_s, "wall_s": t["wall_s"], "compute_s": t["compute_s"],
        "decode_augment_s": t["decode_augment_s"], "encode_write_s": t["encode_write_s"],
        "compute_wait_s": t["compute_wait_s"], "samples_per_s": rate,
        "samples_per_s_spread": [samples / walls[-1], samples / walls[0]], "repeats": len(runs),
        "compute_share": t["compute_s"] / t["wall_s"], "overhead_vs_compute": overhead,
        "bytes_per_sample": median_run["bytes"] / samples,
        "reference_bytes_ratio": REFERENCE_BYTES_PER_VARIANT / (median_run["bytes"] / samples),
        "hours_900_heads_on_k_workers": scaling,
        "encoding": encoding_table(np.random.default_rng(0)),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--short-side", type=int, default=480)
    parser.add_argument("--frames", type=int, default=3)
    parser.add_argument("--variants", type=int, default=16)
    parser.add_argument("--head-width", type=int, default=512)
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--rows-per-shard", type=int, default=1024)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="auto")
    parser.add_argument("--precision", default="fp32", choices=["fp32", "bf16", "fp16"],
                        help="encoder + head autocast (fp16: CUDA only)")
    parser.add_argument("--repeats", type=int, default=DEFAULT_REPEATS,
                        help="unit runs (the median run reported, with the min-max of samples/s)")
    parser.add_argument("--out", default="bench_out/generate.json")
    args = parser.parse_args()
    result = run(args)
    print(f"generate benchmark ({result['device']}, {result['threads']} threads, "
          f"short side {result['short_side']} -> map {result['map_hw']}, head width {result['head_width']})")
    lo, hi = result["samples_per_s_spread"]
    rows = [("samples", f"{result['samples']}"),
            (f"samples/s per worker (median of {result['repeats']})", f"{result['samples_per_s']:.2f} ({lo:.2f}-{hi:.2f})"),
            ("wall s", f"{result['wall_s']:.2f}"), ("network compute s", f"{result['compute_s']:.2f}"),
            ("decode+augment s (overlapped)", f"{result['decode_augment_s']:.2f}"),
            ("encode+write s (overlapped)", f"{result['encode_write_s']:.2f}"),
            ("compute share of wall", f"{100 * result['compute_share']:.1f} %"),
            ("overhead vs compute (target <= 15 %)", f"{100 * result['overhead_vs_compute']:.1f} %"),
            ("bytes/sample", f"{result['bytes_per_sample']:.0f}"),
            ("reference bytes/variant / ours", f"{result['reference_bytes_ratio']:.1f}x"),
            ("encoder load s (once per worker)", f"{result['encoder_load_s']:.2f}")]
    rows += [(f"900 heads x 8500 samples on {k} workers, h", f"{h:.1f}")
             for k, h in result["hours_900_heads_on_k_workers"].items()]
    width = max(len(r[0]) for r in rows)
    for name, value in rows:
        print(f"  {name:<{width}}  {value}")
    print("shard encoding of 60x80 SC maps (64 rows/file):")
    for e in result["encoding"]:
        print(f"  noise {e['noise_m'] * 100:>4.1f} cm: {e['bytes_per_sample'] / 1024:6.2f} KB/sample, "
              f"max error {e['max_error_mm']:.3f} mm (raw float32 {e['raw_float32_bytes'] / 1024:.1f} KB)")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
