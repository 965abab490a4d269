"""One driver per run folder (pipelines.store.driver_lease): refusal, heartbeat, takeover of dead or stale
holders, loss detection, release, and the refusal through ``marepo run`` and ``marepo status``."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time

import pytest

from orchestration.cli import main
from pipelines.config import load_config
from pipelines.store import driver_lease
from pipelines.store.driver_lease import LEASE_KEY, RunLocked
from pipelines.store.status import format_status, run_status
from pipelines.store.storage import Storage
from pipeline_helpers import TINY, set_args, tiny_world


@pytest.fixture
def storage(tmp_path):
    return Storage.from_uri(tmp_path / "runs").child("demo")


def wait_until(condition, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError("condition not reached in time")
        time.sleep(0.01)  # polling a condition, not a fixed wait


def exited_pid() -> int:
    """The pid of a process that has exited (so no process has it, for the moment)."""
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_second_driver_is_refused_until_the_first_releases(storage):
    lease = driver_lease.acquire(storage, interval_s=0.05, stale_after_s=30)
    record = storage.read_json(LEASE_KEY)
    assert record["pid"] == os.getpid() and record["host"] == socket.gethostname()
    first_beat = record["heartbeat"]
    wait_until(lambda: storage.read_json(LEASE_KEY)["heartbeat"] > first_beat)  # the heartbeat refreshes it
    with pytest.raises(RunLocked, match=rf"pid {os.getpid()} on host .*last heartbeat \d+ s ago"):
        driver_lease.acquire(storage, interval_s=0.05, stale_after_s=30)
    lease.check()  # still ours
    lease.release()
    assert not storage.exists(LEASE_KEY)
    with driver_lease.acquire(storage, interval_s=0.05, stale_after_s=30):
        assert storage.exists(LEASE_KEY)
    assert not storage.exists(LEASE_KEY)


def test_dead_or_stale_holders_are_taken_over(storage):
    now = time.time()
    # Same host, process gone: taken over at once, however fresh its heartbeat.
    storage.write_json(LEASE_KEY, {"token": "x", "host": socket.gethostname(), "pid": exited_pid(),
                                   "started": now, "heartbeat": now})
    with driver_lease.acquire(storage, interval_s=1, stale_after_s=30) as lease:
        assert storage.read_json(LEASE_KEY)["token"] == lease.record["token"]
    # Another host: alive while its heartbeat is fresh, taken over once it is stale.
    storage.write_json(LEASE_KEY, {"token": "y", "host": "elsewhere", "pid": 1, "started": now, "heartbeat": now})
    with pytest.raises(RunLocked, match="host 'elsewhere'"):
        driver_lease.acquire(storage, interval_s=1, stale_after_s=30)
    storage.write_json(LEASE_KEY, {"token": "y", "host": "elsewhere", "pid": 1, "started": now - 100,
                                   "heartbeat": now - 31})
    assert driver_lease.lease_status(storage, stale_after_s=30)["state"] == "stale"
    with driver_lease.acquire(storage, interval_s=1, stale_after_s=30) as lease:
        assert driver_lease.lease_status(storage, stale_after_s=30)["state"] == "alive"
    # A record without a valid pid, or an unreadable one (a crash mid-write on a store without atomic
    # puts), has no holder.
    storage.write_json(LEASE_KEY, {"token": "z", "host": socket.gethostname(), "pid": -1, "heartbeat": now})
    assert driver_lease.lease_status(storage)["state"] == "dead"
    storage.write_bytes(LEASE_KEY, b"{not json")
    with driver_lease.acquire(storage, interval_s=1, stale_after_s=30):
        pass


def test_a_lease_taken_over_is_detected_and_not_deleted(storage):
    lease = driver_lease.acquire(storage, interval_s=0.05, stale_after_s=30)
    other = {**lease.record, "token": "other-driver", "pid": 12345, "host": "elsewhere"}
    storage.write_json(LEASE_KEY, other)
    wait_until(lease.lost.is_set)
    with pytest.raises(RunLocked, match="another driver took over"):
        lease.check()
    lease.release()
    assert storage.read_json(LEASE_KEY)["token"] == "other-driver"  # the new holder's lease survives


def test_marepo_run_is_refused_while_another_driver_holds_the_run(tmp_path, capsys):
    root, data = tmp_path / "runs", tiny_world()  # inputs that pass the preflight, which runs first
    storage = Storage.from_uri(root).child("demo")
    now = time.time()
    storage.write_json(LEASE_KEY, {"token": "t", "host": "elsewhere", "pid": 4321, "started": now, "heartbeat": now})
    assert main(["run", "demo", *set_args(TINY), "--set", f"run.storage={root}", "--set", f"run.dataset={data}"]) == 2
    err = capsys.readouterr().err
    assert "pid 4321 on host 'elsewhere'" in err and "being driven by" in err
    assert not storage.exists("config.yaml")  # refused before anything was written
    report = run_status(load_config("demo", [f"run.storage={root}", f"run.dataset={data}", "run.eval_scenes=[]"]),
                        storage)
    assert report["driver"]["state"] == "alive" and report["driver"]["pid"] == 4321
    assert "driver: alive: pid 4321 on host 'elsewhere'" in format_status(report)
