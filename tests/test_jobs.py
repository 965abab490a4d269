"""`marepo submit` on a real `ray start --head` cluster: the README's submit line from a checkout runs the
demo pipeline as a Ray Job on a tiny world, then a resubmission resumes the run (a new attempt that
redoes nothing); a job that fails is listed with its first problem."""

from __future__ import annotations

import json
import os
import re
import shutil
import socket
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient

from orchestration import jobs
from orchestration.cli import build_parser, main
from orchestration.tracking import PIPELINE_RECORD_KEY
from pipelines.store.run_config import STAGES
from pipeline_helpers import TINY, assert_pipeline_outputs, marker_snapshot, set_args
from pipelines.config import load_config
from pipelines.store.storage import Storage

JOB_DEADLINE_S = 540  # a tiny pipeline takes ~3 min on idle 2 cores; much longer under load


def _wait(address: str, submission_id: str, deadline_s: float = JOB_DEADLINE_S) -> str:
    deadline = time.monotonic() + deadline_s
    while (status := jobs.job_status(address, submission_id)) not in ("SUCCEEDED", "FAILED", "STOPPED"):
        assert time.monotonic() < deadline, f"{submission_id} still {status} after {deadline_s} s"
        time.sleep(0.5)
    return status


def _checkout_copy(folder: Path) -> Path:
    """The repository's files as a clone has them (its tracked files as they are now, and a .git folder)."""
    files = subprocess.run(["git", "ls-files", "-z"], cwd=jobs.REPO_ROOT, capture_output=True, check=True).stdout
    for name in filter(None, files.decode().split("\0")):
        if (jobs.REPO_ROOT / name).is_file():
            (folder / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(jobs.REPO_ROOT / name, folder / name)
    (folder / ".git").mkdir()
    return folder


def _marepo(argv: list[str], cwd: Path, timeout_s: float = 600) -> subprocess.CompletedProcess:
    """``marepo ARGV`` as a user runs it in ``cwd``: that checkout's code, this test session's token."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "RAY_ADDRESS", "MAREPO_VERBOSE")}
    return subprocess.run([sys.executable, "-m", "orchestration.cli", *argv], cwd=cwd, env=env, text=True,
                          capture_output=True, timeout=timeout_s)


def _while_running(address: str, submission_id: str, checkout: Path, submit: list[str], sizes: list[str]) -> None:
    """While attempt 1 runs: a resubmission reports it instead of starting a second driver, and `marepo
    status` reads storage only (once the job has written the run's config: before that there is no run to
    show, which status says with exit code 2)."""
    again = _marepo(submit, checkout)
    assert again.returncode == 0 and f"{submission_id}: attempt 1 of run 'demo' is already" in again.stdout, \
        again.stdout + again.stderr
    deadline = time.monotonic() + JOB_DEADLINE_S
    while not (checkout / "runs" / "demo" / "config.yaml").exists():
        assert time.monotonic() < deadline and jobs.job_status(address, submission_id) not in ("FAILED", "STOPPED")
        time.sleep(0.5)
    status = _marepo(["status", "configs/demo.yaml", *sizes, "--json"], checkout)
    assert status.returncode == 0, status.stderr
    assert [st["stage"] for st in json.loads(status.stdout)["stages"]] == list(STAGES)


def _finished_parent_with_a_train_child(storage: Path, run_storage: Storage) -> str:
    """The job's MLflow parent run (the default store: SQLite at the storage root) is finished and has the
    train stage's run among its children; returns its id."""
    parent_id = run_storage.read_json(PIPELINE_RECORD_KEY)["mlflow_run_id"]
    mlc = MlflowClient(f"sqlite:///{storage / 'mlflow.db'}")
    assert mlc.get_run(parent_id).info.status == "FINISHED"
    children = mlc.search_runs([mlc.get_run(parent_id).info.experiment_id],
                               f"tags.mlflow.parentRunId = '{parent_id}'")
    assert "train" in {c.data.tags.get("marepo.stage") for c in children}
    return parent_id


@pytest.mark.slow
@pytest.mark.timeout(2400)
def test_the_readme_submit_line_runs_the_demo_and_resubmitting_resumes_it(ray_head, tmp_path):
    """`marepo synth configs/demo.yaml`, then `marepo submit configs/demo.yaml --address ...` from a copy
    of the checkout: ./data/demo, ./runs, weights/ace_encoder_indoor.pt and weights/marepo_synth.pt are
    all relative, as a new user has them. Only the sizes are made tiny (--set): the preset's own world
    and training take 5-15 min on 2 idle cores. While it runs, a resubmission reports the running attempt
    and `marepo status` answers; once done, a resubmission is a new attempt that redoes nothing."""
    checkout = _checkout_copy(tmp_path / "marepo-scale")
    sizes = set_args([item for item in TINY if not item.startswith("regressor.init")])  # keep the demo's start
    synth = _marepo(["synth", "configs/demo.yaml", *sizes], checkout)
    assert synth.returncode == 0, synth.stderr
    address = ray_head.dashboard_url
    assert jobs.shares_filesystem(address)  # its nodes are at 127.0.0.1
    submit = ["submit", "configs/demo.yaml", "--address", address, *sizes]
    submitted = _marepo(submit, checkout)
    console = submitted.stdout + submitted.stderr
    assert submitted.returncode == 0, console
    # marepo's own lines only: none of the Jobs SDK's packaging notices ("Directory '.git' is now
    # ignored by default ...", "Uploading package ...").
    assert "preflight: OK" in console and "uploaded with the job: weights/ace_encoder_indoor.pt, " \
        "weights/marepo_synth.pt" in console
    assert not [line for line in console.splitlines() if " -- " in line or "_ray_pkg_" in line], console
    submission_id = re.search(r"^submitted (\S+): attempt 1 of run 'demo'$", submitted.stdout, re.M).group(1)
    assert f"--set run.dataset={checkout / 'data' / 'demo'} --storage {checkout / 'runs'}" in submitted.stdout
    _while_running(address, submission_id, checkout, submit, sizes)
    status = _wait(address, submission_id, 2 * JOB_DEADLINE_S)  # 9 min measured here under a load of 25
    logs = jobs.job_logs(address, submission_id)
    assert status == "SUCCEEDED", logs[-3000:]
    assert f"ran: {', '.join(STAGES)}; skipped as already done: nothing" in logs
    assert "starting from weights/marepo_synth.pt" in logs
    assert f"Ray dashboard: {address}\n" in logs  # the cluster's, not "off for this local run"
    run_storage = Storage.from_uri(checkout / "runs").child("demo")
    assert_pipeline_outputs(run_storage, logs)
    parent_id = _finished_parent_with_a_train_child(checkout / "runs", run_storage)

    # Resubmitted once done: attempt 2 redoes nothing, in the same MLflow parent run; --verbose shows what
    # the default hides (the packaging check above, with the opposite outcome).
    before = marker_snapshot(run_storage)
    verbose = _marepo([*submit, "--verbose"], checkout)
    assert verbose.returncode == 0 and "dashboard_sdk.py" in verbose.stdout + verbose.stderr
    assert f"submitted {submission_id}-a2: attempt 2 of run 'demo' (earlier attempts: {submission_id})" \
        in verbose.stdout
    assert _wait(address, f"{submission_id}-a2") == "SUCCEEDED"
    assert f"ran: nothing; skipped as already done: {', '.join(STAGES)}" in jobs.job_logs(address, f"{submission_id}-a2")
    assert marker_snapshot(run_storage) == before
    assert run_storage.read_json(PIPELINE_RECORD_KEY)["mlflow_run_id"] == parent_id
    listing = _marepo(["jobs", "list", "--address", address, "--run", "demo"], checkout).stdout
    assert f"{submission_id}-a2  SUCCEEDED" in listing and f"{submission_id}     SUCCEEDED" in listing
    stopped = _marepo(["jobs", "stop", f"{submission_id}-a2", "--address", address], checkout)
    assert stopped.returncode == 0 and "already ended (status SUCCEEDED)" in stopped.stdout

    # A job that fails on the cluster: `marepo jobs list` shows its whole first problem.
    overrides = [*TINY, f"regressor.init={tmp_path / ('a-long-folder-name-' * 4)}/gone.pt",
                 f"run.dataset={checkout / 'data' / 'demo'}", f"run.storage={tmp_path / 'other'}"]
    cfg = load_config("demo", overrides)
    failing = jobs.submit(address, cfg, "demo", overrides, jobs.job_inputs(cfg, shared=True), python=sys.executable)
    assert _wait(address, failing.submission_id) == "FAILED"
    listing = _marepo(["jobs", "list", "--address", address], checkout).stdout
    row = next(line for line in listing.splitlines() if line.startswith(failing.submission_id))
    assert row.endswith(f"error: preflight found 1 problem(s), nothing was started: regressor.init: "
                        f"{cfg.regressor.init}: no such file"), row


def test_a_cluster_on_this_machine_gets_absolute_paths_and_the_named_weights(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the preset's ./runs and ./data/demo, as `marepo run` reads them here
    cfg = load_config("demo")
    inputs = jobs.job_inputs(cfg, shared=True)
    assert (inputs.storage, cfg.run.storage, cfg.run.dataset) == (
        str(tmp_path / "runs"), str(tmp_path / "runs"), str(tmp_path / "data" / "demo"))
    assert inputs.overrides == [f"run.dataset={tmp_path / 'data' / 'demo'}"]
    # The default encoder and the demo's start travel with the job: no other weights file.
    assert inputs.uploaded == ["weights/ace_encoder_indoor.pt", "weights/marepo_synth.pt"]
    assert (cfg.encoder.path, cfg.regressor.init) == ("weights/ace_encoder_indoor.pt", "weights/marepo_synth.pt")
    # A weights file outside weights/ resolves against the checkout (marepo.weights_path), made absolute.
    cfg = load_config("demo", ["encoder.path=mine/enc.pt", "regressor.init=''", "run.dataset=s3://b/demo",
                               "run.eval_datasets=[{name: extra, path: more/ds, scenes: [a]}]"])
    inputs = jobs.job_inputs(cfg, shared=True)
    assert inputs.uploaded == [] and cfg.encoder.path == str(jobs.REPO_ROOT / "mine" / "enc.pt")
    assert cfg.run.eval_datasets[0].path == str(tmp_path / "more" / "ds")
    assert inputs.overrides == [
        'run.eval_datasets=[{"name": "extra", "path": "%s", "layout": "dsac", "scenes": ["a"]}]'
        % (tmp_path / "more" / "ds"),
        f"encoder.path={jobs.REPO_ROOT / 'mine' / 'enc.pt'}"]
    assert load_config("demo", inputs.overrides).run.eval_datasets == cfg.run.eval_datasets  # the job reads them back


def test_a_remote_cluster_is_refused_relative_paths_with_the_flag_to_use():
    cfg = load_config("demo")  # run.storage ./runs and run.dataset ./data/demo are relative
    with pytest.raises(jobs.JobsError, match=r"run.storage './runs' is a relative local path.*--storage s3://"):
        jobs.job_inputs(cfg, shared=False)
    cfg = load_config("demo", ["run.storage=/runs"])
    with pytest.raises(jobs.JobsError, match=r"run.dataset './data/demo' .*--set run.dataset=s3://"):
        jobs.job_inputs(cfg, shared=False)
    cfg = load_config("demo", ["run.storage=/runs", "run.dataset=/data/demo", "encoder.path=mine/enc.pt"])
    with pytest.raises(jobs.JobsError, match=r"encoder.path 'mine/enc.pt' is a relative local path.*--set encoder."):
        jobs.job_inputs(cfg, shared=False)
    cfg = load_config("demo", ["run.storage=/runs", "run.dataset=/data/demo"])
    assert jobs.job_inputs(cfg, shared=False).uploaded == ["weights/ace_encoder_indoor.pt", "weights/marepo_synth.pt"]
    cfg = load_config("demo", ["run.storage=s3://bucket/runs", "run.dataset=/data/demo", "encoder.path=/w/e.pt"])
    with pytest.raises(jobs.JobsError, match="pass --mlflow-uri"):
        jobs.check_tracking(cfg)


def test_the_working_dir_package_holds_the_named_weights_only(tmp_path):
    """What Ray zips for the job (its own packaging code, the runtime env's excludes)."""
    from ray._private.runtime_env.packaging import create_package
    runtime_env = jobs.job_runtime_env([], ["weights/marepo_synth.pt"])
    zipped = tmp_path / "pkg.zip"
    create_package(runtime_env["working_dir"], zipped, include_gitignore=True, excludes=runtime_env["excludes"])
    names = {name for name in zipfile.ZipFile(zipped).namelist() if not name.endswith("/")}
    assert {"weights/marepo_synth.pt", "orchestration/jobs.py", "pipelines/presets/demo.yaml"} <= names
    assert not {n for n in names if n.startswith(("weights/ace_encoder", "data/", "runs/", ".venv/"))}


def test_uploaded_weights_are_checked_before_submitting(tmp_path):
    broken = jobs.REPO_ROOT / "weights" / f"broken-{tmp_path.name}.pt"
    broken.write_bytes(b"not a checkpoint")
    try:
        cfg = load_config("demo", ["run.storage=/runs", "run.dataset=/data/demo",
                                   f"regressor.init=weights/{broken.name}"])
        inputs = jobs.job_inputs(cfg, shared=False)
        assert f"weights/{broken.name}" in inputs.uploaded
        problems = jobs.uploaded_weights_problems(cfg, inputs)
    finally:
        broken.unlink()
    assert len(problems) == 1 and problems[0].startswith(f"regressor.init: {broken}")


def test_only_nodes_at_this_machines_addresses_share_its_filesystem():
    assert jobs.is_this_machine("127.0.0.1", set()) and jobs.is_this_machine("127.0.0.2", set())
    assert jobs.is_this_machine("::1", set())
    assert not jobs.is_this_machine("10.0.0.5", set()) and jobs.is_this_machine("10.0.0.5", {"10.0.0.5"})
    assert not jobs.is_this_machine("not-an-ip", {"10.0.0.5"})


def test_jobs_list_shows_the_whole_first_problem():
    pkg = "/tmp/ray/session_x/runtime_resources/working_dir_files/_ray_pkg_1"
    tail = "\n".join([
        "Job entrypoint command failed with exit code 2, last available logs (truncated to 20,000 chars):",
        "20:31:04 INFO orchestration.runtime: connecting to Ray at auto",
        "error: preflight found 2 problem(s), nothing was started:",
        f"  encoder.path: {pkg}/weights/a.pt: no such file", f"  regressor.init: {pkg}/weights/b.pt: no such file"])
    assert jobs.first_problem(tail) == (
        f"error: preflight found 2 problem(s), nothing was started: encoder.path: {pkg}/weights/a.pt: no such file")
    assert jobs.first_problem("Job finished successfully.") == "Job finished successfully."
    assert jobs.first_problem("") == ""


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
