"""Training throughput: the shard loader alone vs what the Ray Train job consumes, and evaluation fps.

    .venv/bin/python benchmarks/train.py [--map 23x30] [--heads 8] [--frames 40] [--variants 4]
                                         [--epochs 2] [--skip-ray] [--poll-s 0.2,1.0]

In one run, on synthetic correspondences (:mod:`marepo.regressor.synthetic`) encoded into real shards
(:mod:`pipelines.store.shards`) on a local folder, with the demo preset's regressor and batch:

* loader samples/s: :func:`pipelines.stages.train_data.iterate_batches` over one epoch plan (one rank of 1
  and of 2, interleaved, ``--repeats`` epochs each), decoding included, no model;
* training samples/s on 1 and 2 Ray Train workers (DDP, gloo): the ``samples_per_s`` the job logs to
  MLflow (median of its points, the first point of each attempt left out as warm-up), for each Ray
  Train health-check interval of ``--poll-s`` (the controller's polling costs the workers CPU);
* evaluation fps of the regressor alone (batch of the evaluate section) and of ACE's RANSAC per frame,
  interleaved, ``--repeats`` each, on the same maps (encoder + head cost excluded: see benchmarks/ace.py for those).

Rates are medians with their min-max (marepo.timing). Prints a table and writes bench_out/train.json. The loader target is >= 3x the 2-worker trainer.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import torch

from marepo.ace.ransac import relocalize
from marepo.config import to_dict
from marepo.regressor import MarepoRegressor
from marepo.regressor.synthetic import random_correspondences
from marepo.timing import DEFAULT_REPEATS, interleaved
from orchestration import tracking
from orchestration.runtime import init_ray
from orchestration.train_runner import HEALTH_CHECK_ENV, run_train
from pipelines.store import manifest as manifest_lib
from pipelines.store import shards
from pipelines.stages import train_data
from pipelines.config import config_from_dict, load_config
from pipelines.store.storage import Storage


def write_shards(storage, heads: int, frames: int, variants: int, h: int, w: int, seed: int) -> pa.Table:
    """``heads`` heads of ``frames`` frames x (1 + variants) rows, one shard per head, and the manifest."""
    rng = np.random.default_rng(seed)
    rows = {name: [] for name in manifest_lib.MANIFEST_SCHEMA.names}
    versions = 1 + variants
    for k in range(heads):
        batch = random_correspondences(rng, frames * versions, h, w, rot_deg=180.0)
        scene = f"s{k:05d}"
        names = [f"frame_{f:05d}" for f in range(frames) for _ in range(versions)]
        table = shards.encode_rows(scene, "orig", names, np.tile(np.arange(versions) - 1, frames),
                                   batch["sc_b3hw"], batch["mask_b1hw"], batch["K_b33"], batch["pose_c2w_b44"],
                                   np.zeros(3), "bench")
        key = f"shards/{scene}/orig/part-00000.parquet"
        data = shards.table_to_parquet_bytes(table)
        storage.write_bytes(key, data)
        for name, value in (("unit", f"generate/{scene}.orig"), ("scene", scene), ("direction", "orig"),
                            ("key", key), ("rows", table.num_rows), ("bytes", len(data)), ("sha256", ""),
                            ("fingerprint", "bench"), ("frames", names[::versions]),
                            ("frame_row_start", list(range(0, table.num_rows, versions))),
                            ("variants_per_frame", versions)):
            rows[name].append(value)
    table = pa.Table.from_pydict(rows, schema=manifest_lib.MANIFEST_SCHEMA)
    storage.write_parquet(manifest_lib.manifest_key("generate"), table)
    return table


def rate_stats(timing, items: int) -> dict[str, float]:
    """Items/s by wall clock: median and the min-max over the repeats of one :class:`Timing`."""
    st = timing.stats("wall")
    return {"median": items / st["median"], "min": items / st["max"], "max": items / st["min"], "repeats": st["repeats"]}


def loader_rates(storage, index, batch: int, window: int, repeats: int) -> dict[str, dict]:
    """Samples/s of one epoch plan's batches (decoding included) for rank 0 of 1 and of 2, interleaved."""
    plans = {world: train_data.epoch_plan(index, seed=0, epoch=0, world_size=world, rank=0, shuffle_window=window)
             for world in (1, 2)}
    counts = {world: sum(len(b["frame"]) for b in train_data.iterate_batches(storage, index, plan, batch))
              for world, plan in plans.items()}  # also the warm-up (file cache)

    def epoch(world: int):
        return lambda: sum(1 for _ in train_data.iterate_batches(storage, index, plans[world], batch))

    timings = interleaved({world: epoch(world) for world in plans}, repeats, warmup=0)
    return {f"rank_of_{world}": rate_stats(timings[world], counts[world]) for world in plans}


