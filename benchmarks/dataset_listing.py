"""The input dataset's listing at paper size: 1 M objects of the Map-free layout, listed through a real
botocore client, then discovered, planned, saved with the run and read back as ``marepo status`` does.

No server holds a million objects here: the S3 client's ``ListObjectsV2`` requests are answered in
process (a ``before-send`` hook builds each page's XML, 1,000 keys like S3's, from the continuation
token), so botocore parses real responses and :func:`pipelines.store.dataset_source.list_objects` runs
unchanged. The layout is ``--scenes`` scenes of ``train/sNNNNN/{poses.txt, intrinsics.txt,
seq0|seq1/frame_NNNNN.jpg}`` with ``--frames`` frames per scan (460 x 1,099: 1.01 M objects). Measured
per step: wall and CPU seconds and how far the peak RSS rose (``--traced``: Python's traced peak); the bytes
the listing holds for the run; and the LIST requests per unit of a run (map + generate units) once (this
code: one listing per ``marepo run``) and as a run that lists in preflight, map, generate, finetune and
evaluate would pay.

    .venv/bin/python benchmarks/dataset_listing.py [--scenes 460 --frames 1099]

Prints a table and writes ``bench_out/dataset_listing.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path
from urllib.parse import parse_qs, urlparse

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from botocore.awsrequest import AWSResponse  # noqa: E402

from pipelines.config import load_config  # noqa: E402
from pipelines.stages import generate, map_stage  # noqa: E402
from pipelines.store import dataset_source  # noqa: E402
from pipelines.store.dataset_source import RunDatasets  # noqa: E402
from pipelines.store.storage import Storage  # noqa: E402
from pipelines.store.units import DIRECTIONS, resolve_scenes, unit_name  # noqa: E402

PAGE = 1000  # keys per ListObjectsV2 page, as S3 returns them
BUCKET = "bench"
# The stages (and preflight) that each listed the dataset before one listing was shared per run.
LISTINGS_PER_RUN_BEFORE = 5


class MapfreeLayout:
    """Key ``i`` of the synthetic listing, computed (no list of a million names is held)."""

    def __init__(self, scenes: int, frames: int):
        self.scenes, self.frames = scenes, frames
        self.per_scene = 2 + 2 * frames
        self.total = scenes * self.per_scene

    def key(self, i: int) -> str:
        scene, j = divmod(i, self.per_scene)
        root = f"train/s{scene:05d}"
        if j == 0:
            return f"{root}/intrinsics.txt"
        if j == 1:
            return f"{root}/poses.txt"
        seq, frame = divmod(j - 2, self.frames)
        return f"{root}/seq{seq}/frame_{frame:05d}.jpg"

    def page(self, start: int, prefix: str) -> bytes:
        """The ListObjectsV2 XML of the keys from index ``start`` (keys are already in S3's order)."""
        end = min(start + PAGE, self.total)
        items = "".join(f"<Contents><Key>{self.key(i)}</Key><LastModified>2026-12-01T00:00:00.000Z</LastModified>"
                        f"<ETag>&quot;{i:032x}&quot;</ETag><Size>{60_000 + i % 997}</Size>"
                        "<StorageClass>STANDARD</StorageClass></Contents>" for i in range(start, end))
        more = end < self.total
        token = f"<NextContinuationToken>{end}</NextContinuationToken>" if more else ""
        return (f'<?xml version="1.0" encoding="UTF-8"?><ListBucketResult xmlns="http://s3.amazonaws.com/doc/'
                f'2006-03-01/"><Name>{BUCKET}</Name><Prefix>{prefix}</Prefix><KeyCount>{end - start}</KeyCount>'
                f"<MaxKeys>{PAGE}</MaxKeys><IsTruncated>{'true' if more else 'false'}</IsTruncated>{items}"
                f"{token}</ListBucketResult>").encode()


class _Raw:
    def __init__(self, body: bytes):
        self.body = body

    def stream(self, **_):
        yield self.body


class PageServer:
    """Answers the client's ListObjectsV2 requests from :class:`MapfreeLayout`; counts the pages."""

    def __init__(self, layout: MapfreeLayout):
        self.layout, self.pages = layout, 0

    def __call__(self, request, **_):
        query = parse_qs(urlparse(request.url).query)
        start = int(query.get("continuation-token", ["0"])[0])
        self.pages += 1
        body = self.layout.page(start, query.get("prefix", [""])[0])
        return AWSResponse(request.url, 200, {"Content-Type": "application/xml"}, _Raw(body))


def measured(fn, traced: bool = False):
    """``(result, {wall_s, cpu_s, peak_mb})`` of ``fn()``. ``peak_mb``: how far the process's peak RSS rose
    during the call, or with ``traced`` Python's traced peak (tracemalloc, which slows the call 3-5x)."""
    if traced:
        tracemalloc.start()
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0, c0 = time.perf_counter(), time.process_time()
    result = fn()
    stats = {"wall_s": time.perf_counter() - t0, "cpu_s": time.process_time() - c0}
    if traced:
        stats["peak_mb"] = tracemalloc.get_traced_memory()[1] / 1e6
        tracemalloc.stop()
    else:
        stats["peak_mb"] = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0) / 1e3  # KiB on Linux
    return result, stats


