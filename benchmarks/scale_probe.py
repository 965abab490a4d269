"""A ``marepo`` command run as the driver of ``benchmarks/scale.py``, with what the benchmark reads off it.

    python -m benchmarks.scale_probe OUT.json run CONFIG --stages map,generate ...

Runs :func:`orchestration.cli.main` on the arguments after ``OUT.json`` in this process and writes
``OUT.json``: the exit code, wall and CPU seconds, peak RSS (``ru_maxrss``), the storage requests the
driver's boto3 client sent, by kind (:class:`RequestCounter`: a botocore ``before-send`` hook on the real
client, so every HTTP attempt counts, retries and paginated LIST pages included; Arrow's S3 reads go
around boto3 and are counted by the benchmark's proxy only), and the times of the pipeline's own log
records that mark a stage's start, the end of its planning and its skip (:class:`StageClock`), and the
driver's resident memory sampled through the run (:class:`RssSampler`), to tell which phase grows with N.
With ``MAREPO_SCALE_TRACEMALLOC=FRAMES`` set (e.g. 1, or 10 for attribution: the run takes ~3x longer)
it also records the Python heap's peak per phase and the largest allocations each phase left behind,
by traceback: RSS growth that the Python heap does not show is native memory (Ray's core worker,
Arrow, the allocator).
"""

from __future__ import annotations

import ctypes
import json
import logging
import math
import os
import re
import resource
import sys
import tempfile
import threading
import time
import tracemalloc
from array import array
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from urllib.parse import unquote

from orchestration.runtime import release_free_memory
from pipelines.store import storage as storage_lib

# botocore operation -> request kind (the kinds of benchmarks.latency_proxy.request_kind).
OPERATION_KINDS = {
    "ListObjectsV2": "LIST", "ListObjects": "LIST", "GetObject": "GET", "HeadObject": "HEAD",
    "HeadBucket": "HEAD", "PutObject": "PUT", "CopyObject": "PUT", "CreateMultipartUpload": "PUT",
    "UploadPart": "PUT", "CompleteMultipartUpload": "PUT", "AbortMultipartUpload": "DELETE",
    "DeleteObject": "DELETE", "DeleteObjects": "DELETE",
}
# The log records (message templates) of orchestration.pipeline and orchestration.executor that time a pass.
STAGE_RUNNING = "stage %s: running"
STAGE_SKIPPED = "stage %s: already done (%s/_SUCCESS), skipping"
STAGE_PLANNED = "[%s] %d units: %d done, %d to run"
TRACEMALLOC_ENV = "MAREPO_SCALE_TRACEMALLOC"  # frames per traceback; unset: no tracing
TOP_ALLOCATIONS = 30


class RequestCounter:
    """Counts the S3 requests of every boto3 client built by :mod:`pipelines.store.storage` in this
    process from :meth:`install` on: ``counts`` is a Counter by kind, ``operations`` by operation name."""

    def __init__(self):
        self.counts: Counter = Counter()
        self.operations: Counter = Counter()
        self.prefixes: Counter = Counter()

    def install(self) -> RequestCounter:
        build = storage_lib._build_boto_client

        def counted_client():
            client = build()
            client.meta.events.register("before-send.s3", self._count)
            return client

        storage_lib._build_boto_client = counted_client
        return self

    @contextmanager
    def watching(self, client) -> Iterator[RequestCounter]:
        """Count the requests of an already built boto3 ``client`` (e.g. a test process's cached one)
        for the block."""
        client.meta.events.register("before-send.s3", self._count)
        try:
            yield self
        finally:
            client.meta.events.unregister("before-send.s3", self._count)

    def _count(self, request=None, event_name: str = "", **_) -> None:
        operation = event_name.rsplit(".", 1)[-1]
        self.operations[operation] += 1
        self.counts[OPERATION_KINDS.get(operation, "OTHER")] += 1
        self.prefixes[f"{operation} {key_prefix(getattr(request, 'url', ''))}"] += 1


def key_prefix(url: str) -> str:
    """The folder of a request's object key (a listing's ``prefix=``), the run folder and scene ids
    shown as ``*`` so that requests group by kind of record, e.g. ``marepo/runs/*/_markers/map``."""
    path, _, query = url.partition("://")[2].partition("/")[2].partition("?")
    listed = re.search(r"(?:^|&)prefix=([^&]*)", query)
    key = f"{path}/{unquote(listed.group(1))}" if listed else unquote(path).rsplit("/", 1)[0]
    return re.sub(r"/s\d{5}[^/]*", "/*", re.sub(r"^([^/]+/runs)/[^/]+", r"\1/*", key.rstrip("/")))


