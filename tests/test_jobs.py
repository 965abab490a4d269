"""`marepo submit` on a real `ray start --head` cluster: the demo pipeline as a Ray Job on the tiny
world, then a resubmission that resumes the run (a new attempt that redoes nothing)."""

from __future__ import annotations

import json
import socket
import sys
import time
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient

from orchestration import jobs
from orchestration.cli import build_parser, main
from orchestration.tracking import PIPELINE_RECORD_KEY
from pipelines.store.run_config import STAGES
from pipeline_helpers import TINY, assert_pipeline_outputs, marker_snapshot, set_args, tiny_world
from pipelines.config import load_config
from pipelines.store.storage import Storage

JOB_DEADLINE_S = 540  # a tiny pipeline takes ~3 min on idle 2 cores; much longer under load


def _wait(address: str, submission_id: str) -> str:
    deadline = time.monotonic() + JOB_DEADLINE_S
    while (status := jobs.job_status(address, submission_id)) not in ("SUCCEEDED", "FAILED", "STOPPED"):
        assert time.monotonic() < deadline, f"{submission_id} still {status} after {JOB_DEADLINE_S} s"
        time.sleep(0.5)
    return status


@pytest.mark.slow
@pytest.mark.timeout(1500)
def test_submit_runs_the_pipeline_and_resubmitting_resumes_it(ray_head, tmp_path, capsys):
    address = ray_head.dashboard_url
    storage = tmp_path / "runs"
    # Data and weights are not uploaded with the job: the cluster reads them from shared paths.
    overrides = [*TINY, f"run.dataset={tiny_world()}", f"encoder.path={load_config('demo').encoder.resolved_path()}"]
    argv = ["submit", "demo", *set_args(overrides), "--address", address, "--storage", str(storage),
            "--python", sys.executable]
    cfg = load_config("demo", overrides)
    base = jobs.submission_base_id(cfg)

    assert main(argv) == 0
    assert f"submitted {base}: attempt 1" in capsys.readouterr().out
    # While it runs, a resubmission reports the running attempt instead of starting a second driver.
    assert main(argv) == 0
    assert f"{base}: attempt 1 of run 'demo' is already" in capsys.readouterr().out
    # Status reads storage only, so it works while the job runs (once the job has written the run's
    # config: before that there is no run to show, which status says with exit code 2).
    deadline = time.monotonic() + JOB_DEADLINE_S
    while not (storage / "demo" / "config.yaml").exists():
        assert time.monotonic() < deadline and jobs.job_status(address, base) not in ("FAILED", "STOPPED")
        time.sleep(0.5)
    assert main(["status", "demo", *set_args(overrides), "--storage", str(storage), "--json"]) == 0
    assert [st["stage"] for st in json.loads(capsys.readouterr().out)["stages"]] == list(STAGES)
    status = _wait(address, base)
    logs = jobs.job_logs(address, base)
    assert status == "SUCCEEDED", logs[-3000:]
    assert f"ran: {', '.join(STAGES)}; skipped as already done: nothing" in logs

    run_storage = Storage.from_uri(storage).child("demo")
    assert_pipeline_outputs(run_storage, logs)
    # The default MLflow store is SQLite at the (shared) storage root; the job's parent run finished.
    parent_id = run_storage.read_json(PIPELINE_RECORD_KEY)["mlflow_run_id"]
    mlc = MlflowClient(f"sqlite:///{storage / 'mlflow.db'}")
    assert mlc.get_run(parent_id).info.status == "FINISHED"
    children = mlc.search_runs([mlc.get_run(parent_id).info.experiment_id],
                               f"tags.mlflow.parentRunId = '{parent_id}'")
    assert "train" in {c.data.tags.get("marepo.stage") for c in children}

    before = marker_snapshot(run_storage)
    assert main(argv) == 0
    assert f"submitted {base}-a2: attempt 2 of run 'demo' (earlier attempts: {base})" in capsys.readouterr().out
    status = _wait(address, f"{base}-a2")
    logs = jobs.job_logs(address, f"{base}-a2")
    assert status == "SUCCEEDED", logs[-3000:]
    assert f"ran: nothing; skipped as already done: {', '.join(STAGES)}" in logs
    assert marker_snapshot(run_storage) == before
    assert run_storage.read_json(PIPELINE_RECORD_KEY)["mlflow_run_id"] == parent_id

    assert main(["jobs", "list", "--address", address, "--run", "demo"]) == 0
    listing = capsys.readouterr().out
    assert f"{base}-a2  SUCCEEDED" in listing and f"{base}     SUCCEEDED" in listing
    assert main(["jobs", "stop", f"{base}-a2", "--address", address]) == 0
    assert "already ended (status SUCCEEDED)" in capsys.readouterr().out


