"""Chaos: the tiny pipeline (map -> generate -> train) under SIGKILLs, and under an S3 outage.

* Three crash/resume cycles of `marepo run` as a separate driver process on the session's Ray: in map a
  worker dies (fault point) and the driver is SIGKILLed once a seeded number of heads is done; in
  generate a worker dies after its first shard and the driver is killed at the first finished unit; in
  train the driver is killed at a seeded checkpoint. The fourth invocation finishes. Then the dataset
  is row-identical to an uninterrupted run's, the pipeline has one MLflow run, and train one MLflow run
  whose metric history has no duplicated step.
* The S3 server (its own SeaweedFS here, so the session's is never disturbed) is SIGKILLed in the
  middle of generate and restarted a few seconds later on the same ports: the run rides it out through
  the clients' retries or fails naming the storage error; the rerun completes row-identical, with no
  unit left running and no unfinished multipart upload.

Kills are triggered by observable progress (markers, checkpoints, shards on storage), never by sleeps;
worker kills use the one test-only seam, ``pipelines.store.faults.FAULT_ENV`` (``unit_point``).
"""

from __future__ import annotations

import os
import random
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient

from orchestration.cli import main
from orchestration.pipeline import open_failures
from orchestration.tracking import PIPELINE_RECORD_KEY
from orchestration.services import SeaweedS3Server
from pipeline_helpers import RAY_WORKER_LINE_PREFIXES, TINY, set_args, tiny_world, wait_for
from pipelines.store import faults, verify
from pipelines.store.manifest import read_manifest
from pipelines.store.storage import Storage

pytestmark = pytest.mark.slow

SEED = 23
REPO = Path(__file__).resolve().parents[1]
# Many short epochs (2 steps each, ~0.15 s on a fast host): the driver is killed after an early epoch's
# checkpoint, and its Ray Train workers run on until Ray sees the driver gone; with 3 epochs they once
# finished the training first (all three checkpoints within 0.3 s), leaving nothing to resume.
TRAIN_EPOCHS = 30


def _overrides(dataset: Path) -> list[str]:
    return [*TINY, f"run.dataset={dataset}", f"regressor.optim.epochs={TRAIN_EPOCHS}"]


def _dataset_table(run_storage):
    return run_storage.read_parquet(read_manifest(run_storage, "generate").column("key").to_pylist())


@pytest.fixture(scope="module")
def reference(tmp_path_factory, ray_cluster):
    """The uninterrupted run's dataset (map + generate), in this process."""
    root = tmp_path_factory.mktemp("chaos-ref")
    dataset = tiny_world()
    argv = ["run", "demo", *set_args(_overrides(dataset)), "--stages", "map,generate", "--storage", str(root / "runs"),
            "--mlflow-uri", f"sqlite:///{root / 'mlflow.db'}"]
    assert main(argv) == 0
    return {"dataset": dataset, "rows": _dataset_table(Storage.from_uri(root / "runs").child("demo"))}


def _assert_a_quiet_console(output: str) -> None:
    """A default (not ``--verbose``) driver's output in a file: marepo's lines only, no ANSI codes, and the
    train stage's own final progress line (issue 32 item 5; the unit tests are in tests/test_console.py)."""
    assert not [line for line in output.splitlines() if line.startswith(RAY_WORKER_LINE_PREFIXES)]
    assert "\x1b[" not in output
    for noise in ("Reporting training result", "UserWarning", "Successfully registered model", "mlflow.pyfunc"):
        assert noise not in output, noise
    assert re.search(r"^.*\[train regressor\] (\d+)/\1 \(100%\) [0-9.]+ steps/s ETA 0s, epoch (\d+)/\2, "
                     r"loss [0-9.e+-]+, [0-9.]+ samples/s$", output, re.MULTILINE), output[-4000:]


class Driver:
    """`marepo run` in its own process, joined to the session's Ray cluster."""

    def __init__(self, ray_cluster, dataset: Path, storage: str, mlflow_uri: str, log_dir: Path,
                 stages: str = "map,generate,train", env: dict | None = None):
        self.argv = [sys.executable, "-m", "orchestration.cli", "run", "demo", *set_args(_overrides(dataset)),
                     "--stages", stages, "--storage", storage, "--mlflow-uri", mlflow_uri,
                     "--ray-address", ray_cluster.get_runtime_context().gcs_address]
        self.env = {**os.environ, "PYTHONPATH": str(REPO), **(env or {})}
        self.log_dir = log_dir
        self.count = 0

    def start(self, fault: str = "") -> subprocess.Popen:
        self.count += 1
        env = {**self.env, faults.FAULT_ENV: fault} if fault else self.env
        self.log = self.log_dir / f"driver-{self.count}.log"
        with open(self.log, "wb") as out:
            return subprocess.Popen(self.argv, cwd=REPO, env=env, stdout=out, stderr=subprocess.STDOUT)

    def tail(self) -> str:
        return self.log.read_text(errors="replace")[-4000:]

    def kill_when(self, proc: subprocess.Popen, condition, what: str, timeout_s: float = 240) -> None:
        try:
            wait_for(lambda: condition() or proc.poll() is not None, timeout_s, what)
            assert proc.poll() is None, f"the driver ended before {what}:\n{self.tail()}"
        finally:
            proc.send_signal(signal.SIGKILL)
            proc.wait()


