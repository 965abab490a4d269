"""A ``marepo`` command run as the driver of ``benchmarks/scale.py``, with what the benchmark reads off it.

    python -m benchmarks.scale_probe OUT.json run CONFIG --stages map,generate ...

Runs :func:`orchestration.cli.main` on the arguments after ``OUT.json`` in this process and writes
``OUT.json``: the exit code, wall and CPU seconds, peak RSS (``ru_maxrss``), the storage requests the
driver's boto3 client sent, by kind (:class:`RequestCounter`: a botocore ``before-send`` hook on the real
client, so every HTTP attempt counts, retries and paginated LIST pages included; Arrow's S3 reads go
around boto3 and are counted by the benchmark's proxy only), and the times of the pipeline's own log
records that mark a stage's start, the end of its planning and its skip (:class:`StageClock`).
"""

from __future__ import annotations

import json
import logging
import re
import resource
import sys
import time
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from urllib.parse import unquote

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

    def emit(self, record: logging.LogRecord) -> None:
        what = self.TEMPLATES.get(record.msg) if isinstance(record.msg, str) else None
        if what and record.args:
            self.events.append((what, str(record.args[0]), time.monotonic()))

    def install(self) -> StageClock:
        for name in ("orchestration.pipeline", "orchestration.executor"):
            logging.getLogger(name).addHandler(self)
        return self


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
    counter = RequestCounter().install()
    clock = StageClock().install()
    from orchestration.cli import main as marepo  # after the hooks: the CLI builds the clients
    t0, cpu0 = time.monotonic(), time.process_time()
    code = marepo(command)
    t1 = time.monotonic()
    usage = resource.getrusage(resource.RUSAGE_SELF)
    out.write_text(json.dumps({
        "command": command, "exit_code": code, "wall_s": t1 - t0, "cpu_s": time.process_time() - cpu0,
        "peak_rss_mb": usage.ru_maxrss / 1024, "requests": dict(counter.counts),
        "operations": dict(counter.operations),
        "prefixes": dict(counter.prefixes.most_common()), "stages": stage_times(clock.events, t0, t1)}, indent=2))
    return code


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