def test_submit_refuses_paths_the_cluster_cannot_see():
    cfg = load_config("demo")  # run.storage ./runs and run.dataset ./data/demo are relative
    with pytest.raises(jobs.JobsError, match=r"run.storage './runs' is a relative local path"):
        jobs.submit("http://127.0.0.1:9", cfg, "demo", [])
    cfg = load_config("demo", ["run.storage=/runs", "run.dataset=/data/demo", "encoder.path=mine/enc.pt"])
    with pytest.raises(jobs.JobsError, match=r"encoder.path 'mine/enc.pt' is a relative local path"):
        jobs.submit("http://127.0.0.1:9", cfg, "demo", [])
    cfg = load_config("demo", ["run.storage=s3://bucket/runs", "run.dataset=/data/demo", "encoder.path=/w/e.pt"])
    with pytest.raises(jobs.JobsError, match="pass --mlflow-uri"):
        jobs.submit("http://127.0.0.1:9", cfg, "demo", [])


@pytest.fixture
def no_token(tmp_path, monkeypatch) -> Path:
    """No Ray auth token anywhere Ray looks; returns the (absent) token file named by RAY_AUTH_TOKEN_PATH."""
    monkeypatch.delenv("RAY_AUTH_TOKEN", raising=False)
    monkeypatch.delenv("RAY_AUTH_MODE", raising=False)
    monkeypatch.setenv("RAY_AUTH_TOKEN_PATH", str(tmp_path / "absent"))
    return tmp_path / "absent"


def test_missing_ray_token_is_explained(no_token):
    with socket.socket() as listening:  # something at the address: the token is what is missing
        listening.bind(("127.0.0.1", 0))
        listening.listen()
        with pytest.raises(jobs.JobsError, match=r"cannot read .*absent.*ray get-auth-token"):
            jobs.client(f"http://127.0.0.1:{listening.getsockname()[1]}")
    no_token.write_text("tok\n")
    jobs.check_auth_token()  # a readable token passes


def test_jobs_list_without_a_cluster_names_the_address_not_the_token(no_token, monkeypatch, capsys):
    with socket.socket() as free:
        free.bind(("127.0.0.1", 0))
        port = free.getsockname()[1]  # closed again when the block ends: nothing listens there
    address = f"http://127.0.0.1:{port}"
    monkeypatch.setenv("RAY_ADDRESS", address)
    monkeypatch.delenv("RAY_API_SERVER_ADDRESS", raising=False)
    assert main(["jobs", "list"]) == 2
    err = capsys.readouterr().err
    # One line, the address first and how to name another; no retries and no token complaint.
    assert err.splitlines() == [f"error: cannot reach the Ray Jobs API at {address} (127.0.0.1:{port}: connection "
                                "refused). Is the cluster up? Name its dashboard with --address "
                                "http://HOST:8265 or export RAY_ADDRESS=http://HOST:8265."]


def test_entrypoint_is_the_run_command_joining_the_cluster():
    entrypoint = jobs.build_entrypoint("configs/demo.yaml", ["train.epochs=1"], "s3://b/runs", None, "python")
    argv = entrypoint.split()
    assert argv[:4] == ["python", "-m", "orchestration.cli", "run"]
    args = build_parser().parse_args(argv[3:])
    assert (args.config, args.overrides, args.storage, args.ray_address) == (
        "configs/demo.yaml", ["train.epochs=1"], "s3://b/runs", "auto")
    assert jobs.config_arg_for_cluster("demo") == "configs/demo.yaml"
    with pytest.raises(jobs.JobsError, match="not a packaged preset and not inside the source checkout"):
        outside = Path("/tmp") / "marepo-outside-config.yaml"
        outside.write_text("run: {name: x}\n")
        try:
            jobs.config_arg_for_cluster(str(outside))
        finally:
            outside.unlink()
