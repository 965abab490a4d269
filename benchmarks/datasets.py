"""The dataset on object storage vs a local folder: time to the first finished map unit and the whole
map stage on the tiny world (the tests' one), and the planner on a synthetic Map-free-sized listing.

Starts a SeaweedFS S3 server on 127.0.0.1 in a temporary folder, renders the tiny world, uploads it with
``marepo datasets upload``, then runs stage ``map`` on one local Ray: once locally to pay for Ray's
worker start-up (reported as ``local-cold``), then ``--repeats`` times each with the dataset on S3
(each unit fetches its scene into a fresh node cache) and local (read in place), interleaved, every
repeat a new run. The planner part builds a listing of ``--scenes`` scenes x ``--frames`` frames per
scan (names and sizes only, no images) and times discovery + ``map_stage.plan`` (two units per scene)
from it, ``--repeats`` times. Figures: medians with their min-max (marepo.timing).

    .venv/bin/python benchmarks/datasets.py [--scenes 460 --frames 500] [--repeats 5]

Prints a table and writes ``bench_out/datasets.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))

from marepo.datasets.synth import generate_dataset  # noqa: E402
from marepo.timing import DEFAULT_REPEATS, Timing, spread_text  # noqa: E402
from orchestration import executor  # noqa: E402
from orchestration.runtime import init_ray  # noqa: E402
from orchestration.services import SeaweedS3Server  # noqa: E402
from pipeline_helpers import TINY  # noqa: E402
from pipelines.stages import map_stage  # noqa: E402
from pipelines.config import load_config  # noqa: E402
from pipelines.store.listing import Listing, ObjectInfo  # noqa: E402
from pipelines.store.dataset_source import RunDatasets  # noqa: E402
from pipelines.stages.dataset_upload import upload_dataset  # noqa: E402
from pipelines.store.storage import Storage  # noqa: E402
from pipelines.store.units import resolve_scenes  # noqa: E402


def map_timings(cfg) -> dict:
    """Run stage ``map`` of ``cfg``; seconds to the first finished unit and to the end of the stage."""
    t0 = time.time()
    executor.run_map(cfg)
    total_s = time.time() - t0
    storage = Storage.from_uri(cfg.run.storage).child(cfg.run.name)
    markers = [storage.read_json(k) for k in storage.list("_markers/map/")]
    fetches = [m["info"]["dataset_fetch"] for m in markers]
    return {"first_unit_s": min(m["timings"]["finished"] for m in markers) - t0, "map_s": total_s,
            "units": len(markers), "fetched_objects": sum(f["fetched_objects"] for f in fetches),
            "fetched_mb": sum(f["fetched_bytes"] for f in fetches) / 1e6,
            "fetch_s_per_unit": [f["fetch_s"] for f in fetches]}


def summarise(runs: list[dict], keys: tuple[str, ...]) -> dict:
    """Median and min-max of each of ``keys`` over ``runs``, and the last run's other fields."""
    out = {k: v for k, v in runs[-1].items() if k not in keys}
    for key in keys:
        out[key] = Timing(wall_s=[r[key] for r in runs]).stats("wall")
    return out


