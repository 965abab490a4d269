"""MLflow tracking: stage runs under a parent, credential-free params, resumable metric curves."""

import collections
import hashlib
import subprocess

import pyarrow as pa
import pytest
from mlflow.entities import Metric
from mlflow.store.tracking.rest_store import RestStore
from mlflow.store.tracking.sqlalchemy_store import SqlAlchemyStore

from orchestration import tracking
from pipelines.store.storage import Storage


@pytest.fixture(scope="module")
def sqlite_uri(tmp_path_factory):
    """One SQLite store for the module: creating its schema is the slow part (seconds)."""
    return f"sqlite:///{tmp_path_factory.mktemp('mlflow') / 'mlflow.db'}"


def test_flatten_params_drops_credentials():
    cfg = {
        "run": {"name": "demo", "storage": "s3://AKIAXYZ:wJalrSECRET@bucket/runs", "seed": 3},
        "mlflow": {"tracking_uri": "http://alice:hunter2@127.0.0.1:5000/", "experiment": "e"},
        "cloud": {"aws_secret_access_key": "wJalrSECRET", "api_key": "k-123", "session_token": "tok",
                  "endpoint": "http://127.0.0.1:9000?access_key=AKIAXYZ&secret_key=wJalrSECRET&region=x"},
        "train": {"val_scenes": ["s1", "s2"]},
    }
    params = tracking.flatten_params(cfg)
    assert params["run.name"] == "demo" and params["run.seed"] == "3"
    assert params["run.storage"] == "s3://bucket/runs"
    assert params["mlflow.tracking_uri"] == "http://127.0.0.1:5000/"
    assert params["cloud.endpoint"] == "http://127.0.0.1:9000?region=x"
    assert params["train.val_scenes"] == "s1,s2"
    assert not any(k.startswith("cloud.") and k != "cloud.endpoint" for k in params)
    text = repr(params)
    for secret in ("wJalrSECRET", "AKIAXYZ", "hunter2", "k-123", "tok"):
        assert secret not in text
    # Values without credentials pass through byte for byte (SQLite's four-slash absolute form included).
    for plain in ("sqlite:////abs/mlflow.db", "sqlite:///rel.db", "file:///tmp/x", "s3://b/p?region=x"):
        assert tracking.redact_value(plain) == plain


def test_stage_run_is_a_child_with_config_params_and_artifact(sqlite_uri, tmp_path):
    parent = tracking.start_stage_run(sqlite_uri, "exp", None, "pipeline", {"run": {"name": "r"}})
    cfg = {"train": {"num_workers": 2}, "run": {"storage": "s3://key:secret@b/p"}}
    run_id = tracking.start_stage_run(sqlite_uri, "exp", parent, "train", cfg)
    run = tracking.client(sqlite_uri).get_run(run_id)
    assert run.data.tags["mlflow.parentRunId"] == parent
    assert run.data.tags[tracking.STAGE_TAG] == "train"
    assert run.data.params == {"train.num_workers": "2", "run.storage": "s3://b/p"}
    text = open(tracking.client(sqlite_uri).download_artifacts(run_id, "config.yaml", str(tmp_path))).read()
    assert "num_workers" in text and "secret" not in text
    # The source tags MLflow's start_run would set, which create_run does not.
    commit = subprocess.run(["git", "-C", str(tracking.REPO_ROOT), "rev-parse", "HEAD"], capture_output=True,
                            text=True, check=True).stdout.strip()
    assert run.data.tags["mlflow.source.git.commit"] == commit
    assert run.data.tags["mlflow.source.git.dirty"] in ("true", "false")
    assert run.data.tags["mlflow.source.type"] == "LOCAL" and run.data.tags["mlflow.user"]


def test_async_metric_logger_stores_everything_once_flushed(sqlite_uri):
    run_id = tracking.start_stage_run(sqlite_uri, "exp", None, "train", {})
    logger = tracking.MetricLogger(sqlite_uri, run_id, synchronous=False)
    for step in range(1, 41):
        assert logger.log({"loss": 1.0 / step}, step) == 1
    logger.flush()
    history = tracking.client(sqlite_uri).get_metric_history(run_id, "loss")
    assert sorted(m.step for m in history) == list(range(1, 41))
    # A logger made after a restart sees the flushed steps and continues after them.
    again = tracking.MetricLogger(sqlite_uri, run_id, synchronous=False)
    assert again.next_step("loss") == 41 and again.log({"loss": 0.0}, 40) == 0


