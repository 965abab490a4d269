"""The executor: a bounded window of tasks in flight (linear work in the units); a complete rerun reads
each marker once and lists the objects instead of a HEAD per object.

Ray runs here, but not 20,000 tasks in a test's time: the loop is driven by a stand-in for Ray's task
API (submit, wait, get) that counts what each wait is handed; the units' markers are on real storage."""

from __future__ import annotations

import collections
import ctypes
import functools
import gc
import pathlib
import threading
import tracemalloc
import weakref
from types import SimpleNamespace

import pytest

from benchmarks.scale_probe import rss_parts_mb
from orchestration import executor
from orchestration.autoscaler import NodeType
from orchestration.runtime import release_free_memory
from pipelines.store import markers
from pipelines.store.manifest import write_manifest
from pipelines.store.storage import LocalStorage, Storage
from pipelines.store.units import Fingerprint, StageDef, Unit, UnitResult


class _FakeRay:
    """Tasks that finish in submission order; with ``run_units`` each runs (here, with the real marker
    protocol) when its result is fetched. Counts the refs every wait scans and those in flight."""

    def __init__(self, run_units: bool):
        self.run_units = run_units
        self.scanned = self.submitted = self.in_flight = self.most_in_flight = 0
        self.calls = {}

    def remote(self, **_):
        return lambda fn: SimpleNamespace(options=lambda **_: SimpleNamespace(remote=self._submit))

    def _submit(self, stage, unit, storage):
        self.submitted += 1
        self.in_flight += 1
        self.most_in_flight = max(self.most_in_flight, self.in_flight)
        ref = (self.submitted, unit.key)
        self.calls[ref] = (stage, unit, storage)
        return ref

    def wait(self, refs, num_returns, timeout=None):
        self.scanned += len(refs)
        oldest = min(refs)
        return [oldest], [r for r in refs if r != oldest]

    def get(self, ref):
        self.in_flight -= 1
        call = self.calls.pop(ref)
        if self.run_units:
            return markers.run_unit(*call)
        return {"attempt": 1, "status": "done", "rows": 0, "bytes": 0, "marker": {}}


def _write_parts(unit: Unit, storage, attempt: int, parts: int = 0) -> UnitResult:
    objects = [markers.put(storage, f"shards/{unit.scene}/{unit.direction}/part-{k:05d}.parquet", b"x" * (k + 1))
               for k in range(parts)]
    return UnitResult(objects=objects, rows=parts)


def _stage(parts: int) -> StageDef:
    return StageDef("generate", run=functools.partial(_write_parts, parts=parts),
                    outputs=lambda unit: [f"shards/{unit.scene}/{unit.direction}/"], num_cpus=1, num_gpus=0,
                    max_retries=0)


def _units(n: int) -> list[Unit]:
    return [Unit("generate", f"s{i:05d}", "orig", Fingerprint({"config": "x"}), {}) for i in range(n)]


class _CountedProgress(executor.Progress):
    """The executor's progress counter, its last count kept for the test."""

    last_n = 0

    def update(self, k: int = 1) -> None:
        super().update(k)
        _CountedProgress.last_n = self.n


def _scheduled(tmp_path, monkeypatch, n_units: int) -> _FakeRay:
    fake = _FakeRay(run_units=False)
    monkeypatch.setattr(executor, "ray", fake)
    monkeypatch.setattr(executor, "Progress", _CountedProgress)
    report = executor.run_stage(_stage(parts=0), _units(n_units), Storage.from_uri(tmp_path / f"run-{n_units}"))
    assert len(report.done_now) == n_units and fake.submitted == n_units
    assert _CountedProgress.last_n == n_units  # one step of the progress line per unit returned
    return fake


def test_scheduling_loop_is_linear_in_the_units(tmp_path, monkeypatch):
    monkeypatch.setattr(executor, "MAX_IN_FLIGHT", 16, raising=False)  # small: the bound shows at test size
    small, large = (_scheduled(tmp_path, monkeypatch, n) for n in (1000, 2000))
    # Every wait scans at most the window: twice the units, twice the work (a wait on every pending
    # task after each completion would scan n^2 / 2 refs: 500,500 and 2,001,000 here).
    assert small.most_in_flight == large.most_in_flight == 16
    assert small.scanned <= 16 * 1000 and large.scanned <= 16 * 2000
    assert large.scanned <= 2.05 * small.scanned