class StageClock(logging.Handler):
    """Monotonic times of the pipeline's stage records: ``events`` is a list of ``(what, stage, t)``
    with ``what`` in ``running``, ``planned``, ``skipped``."""

    TEMPLATES = {STAGE_RUNNING: "running", STAGE_PLANNED: "planned", STAGE_SKIPPED: "skipped"}

    def __init__(self):
        super().__init__(logging.INFO)
        self.events: list[tuple[str, str, float]] = []
        self.python_mb: list[dict] = []  # with tracemalloc on: the Python heap's peak of each phase
        self.pymalloc_mb: list[dict] = []
        self._snapshot = None

    def emit(self, record: logging.LogRecord) -> None:
        what = self.TEMPLATES.get(record.msg) if isinstance(record.msg, str) else None
        if what and record.args:
            self.events.append((what, str(record.args[0]), time.monotonic()))
            self.phase_ended(f"{what} {record.args[0]}")

    def phase_ended(self, next_phase: str) -> None:
        """Python's small-object allocator at the end of each phase (:func:`pymalloc_mb`); with tracemalloc
        tracing also the Python heap's current and peak MB of the phase that ends here, and the allocations
        it left behind (the largest growths since the last phase, by traceback)."""
        self.pymalloc_mb.append({"until": next_phase, **pymalloc_mb()})
        if not tracemalloc.is_tracing():
            return
        current, peak = tracemalloc.get_traced_memory()
        snapshot = tracemalloc.take_snapshot()
        grown = snapshot.compare_to(self._snapshot, "traceback")[:TOP_ALLOCATIONS] if self._snapshot else []
        self._snapshot = snapshot
        self.python_mb.append({"until": next_phase, "current_mb": round(current / 2**20, 2),
                               "peak_mb": round(peak / 2**20, 2),
                               "grown": [{"mb": round(g.size_diff / 2**20, 3), "blocks": g.count_diff,
                                          "where": g.traceback.format()} for g in grown]})
        tracemalloc.reset_peak()

    def install(self) -> StageClock:
        for name in ("orchestration.pipeline", "orchestration.executor"):
            logging.getLogger(name).addHandler(self)
        return self


def pymalloc_mb() -> dict[str, float]:
    """Python's small-object allocator (``sys._debugmallocstats``, which writes to fd 2): ``arenas`` its
    arenas' MB (anonymous memory, outside ``malloc``), ``in_blocks`` what live objects use of them and
    ``free_in_arenas`` what they hold free: arenas return to the OS only when wholly free."""
    with tempfile.TemporaryFile(mode="w+") as tmp:
        sys.stderr.flush()
        saved = os.dup(2)
        os.dup2(tmp.fileno(), 2)
        try:
            sys._debugmallocstats()
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        tmp.seek(0)
        stats = {}
        for line in tmp:
            name, _, value = line.partition("=")
            stats[name.strip()] = value.strip().replace(",", "")
    arenas = next((value for name, value in stats.items() if name.endswith("bytes/arena")), "0")
    blocks, free = stats.get("# bytes in allocated blocks", "0"), stats.get("# bytes in available blocks", "0")
    return {name: round(int(value) / 2**20, 2) for name, value in
            (("arenas", arenas), ("in_blocks", blocks), ("free_in_arenas", free))}


class _MallInfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in
                ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks",
                 "keepcost")]


def malloc_in_use_mb() -> float | None:
    """glibc's bytes handed out by ``malloc`` and not freed (``mallinfo2``: uordblks + hblkhd); None
    where the C library has no ``mallinfo2`` (musl, glibc < 2.33)."""
    try:
        mallinfo2 = ctypes.CDLL(None).mallinfo2
    except AttributeError:
        return None
    mallinfo2.restype = _MallInfo2
    info = mallinfo2()
    return (info.uordblks + info.hblkhd) / 2**20


PARTS = ("RssAnon", "RssFile", "RssShmem")


def rss_parts_mb() -> dict[str, float]:
    """The resident set by kind (``/proc/self/status``): ``RssAnon`` (heap, arenas, stacks), ``RssFile``
    (code and mapped files) and ``RssShmem`` (shared memory, e.g. Ray's object store)."""
    parts = {}
    with open("/proc/self/status") as f:
        for line in f:
            name, _, value = line.partition(":")
            if name in PARTS:
                parts[name] = int(value.split()[0]) / 1024
    return parts