@pytest.mark.slow
def test_metric_logger_continues_curves_after_a_restart(mlflow_server):
    uri = mlflow_server.tracking_uri
    run_id = tracking.start_stage_run(uri, "exp-metrics", None, "train", {})
    first = tracking.MetricLogger(uri, run_id)
    for step in range(1, 6):
        assert first.log({"loss": 10.0 - step, "lr": 0.1}, step) == 2
    # A restart from a checkpoint at step 3 replays steps 4 and 5 with (slightly) different values.
    second = tracking.MetricLogger(uri, run_id)
    logged = [second.log({"loss": 20.0 - step, "lr": 0.1}, step) for step in range(4, 9)]
    assert logged == [0, 0, 2, 2, 2]
    history = tracking.client(uri).get_metric_history(run_id, "loss")
    assert sorted(m.step for m in history) == list(range(1, 9))
    assert {m.step: m.value for m in history}[5] == 5.0  # the first attempt's point is kept
    assert second.log({"loss": float("nan")}, 9) == 0


class _CountingClient:
    """An MlflowClient whose calls are counted by method name."""

    def __init__(self, inner):
        self.inner, self.calls = inner, collections.Counter()

    def __getattr__(self, name):
        self.calls[name] += 1
        return getattr(self.inner, name)


def _long_run(uri: str, steps: int, keys=("loss", "lr", "val_median_t_m")) -> str:
    run_id = tracking.start_stage_run(uri, "exp-long-run", None, "train", {})
    mlc = tracking.client(uri)
    points = [Metric(key, 1.0 / step, 0, step) for step in range(1, steps + 1) for key in keys]
    for i in range(0, len(points), 1000):  # MLflow's cap per batch
        mlc.log_batch(run_id, metrics=points[i:i + 1000])
    return run_id


def test_a_restarted_logger_reads_one_run_record_not_the_histories(sqlite_uri, monkeypatch):
    run_id = _long_run(sqlite_uri, steps=500)
    monkeypatch.setattr(SqlAlchemyStore, "get_metric_history", _no_history)
    logger = tracking.MetricLogger(sqlite_uri, run_id)
    logger._client = counting = _CountingClient(logger._client)
    assert [logger.last_step(k) for k in ("loss", "lr", "val_median_t_m", "never_logged")] == [500, 500, 500, -1]
    assert logger.log({"loss": 0.5, "lr": 0.1}, 500) == 0 and logger.log({"loss": 0.5}, 501) == 1
    assert counting.calls["get_run"] == 1 and counting.calls["get_metric_history"] == 0, counting.calls


def _no_history(*args, **kwargs):
    raise AssertionError("a metric's whole history was read")


def _sampled_curves_of_a_long_run(uri: str) -> None:
    run_id = _long_run(uri, steps=2000, keys=("loss",))
    curves = tracking.metric_curves(uri, run_id, ["loss"], max_points=100)
    steps = [step for step, _ in curves["loss"]]
    assert len(steps) <= 100 and steps[0] == 1 and steps[-1] == 2000 and steps == sorted(steps)
    assert dict(curves["loss"])[2000] == 1.0 / 2000


def test_report_curves_are_sampled_by_the_store(sqlite_uri, monkeypatch):
    monkeypatch.setattr(SqlAlchemyStore, "get_metric_history", _no_history)
    _sampled_curves_of_a_long_run(sqlite_uri)


@pytest.mark.slow
def test_report_curves_are_sampled_by_the_tracking_server(mlflow_server, monkeypatch):
    monkeypatch.setattr(RestStore, "get_metric_history", _no_history)
    _sampled_curves_of_a_long_run(mlflow_server.tracking_uri)