def test_in_flight_window_is_twice_what_the_cluster_runs_at_once():
    stage = _stage(parts=0)  # 1 CPU per unit
    gpu_stage = StageDef("map", run=None, outputs=lambda unit: [], num_cpus=1, num_gpus=1, max_retries=0)
    two_workers = [NodeType("live head", {"CPU": 0.0}), NodeType("live a", {"CPU": 1.0}), NodeType("live b", {"CPU": 1.0})]
    assert executor.in_flight_window(stage, two_workers) == executor.MIN_IN_FLIGHT  # 4, raised to the floor
    group = NodeType("autoscaler gpu", {"CPU": 16.0, "GPU": 4.0}, count=10)  # 10 nodes at most, from 0
    assert executor.in_flight_window(gpu_stage, [NodeType("live head", {"CPU": 8.0}), group]) == 80
    assert executor.in_flight_window(stage, [group]) == 320
    assert executor.in_flight_window(stage, [NodeType("huge", {"CPU": 64.0}, count=100)]) == executor.MAX_IN_FLIGHT
    unbounded = NodeType("autoscaler cpu", {"CPU": 4.0}, count=-1)
    assert executor.in_flight_window(stage, [unbounded]) == executor.MAX_IN_FLIGHT
    assert executor.in_flight_window(gpu_stage, [unbounded]) == executor.MIN_IN_FLIGHT  # holds no unit


def test_a_two_slot_cluster_gets_units_in_a_small_window(tmp_path, monkeypatch):
    # Ray's core worker holds each submitted, unfinished task in the driver's native memory: a window of
    # 1,024 on two slots grew the driver's RSS with the stage (benchmarks/ray_driver_memory.py).
    monkeypatch.setattr(executor, "_cluster_nodes", lambda config: [NodeType("live a", {"CPU": 1.0}),
                                                                    NodeType("live b", {"CPU": 1.0})])
    assert _scheduled(tmp_path, monkeypatch, 200).most_in_flight == executor.MIN_IN_FLIGHT


def _paper_units(n: int) -> list[Unit]:
    """Generate units as the planner makes them at paper size: six sha256 fingerprint parts, the payload."""
    sha = [f"{i:064x}" for i in range(n)]
    return [Unit("generate", f"s{i // 2:05d}", ("orig", "flip")[i % 2],
                 Fingerprint({k: sha[i] for k in ("config", "code", "encoder", "head", "seed", "inputs")}),
                 {"dataset": "s3://marepo/datasets/mapfree/train", "scene_prefix": f"train/s{i // 2:05d}",
                  "layout": "mapfree", "dataset_cache": "", "dataset_cache_gb": 50.0, "seed": 0,
                  "encoder_sha256": sha[0], "head_sha256": sha[i]}) for i in range(n)]


def _driver_kept_mb(tmp_path, monkeypatch, n: int) -> float:
    """What the driver holds after running a stage of ``n`` units (9 shards each, real markers) and writing
    its manifest, the units' plan excluded: Python memory allocated since the stage began and still
    alive while its report is (pathlib's process-wide table of interned path parts left out: its resizes
    are the process's, not this stage's)."""
    monkeypatch.setattr(executor, "ray", _FakeRay(run_units=True))
    storage = Storage.from_uri(tmp_path / f"run-{n}")
    units = _paper_units(n)
    tracemalloc.start()
    try:
        report = executor.run_stage(_stage(parts=9), units, storage)
        write_manifest(storage, "generate", units, report.quarantined, retried=report.retried, found=report.markers)
        snapshot = tracemalloc.take_snapshot().filter_traces([tracemalloc.Filter(False, pathlib.__file__)])
        assert len(report.done_now) == n
        return sum(stat.size for stat in snapshot.statistics("filename")) / 1e6
    finally:
        tracemalloc.stop()