def plan_units(cfg, source: RunDatasets) -> int:
    """Map units and generate units (as if every head were mapped) planned from ``source``'s listing."""
    train, evals = resolve_scenes(cfg.run, source)
    maps = map_stage.plan(cfg, train, evals, "encoder-sha", source)
    heads = {unit_name(s, d): {"parts": {"encoder": "encoder-sha"},
                               "objects": [{"key": generate.head_key(s, d), "sha256": f"h-{s}-{d}"}]}
             for s in train for d in DIRECTIONS}  # the map markers' fields generate plans from
    return len(maps) + len(generate.plan(cfg, None, train, heads, source))


def run(scenes: int, frames: int, traced: bool) -> dict:
    layout = MapfreeLayout(scenes, frames)
    os.environ.update({"AWS_ENDPOINT_URL": "http://127.0.0.1:9", "AWS_ACCESS_KEY_ID": "bench",
                       "AWS_SECRET_ACCESS_KEY": "bench", "AWS_DEFAULT_REGION": "us-east-1"})
    storage = Storage.from_uri(f"s3://{BUCKET}")
    server = PageServer(layout)
    storage.client.meta.events.register_first("before-send.s3.ListObjectsV2", server)
    cfg = load_config("mapfree-paper", [f"run.dataset=s3://{BUCKET}", "run.split=train", "run.eval_datasets=[]",
                                        "run.train_scenes=[]", "run.eval_scenes=[]", "train.val_scenes=[]"])
    storage.client.list_objects_v2(Bucket=BUCKET, MaxKeys=1)  # botocore loads its models on a first call
    server.pages = 0
    out = {"scenes": scenes, "frames_per_scan": frames, "objects": layout.total}
    listing, out["list"] = measured(lambda: dataset_source.list_objects(storage), traced)
    out["list"]["pages"] = server.pages
    out["list"]["held_mb"] = listing.nbytes() / 1e6  # what the driver keeps for the run
    assert len(listing) == layout.total, (len(listing), layout.total)
    source = RunDatasets(cfg.run)
    source.main.__dict__["listing"] = listing
    units, out["discover_plan"] = measured(lambda: plan_units(cfg, source), traced)
    out["units"] = units
    with tempfile.TemporaryDirectory(prefix="marepo-bench-listing-") as tmp:
        run_storage = Storage.from_uri(tmp)
        _, out["save"] = measured(lambda: source.save(run_storage), traced)
        out["save"]["mb"] = run_storage.size(dataset_source.LISTING_KEY) / 1e6
        _, out["status_load"] = measured(lambda: RunDatasets.saved(cfg.run, run_storage).main.found, traced)
    out["list_requests_per_unit"] = {"now": server.pages / units,
                                     "before": LISTINGS_PER_RUN_BEFORE * server.pages / units}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", type=int, default=460)
    parser.add_argument("--frames", type=int, default=1099, help="frames per scan (2 scans per scene)")
    parser.add_argument("--traced", action="store_true",
                        help="peak memory from tracemalloc (Python objects; 3-5x slower) instead of peak RSS")
    args = parser.parse_args()
    result = {"machine": f"{platform.machine()} {os.cpu_count()} cores, {platform.python_version()}",
              "load_before": os.getloadavg(), "memory": "tracemalloc peak" if args.traced else "peak RSS growth",
              **run(args.scenes, args.frames, args.traced), "load_after": os.getloadavg()}
    print(f"{result['objects']:,} objects, {result['scenes']} scenes -> {result['units']} map + generate units")
    print(f"{'step':<34}{'wall s':>8}{'CPU s':>8}{'peak MB':>9}")
    names = {"list": f"list ({result['list']['pages']} LIST pages)", "discover_plan": "discovery + plan",
             "save": f"save with the run ({result['save']['mb']:.1f} MB gz)", "status_load": "status: read back + discover"}
    for key, name in names.items():
        r = result[key]
        print(f"{name:<34}{r['wall_s']:>8.2f}{r['cpu_s']:>8.2f}{r['peak_mb']:>9.0f}")
    per = result["list_requests_per_unit"]
    print(f"the listing held for the run: {result['list']['held_mb']:.0f} MB "
          f"({result['list']['held_mb'] * 1e6 / result['objects']:.0f} bytes per object)")
    print(f"LIST requests per unit of a run: {per['now']:.2f} (one listing per run), "
          f"{per['before']:.2f} with {LISTINGS_PER_RUN_BEFORE} listings per run")
    print(f"load average before/after: {result['load_before']} / {result['load_after']}")
    out = REPO / "bench_out"
    out.mkdir(exist_ok=True)
    (out / "dataset_listing.json").write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