def test_resume_or_start_reopens_the_recorded_run(sqlite_uri, tmp_path):
    storage = Storage.from_uri(tmp_path / "run")
    cfg = {"train": {"epochs": 3, "cpus_per_worker": 1}, "map": {"num_cpus": 1}, "ray": {"address": ""}}
    run_id, resumed = tracking.resume_or_start(storage, "train/x/mlflow_run.json", sqlite_uri, "exp", None, "train", cfg)
    assert not resumed
    tracking.finish_run(sqlite_uri, run_id, "FAILED")
    again, resumed = tracking.resume_or_start(storage, "train/x/mlflow_run.json", sqlite_uri, "exp", None, "train", cfg)
    assert (again, resumed) == (run_id, True)
    assert tracking.client(sqlite_uri).get_run(run_id).info.status == "RUNNING"
    # Where the work runs may change between invocations (first local, then on a cluster).
    moved = {"train": {"epochs": 3, "cpus_per_worker": 4}, "map": {"num_cpus": 2}, "ray": {"address": "10.0.0.5:6379"}}
    assert tracking.resume_or_start(storage, "train/x/mlflow_run.json", sqlite_uri, "exp", None, "train",
                                    moved) == (run_id, True)
    with pytest.raises(ValueError, match=r"different config \(train.epochs: '3' -> '4'\)"):
        tracking.resume_or_start(storage, "train/x/mlflow_run.json", sqlite_uri, "exp", None, "train",
                                 {"train": {"epochs": 4}})
    storage.write_json("train/y/mlflow_run.json", {"mlflow_run_id": "0" * 32})
    with pytest.raises(ValueError, match=r"y/mlflow_run.json: records MLflow run 0+, which the tracking server"):
        tracking.resume_or_start(storage, "train/y/mlflow_run.json", sqlite_uri, "exp", None, "train", cfg)


def _listed_scenes_config(n: int) -> dict:
    """A config the size of a paper run's that lists its scenes (no world behind it)."""
    return {"run": {"name": "paper", "train_scenes": [f"s{i:05d}" for i in range(n)],
                    "eval_scenes": ["e00000", "e00001"]}, "train": {"epochs": 150}}


def _rerun_resumes_a_config_of_2000_listed_scenes(uri: str, tmp_path) -> None:
    storage = Storage.from_uri(tmp_path / "run")
    cfg = _listed_scenes_config(2000)
    listed = ",".join(cfg["run"]["train_scenes"])
    assert len(listed) > 6000  # past what MLflow keeps of a param value
    run_id, resumed = tracking.resume_or_start(storage, "_pipeline/mlflow_run.json", uri, "exp-long", None,
                                               "pipeline", cfg)
    assert not resumed
    tracking.finish_run(uri, run_id, "FAILED")
    assert tracking.resume_or_start(storage, "_pipeline/mlflow_run.json", uri, "exp-long", None, "pipeline",
                                    cfg) == (run_id, True)
    mlc = tracking.client(uri)
    params = mlc.get_run(run_id).data.params
    assert params["run.train_scenes"] == "sha256:" + hashlib.sha256(listed.encode()).hexdigest()
    assert params["run.eval_scenes"] == "e00000,e00001"  # short values stay readable
    path = mlc.download_artifacts(run_id, tracking.long_param_artifact("run.train_scenes"), str(tmp_path))
    assert open(path).read() == listed
    # One scene more or less is a different config, found although the value is a digest.
    fewer = _listed_scenes_config(1999)
    with pytest.raises(ValueError, match=r"different config \(run.train_scenes: 'sha256:"):
        tracking.resume_or_start(storage, "_pipeline/mlflow_run.json", uri, "exp-long", None, "pipeline", fewer)


def test_rerun_resumes_with_2000_listed_scenes(sqlite_uri, tmp_path):
    _rerun_resumes_a_config_of_2000_listed_scenes(sqlite_uri, tmp_path)


@pytest.mark.slow
def test_rerun_resumes_with_2000_listed_scenes_on_a_tracking_server(mlflow_server, tmp_path):
    _rerun_resumes_a_config_of_2000_listed_scenes(mlflow_server.tracking_uri, tmp_path)


def test_manifest_is_logged_as_the_run_input_with_its_digest(sqlite_uri):
    run_id = tracking.start_stage_run(sqlite_uri, "exp", None, "train", {})
    table = pa.table({"key": ["shards/a/orig/part-00000.parquet"], "rows": [17], "sha256": ["ab" * 32]})
    digest = tracking.log_manifest_input(sqlite_uri, run_id, table, "s3://k:s@b/run/generate/manifest.parquet",
                                         name="generate-manifest")
    inputs = tracking.client(sqlite_uri).get_run(run_id).inputs.dataset_inputs
    assert len(inputs) == 1 and inputs[0].dataset.digest == digest and inputs[0].dataset.name == "generate-manifest"
    assert "k:s@" not in inputs[0].dataset.source
    changed = table.set_column(1, "rows", pa.array([18]))
    assert tracking.log_manifest_input(sqlite_uri, run_id, changed, "s3://b/m", name="m2") != digest