@pytest.mark.skipif(not hasattr(ctypes.CDLL(None), "malloc_trim"), reason="glibc only (malloc_trim)")
def test_free_memory_the_allocator_kept_goes_back_to_the_os():
    """50 MB freed below a block still in use stay resident (glibc trims only its heap's top by itself)
    until :func:`release_free_memory` returns them."""
    libc = ctypes.CDLL(None)
    libc.malloc.restype, libc.free.argtypes = ctypes.c_void_p, [ctypes.c_void_p]
    blocks = [libc.malloc(64 * 1024) for _ in range(800)]
    for block in blocks:
        ctypes.memset(block, 1, 64 * 1024)
    for block in blocks[:-1]:
        libc.free(block)
    try:
        before = rss_parts_mb()["RssAnon"]
        assert release_free_memory()
        assert before - rss_parts_mb()["RssAnon"] >= 40
    finally:
        libc.free(blocks[-1])


def test_release_free_memory_frees_unreachable_cycles():
    """Reference cycles nobody reaches (what each boto3 ``download_file`` leaves) are freed by
    :func:`release_free_memory`, not left for an automatic collection that a large heap defers."""
    class Node:
        pass

    enabled = gc.isenabled()
    gc.disable()  # no automatic collection in between: only the call under test may free the cycle
    try:
        node = Node()
        node.self = node
        alive = weakref.ref(node)
        del node
        assert alive() is not None
        release_free_memory()
        assert alive() is None
    finally:
        if enabled:
            gc.enable()


@pytest.mark.slow  # ~10 s or more: out of the fast tier
def test_driver_memory_grows_at_most_1_mb_per_100_units(tmp_path, monkeypatch):
    small, large = (_driver_kept_mb(tmp_path, monkeypatch, n) for n in (100, 600))
    assert (large - small) / 5 <= 1.0, f"{small:.2f} MB at 100 units, {large:.2f} MB at 600"


class _CountingStorage(LocalStorage):
    """Local storage that counts its requests by kind, as S3 would bill them (``sizes`` and ``list`` are
    one LIST; a call made inside another, such as ``sizes`` listing, is not counted again)."""

    KINDS = {"read_bytes": "GET", "read_blocks": "GET", "exists": "HEAD", "size": "HEAD", "list": "LIST",
             "sizes": "LIST", "write_bytes": "PUT", "create_only": "PUT", "delete": "DELETE"}

    def __init__(self, root):
        super().__init__(root)
        self.requests, self.reads, self._inside = collections.Counter(), collections.Counter(), threading.local()

    def _request(self, name, *args):
        outer = not getattr(self._inside, "active", False)
        if outer:
            self.requests[self.KINDS[name]] += 1
            if name in ("read_bytes", "read_blocks"):
                self.reads[args[0]] += 1
        self._inside.active = True
        try:
            return getattr(LocalStorage, name)(self, *args)
        finally:
            self._inside.active = not outer


for _name in _CountingStorage.KINDS:
    setattr(_CountingStorage, _name, lambda self, *args, _name=_name: self._request(_name, *args))


def test_a_complete_rerun_costs_at_most_two_requests_per_unit(tmp_path, monkeypatch):
    fake = _FakeRay(run_units=True)
    monkeypatch.setattr(executor, "ray", fake)
    units = _units(40)
    first = executor.run_stage(_stage(parts=3), units, Storage.from_uri(tmp_path / "run"))
    assert len(first.done_now) == 40
    counting = _CountingStorage(tmp_path / "run")
    again = executor.run_stage(_stage(parts=3), units, counting)
    assert len(again.skipped) == 40 and not again.done_now and fake.submitted == 40  # nothing ran again
    # The objects' sizes from listings, not a HEAD per object (3 per unit here).
    assert sum(counting.requests.values()) <= 2 * 40 and counting.requests["HEAD"] == 0, counting.requests
    # The manifest and _SUCCESS written from the markers the check read: each read once in the stage.
    executor._finish(counting, "generate", units, again, "units of shards")
    assert set(counting.reads.values()) == {1} and len(counting.reads) == 40
    table = counting.read_parquet("generate/manifest.parquet")
    assert table.num_rows == 3 * 40 and counting.read_json("generate/_SUCCESS")["units"] == 40
    # Damage is still found from the listing: a truncated part redoes its unit only.
    (tmp_path / "run" / "shards/s00007/orig/part-00002.parquet").write_bytes(b"x")
    redo = executor.run_stage(_stage(parts=3), units, Storage.from_uri(tmp_path / "run"))
    assert redo.done_now == ["generate/s00007.orig"] and "1 bytes, marker says 3" in redo.redone["generate/s00007.orig"]
