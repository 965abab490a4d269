"""MLflow tracking for the pipeline's stages: one run per stage under the pipeline's parent run.

* Params are the resolved config flattened to dotted keys, with anything that looks like a credential
  removed (:func:`flatten_params`): secret-named keys are dropped and user-info / secret query
  parameters are stripped from URIs. S3 credentials never live in configs anyway (they come from the
  AWS environment variables); this is the second line of defence. A value longer than MLflow keeps
  (a list of 2,000 scenes) is logged as its sha256 with the full value as an artifact
  (:func:`log_params`), so that a rerun compares it whole.
* Metrics always carry explicit steps. :class:`MetricLogger` only logs a step greater than the last step
  already stored for that key, so a stage resumed from a checkpoint (which replays the steps after
  the checkpoint) continues its curves without forks or duplicated points. The last steps come from
  one read of the run (:func:`latest_metrics`), and report plots read sampled curves
  (:func:`metric_curves`): no metric's whole history is read, whatever the run's length.
* :func:`resume_or_start` keeps a stage's run id in a small record on storage, so rerunning the same
  command after the driver died reopens the same MLflow run instead of starting another one.
* A local SQLite store's experiments keep their artifacts at ``mlflow-artifacts:/...``, resolved to the
  ``mlartifacts`` folder beside the database in this process (:func:`_artifact_repository`) and by the
  UI server ``marepo ui`` starts (``--artifacts-destination``): a copied or moved storage root opens
  with its own artifacts. :func:`runs_page_url` is the UI page of an experiment's runs.
* Every run carries the ``mlflow.source.*`` tags MLflow sets for ``mlflow.start_run`` (user, entry
  point, git commit, branch, repository and whether the checkout had uncommitted changes):
  :func:`source_tags`.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import importlib.metadata
import json
import logging
import math
import os
import re
import subprocess
import tempfile
import time
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any
from urllib.parse import parse_qsl, urlencode, urlsplit, urlunsplit

import mlflow
import numpy
import torch
import yaml
from mlflow.entities import DatasetInput, InputTag, Metric, Param, RunStatus
from mlflow.store.artifact.artifact_repository_registry import _artifact_repository_registry
from mlflow.store.artifact.local_artifact_repo import LocalArtifactRepository
from mlflow.store.artifact.mlflow_artifacts_repo import MlflowArtifactsRepository
from mlflow.store.tracking.rest_store import RestStore
from mlflow.system_metrics.system_metrics_monitor import SystemMetricsMonitor
from mlflow.tracking import MlflowClient
from mlflow.tracking._tracking_service import utils as tracking_utils
from mlflow.tracking.context.registry import resolve_tags
from mlflow.utils.rest_utils import http_request_safe
from mlflow.utils.validation import MAX_PARAM_VAL_LENGTH
from mlflow.utils.mlflow_tags import (MLFLOW_DATASET_CONTEXT, MLFLOW_GIT_BRANCH, MLFLOW_GIT_COMMIT, MLFLOW_GIT_DIRTY,
                                      MLFLOW_GIT_REPO_URL, MLFLOW_PARENT_RUN_ID, MLFLOW_RUN_NAME)

from marepo.config import to_dict
from orchestration.runtime import PROXIED_ARTIFACTS, default_artifact_location, local_artifact_root, tracking_uri_for
from pipelines.store import placement
from pipelines.store.run_config import output_config

log = logging.getLogger(__name__)

STAGE_TAG = "marepo.stage"
TRACKING_URI_ENV = "MLFLOW_TRACKING_URI"
EXPERIMENT_KIND_TAG, TRAINING_KIND = "mlflow.experimentKind", "custom_model_development"
REPO_ROOT = Path(__file__).resolve().parents[1]
RUN_TAG = "marepo.run"
PIPELINE_RECORD_KEY = "_pipeline/mlflow_run.json"  # the pipeline's parent run, in the run folder
_BATCH = 100  # MLflow's per-request cap on params (and a sensible one for metrics)
LONG_PARAM_PREFIX = "sha256:"  # the value of a param too long for MLflow; the value is an artifact
LONG_PARAM_DIR = "params"
CURVE_POINTS = 1000  # points per curve a report plot reads (MLflow's server allows up to 2,500)
_SAMPLED_HISTORY_ENDPOINT = "/ajax-api/2.0/mlflow/metrics/get-history-bulk-interval"  # what MLflow's UI reads
_SECRET_KEY = re.compile(r"(secret|password|passwd|token|credential|api_?key|access_?key|session_?key|private)",
                         re.IGNORECASE)
_URI = re.compile(r"^[a-zA-Z][a-zA-Z0-9+.-]*://")


def _artifact_repository(artifact_uri: str, tracking_uri: str | None = None, registry_uri: str | None = None):
    """The repository of an ``mlflow-artifacts:`` URI: below a local SQLite store's artifact folder when
    the tracking URI is one (no server needed), else the tracking server's proxy (MLflow's own)."""
    tracking_uri = tracking_uri or mlflow.get_tracking_uri()
    root = local_artifact_root(tracking_uri)
    if root is None:
        return MlflowArtifactsRepository(artifact_uri, tracking_uri=tracking_uri, registry_uri=registry_uri)
    path = urlsplit(artifact_uri).path.lstrip("/")
    return LocalArtifactRepository(str(root / path), tracking_uri=tracking_uri, registry_uri=registry_uri)


# MLflow's registry maps a URI scheme to its repository; this one replaces MLflow's for the scheme.
_artifact_repository_registry.register(PROXIED_ARTIFACTS.removesuffix(":/"), _artifact_repository)

# The runs table of MLflow 3's UI: "machine_learning" is its "Model training" view (the default, kept
# in the browser, is the GenAI one: a "Send your first trace" home page, runs under "Evaluations"); a
# sort key other than the start time (here the run name) shows the stage runs as rows of their own,
# not folded under the pipeline's run.
TRAINING_VIEW_QUERY = "workflowType=machine_learning"  # also for a run's own pages
RUNS_PAGE_QUERY = TRAINING_VIEW_QUERY + "&" + urlencode({"orderByKey": "tags.`mlflow.runName`", "orderByAsc": "true"})


def runs_page_url(server_url: str, experiment_id: str) -> str:
    """The UI page of ``experiment_id``'s runs on the MLflow server at ``server_url``."""
    return f"{server_url.rstrip('/')}/#/experiments/{experiment_id}/runs?{RUNS_PAGE_QUERY}"