def test_three_crash_cycles_end_row_identical_with_one_history_per_stage(reference, ray_cluster, tmp_path):
    rng = random.Random(SEED)
    root = tmp_path / "runs"
    run = Storage.from_uri(root).child("demo")
    mlflow_uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    driver = Driver(ray_cluster, reference["dataset"], str(root), mlflow_uri, tmp_path)
    map_units = ["s00000.orig", "s00000.flip", "s00001.orig"]
    gen_units = ["s00000.orig", "s00000.flip"]

    # 1. map: one head's worker dies after training (Ray retries it); the driver dies after k heads.
    heads_done = rng.randint(1, 2)
    proc = driver.start(fault=f"map/{rng.choice(map_units)}@1:after_training")
    driver.kill_when(proc, lambda: len(run.list("_markers/map/")) >= heads_done, f"{heads_done} map markers")
    parent_id = run.read_json(PIPELINE_RECORD_KEY)["mlflow_run_id"]

    # 2. generate: a worker dies after its first shard; the driver dies at the first finished unit.
    proc = driver.start(fault=f"generate/{rng.choice(gen_units)}@1:after_shard_0")
    driver.kill_when(proc, lambda: run.list("_markers/generate/"), "a generate marker")

    # 3. train: the driver dies once a seeded epoch's checkpoint is on storage.
    epoch = rng.randint(1, 3)

    def checkpoint_of_epoch() -> bool:
        for key in run.list("train/regressor/checkpoint_"):
            try:
                if key.endswith("/meta.json") and run.read_json(key)["epoch"] >= epoch:
                    return True
            except (ValueError, FileNotFoundError):  # still being uploaded
                continue
        return False

    proc = driver.start()
    driver.kill_when(proc, checkpoint_of_epoch, f"the checkpoint of epoch {epoch}")
    train_id = run.read_json("train/regressor/mlflow_run.json")["mlflow_run_id"]

    # 4. the same command finishes.
    proc = driver.start()
    assert proc.wait(timeout=400) == 0, driver.tail()
    assert "ran: " in driver.tail() and "PIPELINE INCOMPLETE" not in driver.tail()
    _assert_a_quiet_console(driver.log.read_text(errors="replace"))

    assert _dataset_table(run).equals(reference["rows"])
    assert not run.list("_running/")
    assert not open_failures(run, "map") and not open_failures(run, "generate")  # retried ones ended in markers
    assert all(c.ok for c in verify.check_run(run, deep=True))
    # One MLflow history per stage: the pipeline run and train's run were reopened, never duplicated.
    assert run.read_json(PIPELINE_RECORD_KEY)["mlflow_run_id"] == parent_id
    assert run.read_json("train/regressor/mlflow_run.json")["mlflow_run_id"] == train_id
    mlc = MlflowClient(mlflow_uri)
    runs = mlc.search_runs([mlc.get_run(parent_id).info.experiment_id])
    assert [r.info.run_id for r in runs if r.info.run_name == "pipeline:demo"] == [parent_id]
    assert [r.info.run_id for r in runs if r.info.run_name == "train:regressor"] == [train_id]
    train = mlc.get_run(train_id)
    assert train.info.status == "FINISHED"
    for key in train.data.metrics:
        steps = [m.step for m in mlc.get_metric_history(train_id, key)]
        assert len(steps) == len(set(steps)), f"{key}: duplicated steps {sorted(steps)}"
    resumed = [m.step for m in mlc.get_metric_history(train_id, "resumed_from_step")]
    assert resumed, "the killed training resumed from a checkpoint"


def test_s3_outage_in_generate_is_ridden_out_or_named_and_the_rerun_completes(reference, ray_cluster, s3_server,
                                                                              tmp_path, monkeypatch):
    # The cluster's workers hold the session's S3 credentials in their environment (credentials never
    # travel with a job; the driver forwards only the endpoint): this server takes the same ones.
    with SeaweedS3Server(tmp_path / "s3", bucket="chaos", access_key=s3_server.access_key,
                         secret_key=s3_server.secret_key) as server:
        storage_root = f"s3://{server.bucket}/outage"
        for name, value in server.env().items():
            monkeypatch.setenv(name, value)  # this process reads the run from this server
        run = Storage.from_uri(storage_root).child("demo")
        driver = Driver(ray_cluster, reference["dataset"], storage_root, f"sqlite:///{tmp_path / 'mlflow.db'}",
                        tmp_path, stages="map,generate", env=server.env())
        proc = driver.start()
        try:
            wait_for(lambda: run.list("shards/") or proc.poll() is not None, 300, "the first shard")
            assert proc.poll() is None, driver.tail()
            os.killpg(server.pid, signal.SIGKILL)  # the whole server, mid-generate
            server._process.proc.wait()
            # The outage lasts until the restart: long enough for requests to fail and be retried.
            time.sleep(3)
            server.start()
            code = proc.wait(timeout=300)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        output = driver.tail()
        if code != 0:  # did not ride it out: then the storage error must be named
            assert any(s in output for s in ("EndpointConnectionError", "Could not connect", "Connection refused",
                                             "StorageError", server.endpoint_url)), output
        rerun = driver.start()
        assert rerun.wait(timeout=300) == 0, driver.tail()
        assert _dataset_table(run).equals(reference["rows"])
        assert not run.list("_running/")
        assert all(c.ok for c in verify.check_run(run, deep=True))
        uploads = server.client().list_multipart_uploads(Bucket=server.bucket, Prefix="outage/")
        assert not uploads.get("Uploads"), "a partial (multipart) object was left behind"
