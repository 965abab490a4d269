"""The dataset on object storage vs a local folder: time to the first finished map unit and the whole
map stage on the tiny world (the tests' one), and the planner on a synthetic Map-free-sized listing.

Starts a SeaweedFS S3 server on 127.0.0.1 in a temporary folder, renders the tiny world, uploads it with
``marepo datasets upload``, then runs stage ``map`` on one local Ray twice: dataset local (read in place)
and on S3 (each unit fetches its scene into a fresh node cache). The planner part builds a listing of
``--scenes`` scenes x ``--frames`` frames per scan (names and sizes only, no images) and times
discovery + ``map_stage.plan`` (two units per scene) from it.

    .venv/bin/python benchmarks/datasets.py [--scenes 460 --frames 500]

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
from orchestration import executor  # noqa: E402
from orchestration.runtime import init_ray  # noqa: E402
from orchestration.services import SeaweedS3Server  # noqa: E402
from pipeline_helpers import TINY  # noqa: E402
from pipelines.stages import map_stage  # noqa: E402
from pipelines.config import load_config  # noqa: E402
from pipelines.store.dataset_cache import ObjectInfo  # noqa: E402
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


def planner_timing(scenes: int, frames: int) -> dict:
    cfg = load_config("mapfree-paper", ["run.dataset=/nowhere/mapfree", "run.split=train"])
    listing = {}
    for s in range(scenes):
        scene = f"train/s{s:05d}"
        listing[f"{scene}/poses.txt"] = ObjectInfo(frames * 2 * 90, f"p{s}")
        listing[f"{scene}/intrinsics.txt"] = ObjectInfo(frames * 2 * 60, f"i{s}")
        for seq in (0, 1):
            for f in range(frames):
                listing[f"{scene}/seq{seq}/frame_{f:05d}.jpg"] = ObjectInfo(60_000 + f, f"{s}-{seq}-{f}")
    source = RunDatasets(cfg.run)
    source.main.__dict__["listing"] = listing  # the listing an S3 LIST would return, without the server
    t0 = time.perf_counter()
    train, evals = resolve_scenes(cfg.run, source)
    t_discover = time.perf_counter() - t0
    units = map_stage.plan(cfg, train, evals, "encoder-sha", source)
    return {"scenes": scenes, "objects": len(listing), "units": len(units), "discover_s": t_discover,
            "plan_s": time.perf_counter() - t0}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", type=int, default=460)
    parser.add_argument("--frames", type=int, default=500, help="frames per scan of the synthetic listing")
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
            # local twice: the first run also pays for Ray's worker start-up, the others find them warm.
            for name, dataset in (("local-cold", base.run.dataset), ("s3", "s3://bench/tiny"),
                                  ("local", base.run.dataset)):
                cfg = load_config("demo", [*TINY, f"run.dataset={dataset}", f"run.storage={tmp}/runs",
                                           f"run.dataset_cache={tmp}/cache", f"run.name={name}"])
                result[name] = map_timings(cfg)
        finally:
            handle.shutdown()
    result["planner"] = planner_timing(args.scenes, args.frames)
    result["load_after"] = os.getloadavg()
    print(f"{'dataset':<11}{'first unit s':>14}{'map s':>9}{'units':>7}{'fetched':>9}{'MB':>7}")
    for name in ("local-cold", "s3", "local"):
        r = result[name]
        print(f"{name:<11}{r['first_unit_s']:>14.1f}{r['map_s']:>9.1f}{r['units']:>7}{r['fetched_objects']:>9}"
              f"{r['fetched_mb']:>7.2f}")
    p = result["planner"]
    print(f"planner: {p['scenes']} scenes, {p['objects']} listed objects -> {p['units']} map units: "
          f"discovery {p['discover_s']:.2f}s, discovery + plan {p['plan_s']:.2f}s")
    print(f"load average before/after: {result['load_before']} / {result['load_after']}")
    out = REPO / "bench_out"
    out.mkdir(exist_ok=True)
    (out / "datasets.json").write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