def redact_value(value: str) -> str:
    """A string with credentials removed: ``scheme://user:pass@host`` loses its user-info, and query
    parameters with secret-looking names (``?access_key=..&secret_key=..``) are dropped."""
    if not _URI.match(value):
        return value
    parts = urlsplit(value)
    pairs = parse_qsl(parts.query, keep_blank_values=True)
    kept = [(k, v) for k, v in pairs if not _SECRET_KEY.search(k)]
    if "@" not in parts.netloc and len(kept) == len(pairs):
        return value  # urlunsplit would not round-trip e.g. sqlite:////abs/path (it drops a slash)
    netloc = parts.netloc.rsplit("@", 1)[-1]
    return urlunsplit((parts.scheme, netloc, parts.path, urlencode(kept), parts.fragment))


def flatten_params(cfg: Any, prefix: str = "") -> dict[str, str]:
    """Dotted ``section.key -> str(value)`` of a (nested) dataclass config or dict, credentials removed."""
    data = to_dict(cfg)
    out: dict[str, str] = {}
    if not isinstance(data, Mapping):
        raise TypeError(f"flatten_params: expected a dataclass config or a mapping, got {type(cfg).__name__}")
    for key, value in data.items():
        name = f"{prefix}{key}"
        if _SECRET_KEY.search(str(key)):
            continue
        if isinstance(value, Mapping):
            out.update(flatten_params(value, prefix=f"{name}."))
        elif isinstance(value, (list, tuple)):
            out[name] = ",".join(redact_value(str(v)) for v in value)
        else:
            out[name] = redact_value(str(value))
    return out


