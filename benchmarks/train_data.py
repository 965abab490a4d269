"""The training data path at the paper's layout, on S3 with emulated latency: is a GPU kept fed?

    .venv/bin/python benchmarks/train_data.py [--heads 3] [--shards-per-head 2] [--latency-ms 10,50]
                                              [--window 120] [--step-s 0.82]

Paper layout per sample: 60x80 maps, the original + 16 variants per frame, 60 frames (1,020 rows)
per shard, as ``generate`` writes them (:mod:`pipelines.store.shards`, a row group per sample), of
synthetic correspondences (:mod:`marepo.regressor.synthetic`). The shards live on SeaweedFS S3 on
loopback behind :class:`benchmarks.latency_proxy.LatencyProxy`, which delays every request by
``--latency-ms`` and counts the bytes it returns. One rank (world size 1) reads its epoch plan
through :func:`pipelines.stages.train_data.iterate_batches` with batches of 8 (the official marepo
recipe's per-GPU batch). Per latency it measures:

* loader samples/s: an epoch consumed as fast as it comes (decoding included, no model, cache off),
  after its first batch (the epoch's start-up; with it in the JSON);
* stall: an epoch consumed by a stand-in trainer that spends ``--step-s`` per batch (default 0.82 s,
  the official marepo recipe's step: 150 epochs of ~450 k samples in ~10 days on 8 V100 at 8 per GPU,
  i.e. ~9.8 samples/s per GPU); stall = time waiting for a batch after the first, over the steps' time
  (the first batch, the epoch's start-up, is reported apart);
* bytes read from S3 per used sample over its stored size (the shard bytes over the rows), cache off;
* with the node-local cache (``train.shard_cache_gb``): S3 bytes of epoch 2 over epoch 1.

Prints a table and writes bench_out/train_data.json. Targets: loader >= 3x the recipe's per-GPU rate,
stall <= 5 % of the step time, <= 2x the stored bytes per used sample, epoch 2 <= 1 % of epoch 1.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from urllib.parse import urlparse

import numpy as np
import pyarrow as pa

# Run as a script (python benchmarks/X.py), the repository root is not on the path for `benchmarks.`.
if str(Path(__file__).resolve().parents[1]) not in sys.path:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.latency_proxy import LatencyProxy  # noqa: E402
from marepo.regressor.synthetic import random_correspondences  # noqa: E402
from orchestration.services import SeaweedS3Server  # noqa: E402
from pipelines.stages import train_data  # noqa: E402
from pipelines.store import manifest as manifest_lib  # noqa: E402
from pipelines.store import shards  # noqa: E402
from pipelines.store.shard_cache import ShardCache  # noqa: E402
from pipelines.store.storage import Storage  # noqa: E402

MAP_H, MAP_W, VERSIONS, FRAMES_PER_SHARD = 60, 80, 17, 60
BATCH = 8  # the official marepo recipe: 8 per GPU
# The official marepo recipe: 150 epochs x ~450 k frames at batch 64 on 8 V100 in ~10 days.
RECIPE_SAMPLES_PER_S_PER_GPU = 150 * 450_000 / (10 * 86_400) / 8


def write_shards(storage, heads: int, shards_per_head: int, seed: int = 0) -> pa.Table:
    """``heads`` heads of ``shards_per_head`` paper-layout shards each, and their generate manifest."""
    rng = np.random.default_rng(seed)
    rows = {name: [] for name in manifest_lib.MANIFEST_SCHEMA.names}
    for h in range(heads):
        scene = f"s{h:05d}"
        for part in range(shards_per_head):
            n = FRAMES_PER_SHARD * VERSIONS
            batch = random_correspondences(rng, n, MAP_H, MAP_W, rot_deg=180.0)
            frames = [f"frame_{part * FRAMES_PER_SHARD + f:05d}" for f in range(FRAMES_PER_SHARD) for _ in range(VERSIONS)]
            table = shards.encode_rows(scene, "orig", frames, np.tile(np.arange(VERSIONS) - 1, FRAMES_PER_SHARD),
                                       batch["sc_b3hw"], batch["mask_b1hw"], batch["K_b33"], batch["pose_c2w_b44"],
                                       np.zeros(3), "bench")
            data = shards.table_to_parquet_bytes(table)
            key = f"shards/{scene}/orig/part-{part:05d}.parquet"
            storage.write_bytes(key, data)
            for name, value in (("unit", f"generate/{scene}.orig"), ("scene", scene), ("direction", "orig"),
                                ("key", key), ("rows", n), ("bytes", len(data)),
                                ("sha256", hashlib.sha256(data).hexdigest()), ("fingerprint", "bench"),
                                ("frames", frames[::VERSIONS]), ("frame_row_start", list(range(0, n, VERSIONS))),
                                ("variants_per_frame", VERSIONS)):
                rows[name].append(value)
    return pa.Table.from_pydict(rows, schema=manifest_lib.MANIFEST_SCHEMA)


def consume(batches, step_s: float) -> dict:
    """Drain ``batches``, spending ``step_s`` per batch as a trainer would; waits and rate."""
    waits, samples = [], 0
    t_start = t = time.perf_counter()
    for batch in batches:
        waits.append(time.perf_counter() - t)
        samples += len(batch["frame"])
        if step_s:
            time.sleep(step_s)  # the stand-in for a GPU step
        t = time.perf_counter()
    wall = time.perf_counter() - t_start
    return {"samples": samples, "wall_s": wall, "samples_per_s": samples / wall, "first_batch_s": waits[0],
            # after the first batch (the epoch's start-up: once per ~7,000 steps at the paper's size)
            "steady_samples_per_s": (samples - BATCH) / max(wall - waits[0], 1e-9),
            "stall_s": sum(waits[1:]), "steps": len(waits)}


def epoch(storage, index, proxy: LatencyProxy, epoch_no: int, window: int, step_s: float = 0.0,
          cache: ShardCache | None = None) -> dict:
    plan = train_data.epoch_plan(index, seed=0, epoch=epoch_no, world_size=1, rank=0, shuffle_window=window)
    proxy.reset()
    out = consume(train_data.iterate_batches(storage, index, plan, BATCH, window=window, cache=cache), step_s)
    out.update(s3_requests=proxy.requests, s3_bytes=proxy.bytes_out)
    return out


def run(args, storage, index, proxy: LatencyProxy, stored_per_sample: float, tmp: Path) -> dict:
    out: dict = {}
    for ms in (float(v) for v in args.latency_ms.split(",")):
        proxy.delay_s = ms / 1000
        fast = epoch(storage, index, proxy, 0, args.window)
        timed = epoch(storage, index, proxy, 1, args.window, step_s=args.step_s)
        cache = ShardCache(tmp / f"cache-{ms:g}", 10**10, keep=index.shard_sha256)
        first = epoch(storage, index, proxy, 2, args.window, cache=cache)
        second = epoch(storage, index, proxy, 3, args.window, cache=cache)
        out[f"{ms:g}ms"] = {
            "loader_samples_per_s": fast["steady_samples_per_s"],
            "loader_samples_per_s_with_startup": fast["samples_per_s"],
            "loader_over_recipe_gpu": fast["steady_samples_per_s"] / RECIPE_SAMPLES_PER_S_PER_GPU,
            "stall_over_step_time": timed["stall_s"] / (timed["steps"] * args.step_s),
            "first_batch_s": timed["first_batch_s"],
            "read_over_stored_per_used_sample": fast["s3_bytes"] / fast["samples"] / stored_per_sample,
            "s3_requests_per_used_sample": fast["s3_requests"] / fast["samples"],
            "cache_epoch1_s3_bytes": first["s3_bytes"], "cache_epoch2_s3_bytes": second["s3_bytes"],
            "cache_epoch2_over_epoch1": second["s3_bytes"] / first["s3_bytes"],
            "cache_epoch2_samples_per_s": second["steady_samples_per_s"],
            "epochs": {"fast": fast, "timed": timed, "cache_1": first, "cache_2": second},
        }
    return out


def print_table(out: dict) -> None:
    print(f"recipe GPU consumption: {RECIPE_SAMPLES_PER_S_PER_GPU:.2f} samples/s (step {out['step_s']} s, batch {BATCH})")
    print(f"{'latency':<8} {'samples/s':>10} {'x GPU':>7} {'stall %':>8} {'1st batch s':>11} "
          f"{'read/stored':>11} {'req/sample':>10} {'ep2/ep1 %':>9} {'ep2 samples/s':>13}")
    for name, r in out["latency"].items():
        print(f"{name:<8} {r['loader_samples_per_s']:>10.1f} {r['loader_over_recipe_gpu']:>7.1f} "
              f"{100 * r['stall_over_step_time']:>8.2f} {r['first_batch_s']:>11.2f} "
              f"{r['read_over_stored_per_used_sample']:>11.2f} {r['s3_requests_per_used_sample']:>10.2f} "
              f"{100 * r['cache_epoch2_over_epoch1']:>9.3f} {r['cache_epoch2_samples_per_s']:>13.1f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--heads", type=int, default=3)
    parser.add_argument("--shards-per-head", type=int, default=2)
    parser.add_argument("--latency-ms", default="10,50")
    parser.add_argument("--window", type=int, default=120, help="read/shuffle window, samples")
    parser.add_argument("--step-s", type=float, default=round(BATCH / RECIPE_SAMPLES_PER_S_PER_GPU, 2),
                        help="the stand-in trainer's seconds per batch of 8 (default: the official marepo recipe's)")
    args = parser.parse_args()
    out: dict = {"heads": args.heads, "shards_per_head": args.shards_per_head, "window": args.window,
                 "step_s": args.step_s, "map": [MAP_H, MAP_W], "versions": VERSIONS, "batch": BATCH,
                 "recipe_samples_per_s_per_gpu": RECIPE_SAMPLES_PER_S_PER_GPU, "load_avg_start": os.getloadavg()[0]}
    t_cpu = time.process_time()
    with tempfile.TemporaryDirectory() as tmp, SeaweedS3Server(Path(tmp) / "s3", bucket="bench") as s3:
        endpoint = urlparse(s3.endpoint_url)
        with LatencyProxy(endpoint.hostname, endpoint.port) as proxy:
            os.environ.update({**s3.env(), "AWS_ENDPOINT_URL": proxy.url})
            storage = Storage.from_uri("s3://bench/train-data")
            table = write_shards(storage, args.heads, args.shards_per_head)
            index = train_data.index_from_manifest(table)
            stored = sum(index.shard_bytes) / sum(table.column("rows").to_pylist())
            out.update(stored_bytes_per_sample=stored, shard_bytes_mean=float(np.mean(index.shard_bytes)))
            out["latency"] = run(args, storage, index, proxy, stored, Path(tmp))
    out["cpu_s"] = time.process_time() - t_cpu
    out["load_avg_end"] = os.getloadavg()[0]
    print_table(out)
    print(f"stored {out['stored_bytes_per_sample'] / 1e3:.1f} KB per sample, shards {out['shard_bytes_mean'] / 1e6:.1f} MB, "
          f"CPU {out['cpu_s']:.0f} s, load {out['load_avg_start']:.1f}-{out['load_avg_end']:.1f}")
    Path("bench_out").mkdir(exist_ok=True)
    Path("bench_out/train_data.json").write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