def planner_timing(scenes: int, frames: int, repeats: int) -> dict:
    # The Map-free listing alone: the preset's extra evaluation datasets are not part of this listing.
    cfg = load_config("mapfree-paper", ["run.dataset=/nowhere/mapfree", "run.split=train", "run.eval_datasets=[]"])
    listing = {}
    for s in range(scenes):
        scene = f"train/s{s:05d}"
        listing[f"{scene}/poses.txt"] = ObjectInfo(frames * 2 * 90, f"p{s}")
        listing[f"{scene}/intrinsics.txt"] = ObjectInfo(frames * 2 * 60, f"i{s}")
        for seq in (0, 1):
            for f in range(frames):
                listing[f"{scene}/seq{seq}/frame_{f:05d}.jpg"] = ObjectInfo(60_000 + f, f"{s}-{seq}-{f}")
    runs = []
    for _ in range(repeats):
        source = RunDatasets(cfg.run)  # a new source each repeat: discovery is cached per source
        source.main.__dict__["listing"] = Listing.of(listing)  # the listing an S3 LIST would return, without the server
        t0 = time.perf_counter()
        train, evals = resolve_scenes(cfg.run, source)
        t_discover = time.perf_counter() - t0
        units = map_stage.plan(cfg, train, evals, "encoder-sha", source)
        runs.append({"scenes": scenes, "objects": len(listing), "units": len(units), "discover_s": t_discover,
                     "plan_s": time.perf_counter() - t0})
    return summarise(runs, ("discover_s", "plan_s"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", type=int, default=460)
    parser.add_argument("--frames", type=int, default=500, help="frames per scan of the synthetic listing")
    parser.add_argument("--repeats", type=int, default=DEFAULT_REPEATS, help="map stage runs per dataset, planner runs")
    args = parser.parse_args()
    os.environ.update({"MLFLOW_DISABLE_TELEMETRY": "true", "RAY_USAGE_STATS_ENABLED": "0",
                       "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"})
    result = {"machine": f"{platform.machine()} {os.cpu_count()} cores, {platform.python_version()}",
              "load_before": os.getloadavg()}
    with tempfile.TemporaryDirectory(prefix="marepo-bench-ds-") as tmp, \
            SeaweedS3Server(Path(tmp) / "s3", bucket="bench") as server:
        os.environ.update(server.env())
        base = load_config("demo", [*TINY, f"run.dataset={tmp}/data", f"run.storage={tmp}/runs",
                                    f"run.dataset_cache={tmp}/cache", "ray.num_cpus=2"])
        generate_dataset(base.synth, base.run.layout, base.run.dataset)
        t0 = time.perf_counter()
        upload = upload_dataset(base.run.dataset, "s3://bench/tiny", workers=8)
        result["upload"] = {"objects": len(upload.sent), "mb": upload.bytes_sent / 1e6,
                            "seconds": time.perf_counter() - t0}
        handle = init_ray(base.ray)
        try:
            # The first local run also pays for Ray's worker start-up; the timed ones find them warm.
            runs: dict[str, list[dict]] = {"local-cold": [], "s3": [], "local": []}
            plan = [("local-cold", base.run.dataset)] + [(name, dataset) for _ in range(args.repeats)
                                                         for name, dataset in (("s3", "s3://bench/tiny"),
                                                                               ("local", base.run.dataset))]
            for k, (name, dataset) in enumerate(plan):
                cfg = load_config("demo", [*TINY, f"run.dataset={dataset}", f"run.storage={tmp}/runs",
                                           f"run.dataset_cache={tmp}/cache-{k}", f"run.name={name}-{k}"])
                runs[name].append(map_timings(cfg))
            for name, name_runs in runs.items():
                result[name] = summarise(name_runs, ("first_unit_s", "map_s"))
        finally:
            handle.shutdown()
    result["planner"] = planner_timing(args.scenes, args.frames, args.repeats)
    result["load_after"] = os.getloadavg()
    print(f"{'dataset':<11}{'runs':>5}{'first unit s':>22}{'map s':>22}{'units':>7}{'fetched':>9}{'MB':>7}")
    for name in ("local-cold", "s3", "local"):
        r = result[name]
        print(f"{name:<11}{r['map_s']['repeats']:>5}{spread_text(r['first_unit_s'], 's', 1.0):>22}"
              f"{spread_text(r['map_s'], 's', 1.0):>22}{r['units']:>7}{r['fetched_objects']:>9}{r['fetched_mb']:>7.2f}")
    p = result["planner"]
    print(f"planner: {p['scenes']} scenes, {p['objects']} listed objects -> {p['units']} map units: "
          f"discovery {spread_text(p['discover_s'], 's', 1.0, 2)}, discovery + plan {spread_text(p['plan_s'], 's', 1.0, 2)}")
    print(f"load average before/after: {result['load_before']} / {result['load_after']}")
    out = REPO / "bench_out"
    out.mkdir(exist_ok=True)
    (out / "datasets.json").write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
