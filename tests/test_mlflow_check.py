"""The MLflow check of `marepo preflight` against real `mlflow server` processes: it makes the run's own
calls (the Host-checked experiment lookup, a probe artifact written and deleted where the store is
remote), so a server that refuses the run's Host or cannot store its artifacts fails preflight, a good
one passes, one still starting is waited for within ``mlflow.wait_s``, and no message carries the URI's
credentials."""

from __future__ import annotations

import time
import uuid

import pytest
from mlflow.tracking import MlflowClient

from conftest import SESSION_DIR
from orchestration.mlflow_check import check_mlflow
from orchestration.services import MlflowServer, free_ports, http_status
from pipelines.config import load_config


def _cfg(uri: str, *more: str):
    return load_config("demo", [f"mlflow.tracking_uri={uri}", f"mlflow.experiment=pf-{uuid.uuid4().hex[:8]}", *more])


def _server(tmp_path, artifacts: str, *extra: str, env: dict | None = None) -> MlflowServer:
    return MlflowServer(f"sqlite:///{tmp_path / 'mlflow.db'}", artifacts, extra_args=extra, env=env)


def _with_credentials(uri: str) -> str:
    return uri.replace("http://", "http://marepo:pa55word@")


@pytest.mark.slow  # starts an MLflow server (~10 s): out of the fast tier
def test_a_good_server_passes_and_the_probe_is_deleted(mlflow_server):
    cfg = _cfg(_with_credentials(mlflow_server.tracking_uri))
    problems, line = check_mlflow(cfg)
    assert problems == [], problems
    assert f"experiment {cfg.mlflow.experiment!r} (created by the run)" in line
    assert "artifacts mlflow-artifacts:" in line and line.endswith(": writable") and "pa55word" not in line
    mlc = MlflowClient(mlflow_server.tracking_uri)
    assert mlc.get_experiment_by_name(cfg.mlflow.experiment) is None  # preflight creates nothing
    probes = SESSION_DIR / "mlflow" / "artifacts" / "_preflight"
    assert probes.is_dir() and not any(probes.iterdir())  # written there, then deleted
    # An existing experiment: the probe goes under its own artifact location.
    experiment_id = mlc.create_experiment(cfg.mlflow.experiment)
    problems, line = check_mlflow(cfg)
    assert problems == [] and f"experiment {cfg.mlflow.experiment!r}; artifacts" in line
    assert not any((SESSION_DIR / "mlflow" / "artifacts" / experiment_id / "_preflight").iterdir())


@pytest.mark.slow  # starts an MLflow server (~10 s): out of the fast tier
def test_a_host_the_server_does_not_allow_fails_at_once(tmp_path):
    """Reached as 127.0.0.1:PORT while it allows only the in-cluster name: /health still says 200 (the
    old check passed), every API call is refused."""
    with _server(tmp_path, str(tmp_path / "artifacts"), "--allowed-hosts=marepo-mlflow:5000") as server:
        assert http_status(server.tracking_uri + "/health") == 200
        start = time.monotonic()
        problems, _ = check_mlflow(_cfg(_with_credentials(server.tracking_uri)))
        elapsed = time.monotonic() - start
    assert len(problems) == 1 and "HTTP 403" in problems[0] and "--allowed-hosts" in problems[0], problems
    assert problems[0].startswith(f"mlflow.tracking_uri: {server.tracking_uri}: experiment lookup")
    assert "pa55word" not in problems[0]
    assert elapsed < 30  # an answer is final: no waiting out mlflow.wait_s (60 s)


@pytest.mark.slow
def test_a_proxied_artifact_store_the_server_cannot_write_fails(tmp_path, s3_uri, s3_server):
    """The server proxies artifacts to a bucket its credentials may not write (its role, here a wrong
    secret key): the lookup works, the upload of the run's first artifact would not."""
    wrong = {"AWS_SECRET_ACCESS_KEY": "not-" + s3_server.secret_key}
    with _server(tmp_path, f"{s3_uri}/mlflow", env=wrong) as server:
        cfg = _cfg(_with_credentials(server.tracking_uri))
        problems, _ = check_mlflow(cfg)
    assert len(problems) == 1 and "PUT of a probe artifact under mlflow-artifacts:/_preflight" in problems[0], problems
    assert "HTTP 500" in problems[0]
    assert "pa55word" not in problems[0] and s3_server.secret_key not in problems[0]


@pytest.mark.slow
def test_a_direct_artifact_store_is_probed_with_the_client_credentials(tmp_path, s3_uri, s3_server):
    """A server whose experiments keep their artifacts on S3 (clients write there themselves): a
    writable prefix passes and keeps no probe; an experiment on an S3 endpoint this process cannot reach
    fails."""
    root = f"{s3_uri}/mlflow"
    with _server(tmp_path, str(tmp_path / "artifacts"), f"--default-artifact-root={root}") as server:
        good = _cfg(server.tracking_uri)
        problems, line = check_mlflow(good)
        assert problems == [] and f"artifacts {root}: writable" in line, (problems, line)
        bad = _cfg(server.tracking_uri)
        MlflowClient(server.tracking_uri).create_experiment(bad.mlflow.experiment, artifact_location=f"{s3_uri}/x")
        with pytest.MonkeyPatch.context() as mp:
            mp.setenv("MLFLOW_S3_ENDPOINT_URL", f"http://127.0.0.1:{free_ports(1)[0]}")
            problems, _ = check_mlflow(bad)
    prefix = s3_uri.split("/", 3)[3]
    left = s3_server.client().list_objects_v2(Bucket=s3_server.bucket, Prefix=f"{prefix}/mlflow/")
    assert left.get("KeyCount", 0) == 0
    assert len(problems) == 1 and f"writing a probe artifact under {s3_uri}/x/_preflight" in problems[0], problems
    assert s3_server.secret_key not in problems[0]


@pytest.mark.slow
def test_a_server_still_starting_is_waited_for(tmp_path):
    """Preflight starts while the server process is still coming up (not answering yet): it waits and
    passes within ``mlflow.wait_s``."""
    server = _server(tmp_path, str(tmp_path / "artifacts")).launch()
    try:
        assert http_status(server.tracking_uri + "/health") is None  # not up yet
        problems, line = check_mlflow(_cfg(server.tracking_uri, "mlflow.wait_s=180"))
    finally:
        server.stop()
    assert problems == [], problems
    assert "(answered after " in line and line.endswith(" s)"), line


def test_a_server_that_never_answers_fails_after_the_window():
    port = free_ports(1)[0]
    start = time.monotonic()
    problems, _ = check_mlflow(_cfg(_with_credentials(f"http://127.0.0.1:{port}"), "mlflow.wait_s=3"))
    elapsed = time.monotonic() - start
    assert problems == [f"mlflow.tracking_uri: http://127.0.0.1:{port} does not answer (ConnectionError) "
                        f"after 3 s (mlflow.wait_s)"], problems
    assert 2 <= elapsed < 20
