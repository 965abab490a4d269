"""Targets of the tests' spawned worker processes. A spawned process imports the module of its target,
so this one stays light: no torch, Ray or MLflow, and no conftest (its import clears the AWS variables)."""

from __future__ import annotations

from pipelines.store.storage import Storage


def race_create_only(storage: Storage, me: int, rounds: int, barrier, results) -> None:
    """Writer ``me`` of a create-only race: each round, after the barrier, both create the same key."""
    storage.create_only(f"warm-up/{me}", b"")  # clients (and the S3 capability probe) ready before racing
    for r in range(rounds):
        barrier.wait(timeout=60)
        results.put((r, me, storage.create_only(f"_markers/round-{r}.json", f"writer {me} round {r}".encode())))


def fetch_scene(payload: dict, barrier, results) -> None:
    """One of the workers that ask for the same cached scene at once; puts its fetch record."""
    # Imported in this worker only: pipelines.store.dataset_source loads torch, which the racing writers
    # do not need.
    from marepo.datasets import read_scene
    from pipelines.store.dataset_source import open_scene
    barrier.wait(timeout=60)
    with open_scene(payload) as (folder, record):
        results.put({**record, "frames": len(read_scene(folder, "mapfree").scans[0].frames)})