def _git(*args: str) -> str:
    try:
        out = subprocess.run(["git", "-C", str(REPO_ROOT), *args], capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return ""
    return out.stdout.strip() if out.returncode == 0 else ""


@functools.lru_cache(maxsize=1)
def source_tags() -> dict[str, str]:
    """What MLflow's ``start_run`` would tag (``mlflow.user``, ``mlflow.source.name``/``type``) plus the
    git state of this project's checkout (``create_run`` sets none of these). The repository URL loses
    any user-info; a checkout without git (an installed wheel) gets no git tags."""
    tags = {k: v for k, v in resolve_tags().items() if k.startswith(("mlflow.source.", "mlflow.user"))}
    commit = _git("rev-parse", "HEAD")
    if commit:
        branch, url = _git("rev-parse", "--abbrev-ref", "HEAD"), redact_value(_git("remote", "get-url", "origin"))
        tags[MLFLOW_GIT_COMMIT] = commit
        tags[MLFLOW_GIT_DIRTY] = str(bool(_git("status", "--porcelain", "--untracked-files=no"))).lower()
        tags.update({key: value for key, value in ((MLFLOW_GIT_BRANCH, branch), (MLFLOW_GIT_REPO_URL, url)) if value})
    return tags


def client(tracking_uri: str) -> MlflowClient:
    """A client whose model registry is the tracking store's (not whatever the process-wide default is)."""
    return MlflowClient(tracking_uri=tracking_uri, registry_uri=tracking_uri)


def experiment_id(tracking_uri: str, name: str) -> str:
    """The experiment's id, created (artifacts beside a local SQLite store) if it does not exist. It is
    marked as a model-training experiment: MLflow 3's UI then opens on its runs, not on GenAI traces."""
    mlc = client(tracking_uri)
    exp = mlc.get_experiment_by_name(name)
    if exp is None:
        try:
            mlc.create_experiment(name, artifact_location=default_artifact_location(tracking_uri),
                                  tags={EXPERIMENT_KIND_TAG: TRAINING_KIND})
        except mlflow.exceptions.MlflowException:
            pass  # another process created it between our lookup and our create
        exp = mlc.get_experiment_by_name(name)
        if exp is None:
            raise mlflow.exceptions.MlflowException(f"experiment {name!r} could not be created")
    if EXPERIMENT_KIND_TAG not in exp.tags:
        mlc.set_experiment_tag(exp.experiment_id, EXPERIMENT_KIND_TAG, TRAINING_KIND)
    return exp.experiment_id


def long_param_artifact(key: str) -> str:
    """Where the full value of param ``key`` lies when it is too long for MLflow (:func:`log_params`)."""
    return f"{LONG_PARAM_DIR}/{key}.txt"


def _stored_value(value: str) -> str:
    """``value`` as MLflow can keep it whole: itself, or ``sha256:<hex>`` when MLflow would cut it
    (it truncates values past :data:`MAX_PARAM_VAL_LENGTH` characters, and a rerun would then see a
    different config)."""
    if len(value) <= MAX_PARAM_VAL_LENGTH:
        return value
    return LONG_PARAM_PREFIX + hashlib.sha256(value.encode()).hexdigest()


def log_params(mlc: MlflowClient, run_id: str, params: dict[str, str]) -> None:
    """Log params once; on a resumed run only the missing ones. A value that differs from what the run
    already holds means the config changed under a resumed run: refuse rather than fork its meaning.
    A value too long for MLflow is logged as its sha256, the value itself as the artifact
    :func:`long_param_artifact`."""
    full = params
    params = {k: _stored_value(v) for k, v in full.items()}
    existing = mlc.get_run(run_id).data.params
    changed = {k: (existing[k], v) for k, v in params.items() if k in existing and existing[k] != v}
    moved = {k: changed.pop(k) for k in list(changed) if placement.is_placement(k)}
    if moved:  # where the work runs may change between invocations; MLflow keeps the first values
        log.info("run %s continues with new placement settings %s", run_id, sorted(moved))
    if changed:
        lines = ", ".join(f"{k}: {old!r} -> {new!r}" for k, (old, new) in sorted(changed.items()))
        # A stage's run and outputs describe the settings it was started with (finetune and evaluate are
        # not kept per training name): new settings go to a new run folder.
        raise ValueError(f"MLflow run {run_id} was started with a different config ({lines}); "
                         f"use a new run name for the new settings (--set run.name=...)")
    todo = [Param(k, v) for k, v in sorted(params.items()) if k not in existing]
    for p in todo:
        if p.value != full[p.key]:  # the full value first: a param never points at a missing artifact
            mlc.log_text(run_id, full[p.key], long_param_artifact(p.key))
    for i in range(0, len(todo), _BATCH):
        mlc.log_batch(run_id, params=todo[i:i + _BATCH])


def start_stage_run(tracking_uri: str, experiment: str, parent_run_id: str | None, stage: str, cfg: Any,
                    run_name: str | None = None) -> str:
    """Create the MLflow run of one stage (a child of ``parent_run_id`` when given), log the resolved
    config as params and as ``config.yaml``, and return the run id."""
    mlc = client(tracking_uri)
    if parent_run_id:
        exp_id = mlc.get_run(parent_run_id).info.experiment_id
    else:
        exp_id = experiment_id(tracking_uri, experiment)
    tags = {**source_tags(), STAGE_TAG: stage, MLFLOW_RUN_NAME: run_name or stage}
    if parent_run_id:
        tags[MLFLOW_PARENT_RUN_ID] = parent_run_id
    run = mlc.create_run(exp_id, tags=tags, run_name=run_name or stage)
    run_id = run.info.run_id
    log_params(mlc, run_id, flatten_params(cfg))
    log_config(mlc, run_id, cfg)
    log.info("MLflow run %s for stage %s (parent %s)", run_id, stage, parent_run_id or "-")
    return run_id


def log_config(mlc: MlflowClient, run_id: str, cfg: Any) -> None:
    """The resolved config as ``config.yaml`` (its flattened, redacted form: the params, as YAML)."""
    text = yaml.safe_dump(_unflatten(flatten_params(cfg)), sort_keys=False)
    mlc.log_text(run_id, text, "config.yaml")


def _unflatten(flat: dict[str, str]) -> dict:
    out: dict = {}
    for key, value in flat.items():
        node = out
        *parents, leaf = key.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return out


def resume_or_start(storage, key: str, tracking_uri: str, experiment: str, parent_run_id: str | None,
                    stage: str, cfg: Any, run_name: str | None = None) -> tuple[str, bool]:
    """The stage's MLflow run: the one recorded at ``key`` on ``storage`` if it still exists (then it is
    set back to RUNNING), else a new one recorded there create-only. Returns ``(run_id, resumed)``.

    The record is written before any work starts, so a driver killed at any point leaves a run id that
    the rerun picks up (checkpoints carry the same id).
    """
    mlc = client(tracking_uri)
    if storage.exists(key):
        run_id = storage.read_json(key)["mlflow_run_id"]
        try:
            run = mlc.get_run(run_id)
        except mlflow.exceptions.MlflowException:
            run = None
        if run is not None:
            log_params(mlc, run_id, flatten_params(cfg))
            if run.info.status != RunStatus.to_string(RunStatus.RUNNING):
                mlc.update_run(run_id, status="RUNNING")
            log.info("resuming MLflow run %s of stage %s", run_id, stage)
            return run_id, True
        raise ValueError(f"{storage.uri_of(key)}: records MLflow run {run_id}, which the tracking server "
                         f"{redact_value(tracking_uri)} does not know; point --mlflow-uri at the server that "
                         f"tracked this run, or delete the record to start a new run")
    run_id = start_stage_run(tracking_uri, experiment, parent_run_id, stage, cfg, run_name)
    if not storage.create_only(key, _record(run_id, stage, parent_run_id, tracking_uri)):
        # A concurrent driver recorded its run first: use that one, and close ours as a dud.
        mlc.set_terminated(run_id, status="KILLED")
        return resume_or_start(storage, key, tracking_uri, experiment, parent_run_id, stage, cfg, run_name)
    return run_id, False


def _record(run_id: str, stage: str, parent_run_id: str | None, tracking_uri: str) -> bytes:
    return json.dumps({"mlflow_run_id": run_id, "stage": stage, "parent_run_id": parent_run_id,
                       "tracking_uri": redact_value(tracking_uri), "created": time.time()}).encode()


def finish_run(tracking_uri: str, run_id: str, status: str = "FINISHED") -> None:
    client(tracking_uri).set_terminated(run_id, status=status)


@contextlib.contextmanager
def stage_run(storage, key: str, tracking_uri: str, experiment: str, parent_run_id: str | None, stage: str,
              cfg: Any, run_name: str | None = None) -> Iterator[tuple[str, bool]]:
    """The stage's run from :func:`resume_or_start` for the duration of a ``with`` block, which gets
    ``(run_id, resumed)``: the run ends FINISHED when the block completes, FAILED when it raises."""
    run_id, resumed = resume_or_start(storage, key, tracking_uri, experiment, parent_run_id, stage, cfg, run_name)
    status = "FAILED"
    try:
        yield run_id, resumed
        status = "FINISHED"
    finally:
        finish_run(tracking_uri, run_id, status)


def shown_uri(uri: str) -> str:
    """A tracking URI fit for logs: a server's user-info removed (a local SQLite path has none)."""
    return redact_value(uri) if uri.startswith(("http://", "https://")) else uri


def open_pipeline_run(cfg, run_storage, fingerprint: str, force: bool) -> tuple[str, str]:
    """The pipeline's MLflow parent run for ``cfg``'s run folder: the one recorded at
    :data:`PIPELINE_RECORD_KEY` (reopened), else a new one; ``force`` (new output-determining settings)
    always starts a new one. Returns ``(tracking_uri, run_id)``."""
    tracking_uri = tracking_uri_for(cfg, run_storage)
    experiment_id(tracking_uri, cfg.mlflow.experiment)  # created beside a local store
    if force and run_storage.exists(PIPELINE_RECORD_KEY):
        # The parent run's params describe the old settings; forcing new ones starts a new parent run.
        run_storage.delete(PIPELINE_RECORD_KEY)
    run_id, resumed = resume_or_start(run_storage, PIPELINE_RECORD_KEY, tracking_uri, cfg.mlflow.experiment, None,
                                      "pipeline", output_config(cfg), run_name=f"pipeline:{cfg.run.name}")
    mlc = client(tracking_uri)
    mlc.set_tag(run_id, RUN_TAG, cfg.run.name)
    mlc.set_tag(run_id, "marepo.config_fingerprint", fingerprint)
    log.info("%s MLflow pipeline run %s (%s)", "resumed" if resumed else "started", run_id, shown_uri(tracking_uri))
    return tracking_uri, run_id


def latest_metrics(mlc: MlflowClient, run_id: str) -> list[Metric]:
    """The latest point (highest step) of each of the run's metrics, from one request whatever the
    run's length: the run's own record, not the metric histories."""
    return [Metric.from_proto(m) for m in mlc.get_run(run_id).data.to_proto().metrics]  # with their steps


def metric_curves(tracking_uri: str, run_id: str, keys: list[str],
                  max_points: int = CURVE_POINTS) -> dict[str, list[tuple[int, float]]]:
    """``key -> [(step, value)]`` of at most ``max_points`` points spread evenly over each curve, first and
    last included, sampled by the tracking store (in SQL, as MLflow's UI draws its charts): a plot of a
    million-step run reads a thousand points per curve, not the whole history."""
    store = client(tracking_uri)._tracking_client.store
    curves = {}
    for key in keys:
        if isinstance(store, RestStore):  # the client's store would fetch the whole history and sample it
            response = http_request_safe(store.get_host_creds(), _SAMPLED_HISTORY_ENDPOINT, "GET",
                                         params={"run_ids": run_id, "metric_key": key, "max_results": max_points})
            points = [(int(m.get("step", 0)), float(m["value"])) for m in response.json().get("metrics", [])]
        else:
            points = [(m.step, m.value) for m in store.get_metric_history_bulk_interval([run_id], key, max_points,
                                                                                        None, None)]
        curves[key] = sorted(points)
    return curves


def latest_steps(mlc: MlflowClient, run_id: str) -> dict[str, int]:
    """``metric key -> highest step stored`` (:func:`latest_metrics`)."""
    return {m.key: m.step for m in latest_metrics(mlc, run_id)}


class MetricLogger:
    """Logs metrics with explicit steps, skipping any ``(key, step)`` at or below the last step already
    stored for that key; safe to recreate after a restart, which is what resumed training does.

    With ``synchronous=False`` a call queues its batch and returns (MLflow's async logging): the
    training loop does not wait for the server. :meth:`flush` waits until everything queued is stored;
    call it before a checkpoint (so that a restart from it finds every step up to it) and at the end.
    """

    def __init__(self, tracking_uri: str, run_id: str, synchronous: bool = True):
        self.run_id = run_id
        self.synchronous = synchronous
        self._client = client(tracking_uri)
        self._last_step: dict[str, int] | None = None  # read on first use
        self._pending: list = []

    def last_step(self, key: str) -> int:
        """The last step stored for ``key`` (-1 for none); every key's from one read of the run."""
        if self._last_step is None:
            self._last_step = latest_steps(self._client, self.run_id)
        return self._last_step.get(key, -1)

    def log(self, metrics: Mapping[str, float], step: int) -> int:
        """Log the finite values of ``metrics`` at ``step``; returns how many were new."""
        now = int(time.time() * 1000)
        todo = [Metric(k, float(v), now, int(step)) for k, v in metrics.items()
                if v is not None and math.isfinite(float(v)) and step > self.last_step(k)]
        for i in range(0, len(todo), _BATCH):
            operation = self._client.log_batch(self.run_id, metrics=todo[i:i + _BATCH], synchronous=self.synchronous)
            if operation is not None and not self.synchronous:
                self._pending.append(operation)
        for m in todo:
            self._last_step[m.key] = m.step  # last_step() above has read the run
        return len(todo)

    def flush(self) -> None:
        """Wait until every queued batch is stored (raises if one failed)."""
        while self._pending:
            self._pending.pop(0).wait()

    def next_step(self, key: str) -> int:
        """The step after the last one stored for ``key``: a stage run resumed by another invocation logs
        its summary there, so each invocation that did work adds one point and none is overwritten."""
        return self.last_step(key) + 1


def system_metrics_monitor(tracking_uri: str, run_id: str, interval_s: float):
    """MLflow's system metrics (``system/cpu_utilization_percentage``, memory, disk, network and, with
    ``nvidia-ml-py``, every visible GPU) sampled every ``interval_s`` into ``run_id``, continuing the
    steps of an earlier attempt; started. Call ``.finish()`` at the end (it logs the last sample)."""
    monitor = SystemMetricsMonitor(run_id, sampling_interval=interval_s, resume_logging=True,
                                   tracking_uri=tracking_uri)
    monitor.start()
    return monitor


def log_artifact_bytes(tracking_uri: str, run_id: str, data: bytes, artifact_path: str) -> None:
    """Log ``data`` as the artifact ``artifact_path`` (``dir/name.ext``)."""
    path = Path(artifact_path)
    with tempfile.TemporaryDirectory() as tmp:
        local = Path(tmp) / path.name
        local.write_bytes(data)
        client(tracking_uri).log_artifact(run_id, str(local), str(path.parent) if str(path.parent) != "." else None)


def log_manifest_input(tracking_uri: str, run_id: str, manifest_table, source_uri: str, name: str,
                       context: str = "training") -> str:
    """Log a dataset manifest (a pyarrow table) as the run's input; returns the dataset digest MLflow
    computed from its content."""
    dataset = mlflow.data.from_pandas(manifest_table.to_pandas(), source=redact_value(source_uri), name=name)
    entry = DatasetInput(dataset._to_mlflow_entity(), tags=[InputTag(MLFLOW_DATASET_CONTEXT, context)])
    client(tracking_uri).log_inputs(run_id, datasets=[entry])
    return dataset.digest


def model_requirements() -> list[str]:
    """What loading the logged model needs: torch, numpy and this project (the model's code imports
    ``marepo``). Stated, not inferred: MLflow's inference takes ~10 s and keeps torch's ``+cpu`` label."""
    reqs = [f"torch=={torch.__version__.split('+')[0]}", f"numpy=={numpy.__version__}"]
    try:
        reqs.append(f"marepo-scale=={importlib.metadata.version('marepo-scale')}")
    except importlib.metadata.PackageNotFoundError:  # running from a source tree without installing
        pass
    return reqs


class _active:
    """``mlflow.pyfunc.log_model`` links the model to the active run: attach to an existing run for the
    duration and leave it RUNNING (the stage ends its run explicitly).

    MLflow's ``set_tracking_uri`` also exports ``MLFLOW_TRACKING_URI``; restoring the previous URI
    with it would turn MLflow's default (``./mlflow.db``) into an explicit setting that every later
    resolution in this process follows. The process-wide URI and the variable are restored as they were.
    """

    def __init__(self, tracking_uri: str, run_id: str):
        self.tracking_uri, self.run_id = tracking_uri, run_id

    def __enter__(self):
        self._previous = (tracking_utils._tracking_uri, os.environ.get(TRACKING_URI_ENV))
        mlflow.set_tracking_uri(self.tracking_uri)
        mlflow.start_run(run_id=self.run_id)
        return self

    def __exit__(self, *exc):
        try:
            mlflow.end_run()
            client(self.tracking_uri).update_run(self.run_id, status="RUNNING")
        finally:
            uri, env = self._previous
            mlflow.set_tracking_uri(uri)  # None unsets the variable; it is put back below
            tracking_utils._tracking_uri = uri
            if env is None:
                os.environ.pop(TRACKING_URI_ENV, None)
            else:
                os.environ[TRACKING_URI_ENV] = env
