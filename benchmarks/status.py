"""``marepo status`` on a run of paper size: its wall time and S3 requests by kind.

Starts a SeaweedFS S3 server on 127.0.0.1 in a temporary folder and writes a synthetic run there: a
Map-free dataset of ``--scenes`` scenes (6 small objects each, enough for discovery), the run's saved
``config.yaml``, and the records a run in the middle of ``generate`` has: a map marker for each of the
2 x scenes heads, generate markers for all but ``--running`` + ``--failed`` of them, heartbeats of
the running ones and failure records of the failed ones. Where this code saves dataset listings with the
run (:meth:`pipelines.store.dataset_source.RunDatasets.save`, as ``marepo run`` does), one is saved.
Then ``marepo status`` runs ``--repeats`` times in this process; the requests are counted at the boto3
client (``before-call`` events), by S3 operation.

    .venv/bin/python benchmarks/status.py [--scenes 460] [--repeats 3]

Prints a table and writes ``bench_out/status.json``. The same script runs on older code (it only uses
``marepo status`` and the storage helpers), which is how before/after figures are taken.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import io
import json
import os
import platform
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from marepo.config import to_dict  # noqa: E402
from orchestration.cli import main as marepo  # noqa: E402
from orchestration.services import SeaweedS3Server  # noqa: E402
from pipelines.config import load_config  # noqa: E402
from pipelines.store import dataset_source, markers  # noqa: E402
from pipelines.store.storage import Storage  # noqa: E402

SCENE_FILES = ("poses.txt", "intrinsics.txt", "seq0/frame_00000.jpg", "seq0/frame_00001.jpg",
               "seq1/frame_00000.jpg", "seq1/frame_00001.jpg")


def _marker(unit: str, now: float) -> dict:
    return {"unit": unit, "fingerprint": "f", "parts": {}, "objects": [], "rows": 10, "bytes": 1000,
            "attempt": 1, "timings": {"started": now - 60, "finished": now - 30, "seconds": 30}}


def write_run(root: str, scenes: int, running: int, failed: int) -> tuple[list[str], Storage]:
    """The synthetic dataset and run (module docstring); returns the status command's overrides and the run."""
    overrides = [f"run.storage={root}/runs", f"run.dataset={root}/dataset", "run.eval_scenes=[]",
                 "run.layout=mapfree", "train.val_scenes=[]"]
    cfg = load_config("demo", overrides)
    data = Storage.from_uri(f"{root}/dataset")
    run = Storage.from_uri(f"{root}/runs").child(cfg.run.name)
    now = time.time()
    heads = [f"s{s:05d}.{d}" for s in range(scenes) for d in ("orig", "flip")]
    writes = [(data, f"s{s:05d}/{name}", b"x") for s in range(scenes) for name in SCENE_FILES]
    writes += [(run, markers.marker_key("map", h), json.dumps(_marker(f"map/{h}", now)).encode()) for h in heads]
    for i, head in enumerate(heads):
        if i < running:
            beat = {"unit": f"generate/{head}", "attempt": 1, "host": "elsewhere", "pid": 1,
                    "started": now - 5, "heartbeat": now, "heartbeat_s": 10}
            writes.append((run, markers.running_key("generate", head), json.dumps(beat).encode()))
        elif i < running + failed:
            record = {"unit": f"generate/{head}", "attempts": 3, "quarantined": False, "error": "synthetic"}
            writes.append((run, markers.failure_key("generate", head), json.dumps(record).encode()))
        else:
            writes.append((run, markers.marker_key("generate", head),
                           json.dumps(_marker(f"generate/{head}", now)).encode()))
    with ThreadPoolExecutor(16) as pool:
        list(pool.map(lambda w: w[0].write_bytes(w[1], w[2]), writes))
    run.write_bytes("config.yaml", yaml.safe_dump(to_dict(cfg)).encode())
    datasets = dataset_source.RunDatasets(cfg.run)
    if hasattr(datasets, "save"):  # this code saves a run's listing (marepo run does it)
        datasets.save(run)
    return overrides, run


def timed_status(overrides: list[str], run: Storage) -> dict:
    """One ``marepo status --json``: wall seconds and boto3 requests by operation."""
    counts: collections.Counter = collections.Counter()
    lock = threading.Lock()  # the calls come from status's reading threads

    def count(model, **_):
        with lock:
            counts[model.name] += 1

    events = run.client.meta.events
    events.register("before-call.s3", count)
    out = io.StringIO()
    try:
        t0 = time.perf_counter()
        with contextlib.redirect_stdout(out):
            code = marepo(["status", "demo", *[a for o in overrides for a in ("--set", o)], "--json"])
        wall = time.perf_counter() - t0
    finally:
        events.unregister("before-call.s3", count)
    report = json.loads(out.getvalue())
    stages = {st["stage"]: st["counts"] for st in report["stages"]}
    return {"exit": code, "wall_s": wall, "requests": dict(counts), "requests_total": sum(counts.values()),
            "map": stages.get("map"), "generate": stages.get("generate"),
            "dataset_note": report.get("dataset_note") or report.get("dataset_problem") or ""}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", type=int, default=460)
    parser.add_argument("--running", type=int, default=12)
    parser.add_argument("--failed", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    os.environ.update({"MLFLOW_DISABLE_TELEMETRY": "true", "RAY_USAGE_STATS_ENABLED": "0"})
    result = {"machine": f"{platform.machine()} {os.cpu_count()} cores, {platform.python_version()}",
              "load_before": os.getloadavg(), "scenes": args.scenes, "units_per_stage": 2 * args.scenes}
    with tempfile.TemporaryDirectory(prefix="marepo-bench-status-") as tmp, \
            SeaweedS3Server(Path(tmp) / "s3", bucket="bench") as server:
        os.environ.update(server.env())
        t0 = time.perf_counter()
        overrides, run = write_run("s3://bench/status", args.scenes, args.running, args.failed)
        result["setup_s"] = time.perf_counter() - t0
        result["runs"] = [timed_status(overrides, run) for _ in range(args.repeats)]
    result["load_after"] = os.getloadavg()
    print(f"{'run':>4}{'wall s':>9}{'requests':>10}  by kind")
    for i, r in enumerate(result["runs"]):
        print(f"{i:>4}{r['wall_s']:>9.2f}{r['requests_total']:>10}  "
              + ", ".join(f"{k} {v}" for k, v in sorted(r["requests"].items())))
    last = result["runs"][-1]
    print(f"map {last['map']}\ngenerate {last['generate']}\n{last['dataset_note']}")
    print(f"load average before/after: {result['load_before']} / {result['load_after']}")
    out = REPO / "bench_out"
    out.mkdir(exist_ok=True)
    (out / "status.json").write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
