"""The executor's scheduling loop: a bounded window of tasks in flight, linear work in the units.

Ray runs here, but not 20,000 tasks in a test's time: the loop is driven by a stand-in for Ray's task
API (submit, wait, get) that counts what each wait is handed; the units' markers are on real storage."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from orchestration import executor
from pipelines.store.storage import Storage
from pipelines.store.units import Fingerprint, StageDef, Unit


class _FakeRay:
    """Tasks that finish in submission order; counts the refs every wait scans and those in flight."""

    def __init__(self):
        self.scanned = self.submitted = self.in_flight = self.most_in_flight = 0

    def remote(self, **_):
        return lambda fn: SimpleNamespace(options=lambda **_: SimpleNamespace(remote=self._submit))

    def _submit(self, stage, unit, storage):
        self.submitted += 1
        self.in_flight += 1
        self.most_in_flight = max(self.most_in_flight, self.in_flight)
        return (self.submitted, unit.key)

    def wait(self, refs, num_returns):
        self.scanned += len(refs)
        oldest = min(refs)
        return [oldest], [r for r in refs if r != oldest]

    def get(self, ref):
        self.in_flight -= 1
        return {"attempt": 1, "status": "done", "rows": 1, "bytes": 1}


def _scheduled(tmp_path, monkeypatch, n_units: int) -> _FakeRay:
    fake = _FakeRay()
    monkeypatch.setattr(executor, "ray", fake)
    stage = StageDef("map", run=None, outputs=lambda unit: [], num_cpus=1, num_gpus=0, max_retries=0)
    units = [Unit("map", f"s{i:05d}", "orig", Fingerprint({"config": "x"}), {}) for i in range(n_units)]
    report = executor.run_stage(stage, units, Storage.from_uri(tmp_path / f"run-{n_units}"))
    assert len(report.done_now) == n_units and fake.submitted == n_units
    return fake


def test_scheduling_loop_is_linear_in_the_units(tmp_path, monkeypatch):
    monkeypatch.setattr(executor, "MAX_IN_FLIGHT", 16, raising=False)  # small: the bound shows at test size
    small, large = (_scheduled(tmp_path, monkeypatch, n) for n in (1000, 2000))
    # Every wait scans at most the window: twice the units, twice the work (a wait on every pending
    # task after each completion would scan n^2 / 2 refs: 500,500 and 2,001,000 here).
    assert small.most_in_flight == large.most_in_flight == 16
    assert small.scanned <= 16 * 1000 and large.scanned <= 16 * 2000
    assert large.scanned <= 2.05 * small.scanned