class RssSampler:
    """The process's resident set every ``period_s`` on a daemon thread, by kind (:func:`rss_parts_mb`)
    and ``malloc`` (:func:`malloc_in_use_mb`, NaN without it); ``by_phase`` splits them at the
    :class:`StageClock` records. Samples are kept in float arrays (48 bytes a sample): the probe's own
    memory must not grow with the run's length the way the measured driver's might."""

    COLUMNS = ("t", "rss", *PARTS, "malloc")

    def __init__(self, period_s: float = 0.25):
        self.period_s = period_s
        self.samples = {name: array("d") for name in self.COLUMNS}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="rss-sampler", daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            parts = rss_parts_mb()
            malloc = malloc_in_use_mb()
            row = {"t": time.monotonic(), "rss": sum(parts.get(name, 0.0) for name in PARTS), **parts,
                   "malloc": math.nan if malloc is None else malloc}
            for name in self.COLUMNS:
                self.samples[name].append(row.get(name, math.nan))
            self._stop.wait(self.period_s)

    def __enter__(self) -> RssSampler:
        self._thread.start()
        return self

    def __exit__(self, *_) -> None:
        self._stop.set()
        self._thread.join()

    def by_phase(self, events: list[tuple[str, str, float]], start: float) -> list[dict]:
        """The highest and last resident MB of each phase (and the last sample's parts): before the first
        stage record (imports, config, preflight), then from each record to the next (a stage's planning,
        its units, its manifest)."""
        edges = [("start", "", start)] + sorted(events, key=lambda e: e[2]) + [("end", "", float("inf"))]
        times, rss = self.samples["t"], self.samples["rss"]
        phases = []
        for (what, stage, t), (_, _, t_next) in zip(edges, edges[1:]):
            inside = [i for i, ts in enumerate(times) if t <= ts < t_next]
            if inside:
                values = {name: self.samples[name][inside[-1]] for name in (*PARTS, "malloc")}
                last = {name: None if math.isnan(mb) else round(mb, 1) for name, mb in values.items()}
                phases.append({"from": f"{what} {stage}".strip(), "from_s": round(t - start, 2),
                               "max_mb": round(max(rss[i] for i in inside), 1), "last_mb": round(rss[inside[-1]], 1),
                               "last_parts_mb": last})
        return phases


def stage_times(events: list[tuple[str, str, float]], start: float, end: float) -> dict[str, dict]:
    """Per stage: ``seconds`` from its start (``running`` or ``skipped``) to the next stage's start (or
    ``end``), ``planning_s`` from its start to its ``planned`` record (None for a skipped stage), and
    ``skipped``; times relative to ``start``."""
    starts = [(stage, t, what == "skipped") for what, stage, t in events if what in ("running", "skipped")]
    planned = {stage: t for what, stage, t in events if what == "planned"}
    out = {}
    for i, (stage, t, skipped) in enumerate(starts):
        t_next = starts[i + 1][1] if i + 1 < len(starts) else end
        out[stage] = {"started_s": t - start, "seconds": t_next - t, "skipped": skipped,
                      "planning_s": planned[stage] - t if stage in planned else None}
    return out


def main(argv: list[str]) -> int:
    out, command = Path(argv[0]), argv[1:]
    if os.environ.get(TRACEMALLOC_ENV):  # the Python heap per phase (allocations ~2x slower)
        tracemalloc.start(int(os.environ[TRACEMALLOC_ENV]))
    counter = RequestCounter().install()
    clock = StageClock().install()
    from orchestration.cli import main as marepo  # after the hooks: the CLI builds the clients
    clock.phase_ended("start")
    t0, cpu0 = time.monotonic(), time.process_time()
    with RssSampler() as rss:
        code = marepo(command)
    t1 = time.monotonic()
    clock.phase_ended("end")
    usage = resource.getrusage(resource.RUSAGE_SELF)
    # What the allocator keeps free at the end, against what the driver still holds.
    end_mb = rss_parts_mb()
    release_free_memory()
    trimmed_mb = rss_parts_mb()
    out.write_text(json.dumps({
        "command": command, "exit_code": code, "wall_s": t1 - t0, "cpu_s": time.process_time() - cpu0,
        "peak_rss_mb": usage.ru_maxrss / 1024, "requests": dict(counter.counts),
        "operations": dict(counter.operations),
        "prefixes": dict(counter.prefixes.most_common()), "stages": stage_times(clock.events, t0, t1),
        "rss_by_phase": rss.by_phase(clock.events, t0), "python_heap_by_phase": clock.python_mb,
        "pymalloc_by_phase": clock.pymalloc_mb, "rss_end_mb": end_mb, "rss_end_after_trim_mb": trimmed_mb},
        indent=2))
    return code


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