def trainer_rate(cfg, run_dir: Path, workers: int, epochs: int, poll_s: float) -> tuple[dict, float]:
    """(samples/s the job logged: median and min-max of its points, wall seconds of the fit incl. Ray
    Train start-up); ``poll_s``: Ray Train's health-check interval."""
    data = to_dict(cfg)
    data["run"].update(name=f"w{workers}-poll{poll_s:g}", storage=str(run_dir))
    data["train"].update(num_workers=workers, val_scenes=[], log_every_steps=2, checkpoint_every_epochs=epochs,
                         health_check_interval_s=poll_s, name="bench")
    os.environ[HEALTH_CHECK_ENV] = str(poll_s)  # read by Ray Train at each fit
    data["regressor"]["optim"]["epochs"] = epochs
    data["regressor"]["optim"]["batch_size"] = cfg.regressor.optim.batch_size // 2 * workers  # same per worker
    run_cfg = config_from_dict(data)
    run_storage = Storage.from_uri(run_dir).child(run_cfg.run.name)
    shards_src = Storage.from_uri(run_dir).child("data")
    for key in shards_src.list():
        run_storage.write_bytes(key, shards_src.read_bytes(key))
    uri = f"sqlite:///{run_dir / f'mlflow-{run_cfg.run.name}.db'}"
    t0 = time.perf_counter()
    run_train(run_cfg, tracking_uri=uri)
    wall = time.perf_counter() - t0
    run_id = run_storage.read_json("train/_SUCCESS")["mlflow_run_id"]
    points = sorted(tracking.client(uri).get_metric_history(run_id, "samples_per_s"), key=lambda m: m.step)
    values = [m.value for m in points[1:] or points]
    return {"median": statistics.median(values), "min": min(values), "max": max(values), "points": len(values)}, wall


def eval_fps(cfg, h: int, w: int, repeats: int) -> dict[str, dict]:
    """Frames/s of the regressor on one evaluation batch and of RANSAC on one frame, interleaved."""
    batch = random_correspondences(np.random.default_rng(1), cfg.evaluate.batch_size, h, w, rot_deg=180.0)
    model = MarepoRegressor(cfg.regressor).eval()
    sc, K = torch.from_numpy(batch["sc_b3hw"]), torch.from_numpy(batch["K_b33"])
    b = len(sc)

    def regressor() -> None:
        with torch.no_grad():
            model(sc, K, None, torch.zeros(b, 3))

    timings = interleaved({"regressor": regressor,
                           "ransac": lambda: relocalize(batch["sc_b3hw"][0], batch["K_b33"][0], cfg.ransac)}, repeats)
    return {"regressor_fps": rate_stats(timings["regressor"], b), "ransac_fps": rate_stats(timings["ransac"], 1)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--map", default="23x30", help="map size HxW (demo: 23x30; paper: 60x80)")
    parser.add_argument("--heads", type=int, default=8)
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--variants", type=int, default=4)
    parser.add_argument("--epochs", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=DEFAULT_REPEATS,
                        help="timed loader epochs and evaluation batches (median, min-max)")
    parser.add_argument("--skip-ray", action="store_true", help="loader and evaluation only")
    parser.add_argument("--poll-s", default=None,
                        help="Ray Train health-check intervals to compare, comma-separated (default: the demo preset's)")
    args = parser.parse_args()
    h, w = (int(v) for v in args.map.split("x"))
    cfg = load_config("demo")
    batch = cfg.regressor.optim.batch_size // 2  # per worker in the demo's 2-worker job
    out: dict = {"map": [h, w], "heads": args.heads, "frames": args.frames, "variants": args.variants,
                 "batch_per_worker": batch, "load_avg_start": os.getloadavg()[0]}
    with tempfile.TemporaryDirectory() as tmp:
        data = Storage.from_uri(Path(tmp) / "data")
        index = train_data.index_from_manifest(write_shards(data, args.heads, args.frames, args.variants, h, w, 0))
        out["bytes_per_sample"] = sum(data.size(k) for k in index.shard_keys) / (args.heads * args.frames * (1 + args.variants))
        loader = loader_rates(data, index, batch, cfg.train.shuffle_window, args.repeats)
        out.update({f"loader_samples_per_s_{rank}": rate for rank, rate in loader.items()})
        out.update(eval_fps(cfg, h, w, args.repeats))
        if not args.skip_ray:
            init_ray(cfg.ray)
            polls = [float(v) for v in args.poll_s.split(",")] if args.poll_s else [cfg.train.health_check_interval_s]
            for poll_s in polls:
                tag = f"_poll{poll_s:g}s" if len(polls) > 1 else ""
                for workers in (1, 2):
                    rate, wall = trainer_rate(cfg, Path(tmp), workers, args.epochs, poll_s)
                    out[f"train_samples_per_s_{workers}w{tag}"] = rate
                    out[f"train_fit_wall_s_{workers}w{tag}"] = wall
                out[f"scaling_2w_over_1w{tag}"] = (out[f"train_samples_per_s_2w{tag}"]["median"]
                                                   / out[f"train_samples_per_s_1w{tag}"]["median"])
            slowest = min(v["median"] for k, v in out.items() if k.startswith("train_samples_per_s_2w"))
            out["loader_over_trainer_2w"] = (2 * out["loader_samples_per_s_rank_of_2"]["median"]) / slowest
    out["load_avg_end"] = os.getloadavg()[0]
    print(f"{'measurement':<34} value (median (min-max) for rates)")
    for key, value in out.items():
        if isinstance(value, dict):
            value = f"{value['median']:.2f} ({value['min']:.2f}-{value['max']:.2f})"
        print(f"{key:<34} {value:.2f}" if isinstance(value, float) else f"{key:<34} {value}")
    Path("bench_out").mkdir(exist_ok=True)
    Path("bench_out/train.json").write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
