"""Ray Jobs: submit the pipeline to a running cluster so that resubmitting a run resumes it.

The submission id is derived from the run name and the fingerprint of the output-determining config
(``marepo-<run>-<fingerprint>``), so the cluster itself deduplicates: while a job with that id (or a
later attempt ``...-a2``, ``...-a3``) is pending or running, a resubmission reports it instead of
starting a second driver on the same run folder; once it has ended, the next attempt id is used and
its pipeline resumes from what is already on storage (every stage is idempotent).

Authentication: Ray 2.61 clusters use token auth by default. The Jobs SDK sends the token it finds in
``RAY_AUTH_TOKEN``, the file named by ``RAY_AUTH_TOKEN_PATH`` or ``~/.ray/auth_token``;
:func:`check_auth_token` fails early with instructions when none is there. The token is never put
into the job's runtime env (the cluster already has it, and runtime envs are visible in the dashboard).

Input paths (:func:`job_inputs`): the weights files the config names in the checkout's ``weights/``
folder are uploaded with the working dir (an installed package's job uses the cluster's own installed
copy); a relative local storage, dataset or other weights path is made absolute when the cluster shares
this machine's filesystem (:func:`shares_filesystem`: every node of the cluster is at an address of
this machine) and refused before anything is submitted otherwise.
"""

from __future__ import annotations

import asyncio
import dataclasses
import ipaddress
import json
import logging
import os
import re
import shlex
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import urlparse

from ray.job_submission import JobSubmissionClient
from ray.util import get_node_ip_address
from ray.util.state import list_nodes
from ray.util.state.exception import RayStateApiException

from marepo.weights_path import INSTALLED_DATA, resolve_weights_path
from orchestration import console
from orchestration.ray_auth import auth_disabled, find_ray_token, missing_token_message
from pipelines.store.input_checks import InputReport, check_encoder, check_regressor_init
from pipelines.config import LEGACY_PRESET_FOLDER, PRESET_DIR, REPO_ROOT, PipelineConfig, preset_path
from pipelines.store.run_config import config_fingerprint

log = logging.getLogger(__name__)

# Never uploaded with the working dir: data, run outputs, environments and caches (.gitignore is
# honoured by Ray as well; these also cover checkouts without one). Of weights/ only the files the
# config names go (job_runtime_env): each is tens of MB, Ray's package limit is 512 MiB.
WORKING_DIR_EXCLUDES: list[str] = [
    ".git", ".venv", "data", "/weights/*", "runs", "mlruns", "mlflow", "*.db", "bench_out", "__pycache__",
    ".pytest_cache", "*.egg-info",
]
WEIGHTS_FOLDER = "weights"
NODES_TIMEOUT_S = 15.0  # a head that has just started lists its own node a few seconds after its Jobs API answers
# Non-secret settings forwarded when set on the submitting machine (credentials come from the
# cluster's own environment / IAM role, or are forwarded explicitly with --env NAME).
# The endpoint is not among them: the cluster may reach the store under another address than this
# machine does (a port-forward here, a Service name there); forward it with --env AWS_ENDPOINT_URL.
DEFAULT_FORWARDED_ENV: tuple[str, ...] = (
    "AWS_DEFAULT_REGION", "AWS_REGION", "MLFLOW_DISABLE_TELEMETRY", "RAY_TRAIN_HEALTH_CHECK_INTERVAL_S",
    console.VERBOSE_ENV,  # `marepo --verbose submit`: the job's driver streams Ray's and MLflow's lines too
)
# Forwarding these would leak the cluster token into the runtime env, which the dashboard shows.
NEVER_FORWARDED_ENV: frozenset[str] = frozenset({"RAY_AUTH_TOKEN", "RAY_AUTH_TOKEN_PATH"})
ACTIVE_STATUSES = frozenset({"PENDING", "RUNNING"})
CONNECT_TIMEOUT_S = 60.0
PROBE_TIMEOUT_S = 3.0  # a TCP connect to the Jobs API's port: a cluster that is there answers at once
# What the Jobs API answers (HTTP 500) while the head node's job agent is still starting: "try again later".
AGENT_STARTING = "No available agent"
_SECRET_HINT = re.compile(r"SECRET|TOKEN|PASSWORD|SESSION|PRIVATE", re.IGNORECASE)


class JobsError(RuntimeError):
    """A submission or job query failed; the message says what to do."""


@dataclass
class JobInputs:
    """How the config's local inputs reach the job (:func:`job_inputs`): ``overrides`` (``--set`` items
    with the absolute paths) and ``storage`` go on the job's command line, ``uploaded`` are the
    repository-relative weights files sent with the working dir."""

    shared_filesystem: bool
    storage: str
    overrides: list[str] = field(default_factory=list)
    uploaded: list[str] = field(default_factory=list)


@dataclass
class SubmitResult:
    submission_id: str
    # "submitted": a new attempt started; "running": an attempt of this run is already active.
    action: str
    status: str
    attempt: int
    previous: list[str] = field(default_factory=list)
    entrypoint: str = ""


def check_auth_token() -> None:
    """Fail with instructions unless the Jobs client has a Ray auth token (or auth is disabled)."""
    if auth_disabled():
        return
    lookup = find_ray_token()
    if not lookup.found:
        raise JobsError(missing_token_message(lookup, "the Jobs API"))


def _retrying(call, what: str, timeout_s: float = CONNECT_TIMEOUT_S):
    """``call()``, retried while the dashboard drops connections or has no job agent yet (both happen
    while a fresh or busy head is still bringing up its modules), until ``timeout_s``; other errors
    pass through at once."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return call()
        except (OSError, RuntimeError) as exc:  # requests' ConnectionError is an OSError, like a refused socket
            if isinstance(exc, RuntimeError) and AGENT_STARTING not in str(exc):
                raise
            if time.monotonic() > deadline:
                raise JobsError(f"{what}: {exc}") from None
            log.warning("%s: %s; retrying", what, exc)
            time.sleep(1.0)


def probe(address: str, timeout_s: float = PROBE_TIMEOUT_S) -> None:
    """Fail in ``timeout_s`` with one clear message unless something listens at the Jobs API's
    ``HOST:PORT`` (the SDK alone retries a closed port for over a minute). An address that is not
    ``[http(s)://]HOST[:PORT]`` is left to the SDK."""
    url = urlparse(address if "://" in address else f"http://{address}")
    try:
        host, port = url.hostname, url.port or (443 if url.scheme == "https" else 80)
    except ValueError:  # a port that is not a number
        return
    if not host or url.scheme not in ("http", "https"):
        return
    try:
        socket.create_connection((host, port), timeout=timeout_s).close()
    except OSError as exc:
        why = (f"no answer within {timeout_s:g} s" if isinstance(exc, TimeoutError)
               else (exc.strerror or type(exc).__name__).lower())
        raise JobsError(f"cannot reach the Ray Jobs API at {address} ({host}:{port}: {why}). Is the cluster "
                        "up? Name its dashboard with --address http://HOST:8265 or export "
                        "RAY_ADDRESS=http://HOST:8265.") from None


def client(address: str, probe_timeout_s: float = PROBE_TIMEOUT_S):
    """A JobSubmissionClient for ``http://HOST:8265``: the address is probed (:func:`probe`), then the
    auth token checked (it only matters for a cluster that is there)."""
    probe(address, probe_timeout_s)
    check_auth_token()
    console.quiet_ray_client()
    try:
        return _retrying(lambda: JobSubmissionClient(address), f"cannot reach the Ray Jobs API at {address}")
    except JobsError:
        raise
    except (RuntimeError, ValueError) as exc:
        raise JobsError(f"cannot reach the Ray Jobs API at {address}: {exc}") from None


def submission_base_id(cfg: PipelineConfig) -> str:
    name = re.sub(r"[^a-z0-9]+", "-", cfg.run.name.lower()).strip("-") or "run"
    return f"marepo-{name}-{config_fingerprint(cfg)}"


def _attempt_of(submission_id: str, base: str) -> int | None:
    if submission_id == base:
        return 1
    match = re.fullmatch(re.escape(base) + r"-a(\d+)", submission_id)
    return int(match.group(1)) if match else None


def is_source_checkout() -> bool:
    """True when the package runs from its repository (uploaded as the job's working dir); False for
    an installed wheel, whose folder is site-packages: the cluster has the package installed itself."""
    return (REPO_ROOT / "pyproject.toml").is_file()


def config_arg_for_cluster(config: str) -> str:
    """The CONFIG argument as the cluster sees it: ``configs/<name>.yaml`` for a packaged preset
    (resolves on any installation), else a path inside the uploaded source checkout."""
    path = preset_path(config).resolve()
    if path.parent == PRESET_DIR:
        return f"{LEGACY_PRESET_FOLDER}/{path.name}"
    if is_source_checkout():
        try:
            return path.relative_to(REPO_ROOT).as_posix()
        except ValueError:
            pass
    raise JobsError(
        f"config {path} is not a packaged preset and not inside the source checkout {REPO_ROOT}, so the "
        "cluster cannot read it: pass a preset name with --set overrides instead")


def is_local_path(value: str) -> bool:
    """A path on some machine's filesystem (not an ``s3://``, ``file://`` or ``models:/`` URI, not empty)."""
    return bool(value) and "://" not in value and not value.startswith("models:/")


def _relative_path_problem(setting: str, value: str, flag: str) -> JobsError:
    return JobsError(
        f"{setting} {value!r} is a relative local path, and the cluster does not share this machine's "
        f"filesystem (its nodes are at other addresses), so the job would look for it inside its temporary "
        f"working directory. Pass an s3:// URI or an absolute path the cluster's nodes share: {flag}")


def _is_relative_local(value: str) -> bool:
    return is_local_path(value) and not Path(value).expanduser().is_absolute()


def _absolute(value: str) -> str:
    return str(Path(value).expanduser().absolute())


def _weights_input(setting: str, value: str, shared: bool, inputs: JobInputs) -> str:
    """The value of the weights setting ``setting`` for the job (see :func:`job_inputs`); a file to
    upload is added to ``inputs.uploaded``."""
    if not _is_relative_local(value):
        return value  # a URI, or an absolute path: the cluster's own (checked by the job's preflight)
    # A relative weights path resolves against the checkout (or the installed package's data folder),
    # not against this directory: marepo.weights_path.
    local = resolve_weights_path(value)
    if is_source_checkout() and local.parent == REPO_ROOT / WEIGHTS_FOLDER:
        inputs.uploaded.append(local.relative_to(REPO_ROOT).as_posix())
        return value
    if not is_source_checkout() and local.is_relative_to(INSTALLED_DATA):
        return value  # the package's own weights: the cluster's installation has them
    if shared:
        return str(local)
    raise _relative_path_problem(setting, value, f"--set {setting}=/abs/path.pt")


def _shared_path(setting: str, value: str, shared: bool, flag: str) -> str:
    """``value`` of a storage or dataset ``setting`` for the job (see :func:`job_inputs`)."""
    if not _is_relative_local(value):
        return value
    if not shared:
        raise _relative_path_problem(setting, value, flag)
    return _absolute(value)


def job_inputs(cfg: PipelineConfig, shared: bool) -> JobInputs:
    """Every local input path of ``cfg`` as the job will see it, applied to ``cfg`` in place:

    * ``run.storage``, ``run.dataset``, ``run.eval_datasets[].path``: URIs and absolute paths as given;
      a relative path made absolute (against this directory, as ``marepo run`` reads it) when the cluster
      shares this filesystem (``shared``), else a :class:`JobsError` naming the flag to use.
    * ``encoder.path``, ``regressor.init``: a relative path to a file of the checkout's ``weights/`` is
      uploaded with the job (an installed package's: the cluster's installation has it); another
      relative one is made absolute or refused like the storage."""
    run = cfg.run
    run.storage = _shared_path("run.storage", run.storage, shared, "--storage s3://bucket/runs")
    inputs = JobInputs(shared, run.storage)
    dataset = _shared_path("run.dataset", run.dataset, shared, "--set run.dataset=s3://bucket/prefix")
    if dataset != run.dataset:
        run.dataset = dataset
        inputs.overrides.append(f"run.dataset={dataset}")
    if any(_is_relative_local(d.path) for d in run.eval_datasets):
        for d in run.eval_datasets:
            d.path = _shared_path(f"run.eval_datasets {d.name}: path", d.path, shared,
                                  "--set 'run.eval_datasets=[{name: ..., path: s3://bucket/prefix, ...}]'")
        listed = json.dumps([dataclasses.asdict(d) for d in run.eval_datasets])  # JSON is YAML for --set
        inputs.overrides.append(f"run.eval_datasets={listed}")
    weights = (("encoder.path", cfg.encoder, "path"), ("regressor.init", cfg.regressor, "init"))
    for setting, section, attribute in weights:
        value = getattr(section, attribute)
        if (for_job := _weights_input(setting, value, shared, inputs)) != value:
            setattr(section, attribute, for_job)
            inputs.overrides.append(f"{setting}={for_job}")
    return inputs


def uploaded_weights_problems(cfg: PipelineConfig, inputs: JobInputs) -> list[str]:
    """The checks the job's preflight makes of the weights uploaded with it (:func:`job_inputs`), made
    here on the same files; for a cluster sharing this filesystem the whole preflight runs here instead."""
    if inputs.shared_filesystem:
        return []
    report = InputReport()
    uploaded = {REPO_ROOT / path for path in inputs.uploaded}
    if resolve_weights_path(cfg.encoder.path) in uploaded:
        check_encoder(cfg, report)
    if cfg.regressor.init and resolve_weights_path(cfg.regressor.init) in uploaded:
        check_regressor_init(cfg, report)
    return report.problems


def this_machines_addresses() -> set[str]:
    """The addresses a Ray node on this machine can have: its name's addresses and the routable one
    Ray picks (loopback addresses are tested apart, :func:`shares_filesystem`)."""
    addresses = {get_node_ip_address()}
    try:
        addresses |= {info[4][0] for info in socket.getaddrinfo(socket.gethostname(), None)}
    except OSError:
        pass
    return addresses


def is_this_machine(ip: str, own: set[str]) -> bool:
    try:
        return ipaddress.ip_address(ip).is_loopback or ip in own
    except ValueError:
        return False


def _listed_nodes(address: str) -> list:
    try:
        return _retrying(lambda: list_nodes(address=address), f"listing the nodes at {address}")
    except RayStateApiException as exc:
        raise JobsError(f"listing the nodes at {address}: {exc}") from None


def shares_filesystem(address: str, timeout_s: float = NODES_TIMEOUT_S) -> bool:
    """Whether the cluster behind ``address`` runs on this machine: every live node's address is a
    loopback address or one of this machine's (a head from ``marepo serve ray``, a ``ray start`` here).
    The Jobs address alone cannot tell: a port-forward or an SSH tunnel to a remote head is at 127.0.0.1
    too. A remote single-node cluster started with ``--node-ip-address 127.0.0.1`` behind a tunnel would
    pass; give such a cluster s3:// or absolute paths."""
    client(address)  # a clear error when nothing answers or the token is missing
    deadline = time.monotonic() + timeout_s
    while not (nodes := [n for n in _listed_nodes(address) if n.state == "ALIVE"]):
        if time.monotonic() > deadline:
            raise JobsError(f"the cluster at {address} lists no live node after {timeout_s:g} s")
        time.sleep(0.5)
    own = this_machines_addresses()
    return all(is_this_machine(n.node_ip, own) for n in nodes)


def build_entrypoint(config_arg: str, overrides: list[str], storage: str | None, mlflow_uri: str | None,
                     python: str = "python") -> str:
    # The job's driver joins the cluster it runs on (RAY_ADDRESS is set for it by Ray), never a local Ray.
    argv = [python, "-m", "orchestration.cli", "run", config_arg, "--ray-address", "auto"]
    for item in overrides:
        argv += ["--set", item]
    if storage:
        argv += ["--storage", storage]
    if mlflow_uri:
        argv += ["--mlflow-uri", mlflow_uri]
    return shlex.join(argv)


def forwarded_env(names: list[str]) -> dict[str, str]:
    """Values of the named variables (plus the non-secret defaults) present on this machine."""
    env = {}
    for name in list(DEFAULT_FORWARDED_ENV) + list(names):
        if name in NEVER_FORWARDED_ENV:
            raise JobsError(f"--env {name}: the Ray auth token is not forwarded; the cluster has its own")
        if name in os.environ:
            env[name] = os.environ[name]
        elif name in names:
            raise JobsError(f"--env {name}: not set in this environment")
    secret_like = sorted(n for n in env if _SECRET_HINT.search(n))
    if secret_like:
        log.warning("forwarding %s: values in a job's runtime env are visible to anyone with access to "
                    "the Ray dashboard; prefer credentials from the nodes' IAM role", ", ".join(secret_like))
    env.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
    return env


def job_runtime_env(env_names: list[str], uploaded: list[str] = ()) -> dict:
    """The submitted job's runtime env: the non-secret forwarded settings (credentials come from the
    cluster's own environment) and, from a source checkout only, that checkout as the working dir with
    the ``uploaded`` weights files (repository-relative); an installed package uses the one installed
    on the cluster (never uploads site-packages)."""
    # The job's driver calls init_ray, which forwards the S3 settings it finds in its environment; Ray
    # refuses two runtime envs naming the same variables unless told to merge them (the values agree).
    runtime_env: dict = {"env_vars": {**forwarded_env(env_names), "RAY_OVERRIDE_JOB_RUNTIME_ENV": "1"}}
    if is_source_checkout():
        # gitignore-style patterns: "!/weights/x.pt" takes x.pt back out of "/weights/*".
        runtime_env.update(working_dir=str(REPO_ROOT),
                           excludes=[*WORKING_DIR_EXCLUDES, *(f"!/{path}" for path in uploaded)])
    return runtime_env


def check_tracking(cfg: PipelineConfig) -> None:
    if "://" in cfg.run.storage and not cfg.mlflow.tracking_uri:
        raise JobsError("run.storage is an object store, so the default SQLite MLflow store would be created "
                        "inside the job's temporary directory and lost: pass --mlflow-uri with a tracking "
                        "server the cluster can reach")


def submit(address: str, cfg: PipelineConfig, config: str, overrides: list[str], inputs: JobInputs, *,
           mlflow_uri: str | None = None, env_names: list[str] = (), python: str = "python") -> SubmitResult:
    """Submit the pipeline for ``cfg`` (resolved from ``config`` + ``overrides``, with ``inputs`` applied:
    :func:`job_inputs`) as a Ray Job."""
    check_tracking(cfg)
    config_arg = config_arg_for_cluster(config)
    jobs = client(address)
    base = submission_base_id(cfg)
    attempts = sorted(
        ((n, job) for job in jobs.list_jobs()
         if job.submission_id and (n := _attempt_of(job.submission_id, base)) is not None),
        key=lambda item: item[0])
    previous = [job.submission_id for _, job in attempts]
    for n, job in attempts:
        if str(job.status) in ACTIVE_STATUSES:
            return SubmitResult(job.submission_id, "running", str(job.status), n, previous, job.entrypoint)
    attempt = attempts[-1][0] + 1 if attempts else 1
    submission_id = base if attempt == 1 else f"{base}-a{attempt}"
    entrypoint = build_entrypoint(config_arg, [*overrides, *inputs.overrides], inputs.storage, mlflow_uri, python)
    runtime_env = job_runtime_env(list(env_names), inputs.uploaded)
    metadata = {"marepo_run": cfg.run.name, "marepo_fingerprint": base.rsplit("-", 1)[-1],
                "marepo_attempt": str(attempt), "marepo_config": config_arg}
    try:
        # A retry after a dropped upload is safe: the id makes a second registration a duplicate.
        _retrying(lambda: jobs.submit_job(entrypoint=entrypoint, runtime_env=runtime_env, metadata=metadata,
                                          submission_id=submission_id), f"submitting {submission_id}")
    except RuntimeError as exc:
        # Ray answers a duplicate id with a bare HTTP 500: another submitter won the race.
        if submission_id in {j.submission_id for j in jobs.list_jobs()}:
            status = str(jobs.get_job_status(submission_id))
            return SubmitResult(submission_id, "running", status, attempt, previous, entrypoint)
        raise JobsError(f"submitting {submission_id} to {address} failed: {exc}") from None
    log.info("submitted %s (attempt %d) to %s", submission_id, attempt, address)
    return SubmitResult(submission_id, "submitted", "PENDING", attempt, previous, entrypoint)


@dataclass
class JobRow:
    submission_id: str
    status: str
    run: str
    attempt: str
    start_time: int | None
    end_time: int | None
    message: str


def first_problem(message: str) -> str:
    """The first problem of a job's message (Ray's status line and the log's tail): the first
    ``error: ...`` line marepo printed, with the first item below it when it introduces a list
    (``preflight found 2 problem(s), nothing was started:``); else the message's last line."""
    lines = [line.strip() for line in message.strip().splitlines()]
    for i, line in enumerate(lines):
        if line.startswith("error:"):
            if line.endswith(":") and i + 1 < len(lines) and lines[i + 1]:
                return f"{line} {lines[i + 1]}"
            return line
    return lines[-1] if lines else ""


def list_jobs(address: str, run: str | None = None) -> list[JobRow]:
    """The cluster's submitted jobs, newest first; only marepo runs named ``run`` if given.

    Runtime envs are deliberately not returned: they hold forwarded environment values.
    """
    rows = []
    for job in client(address).list_jobs():
        if not job.submission_id:  # drivers attached with ray.init(), not submitted jobs
            continue
        meta = job.metadata or {}
        if run is not None and meta.get("marepo_run") != run:
            continue
        rows.append(JobRow(job.submission_id, str(job.status), meta.get("marepo_run", ""),
                           meta.get("marepo_attempt", ""), job.start_time, job.end_time,
                           first_problem(job.message or "")))
    rows.sort(key=lambda r: r.start_time or 0, reverse=True)
    return rows


def job_status(address: str, submission_id: str) -> str:
    try:
        return str(client(address).get_job_status(submission_id))
    except RuntimeError as exc:
        raise JobsError(f"job {submission_id} on {address}: {exc}") from None


def job_logs(address: str, submission_id: str) -> str:
    try:
        return client(address).get_job_logs(submission_id)
    except RuntimeError as exc:
        raise JobsError(f"logs of job {submission_id} on {address}: {exc}") from None


def follow_logs(address: str, submission_id: str, write) -> str:
    """Stream the job's log to ``write`` until the job ends; returns its final status."""
    jobs = client(address)

    async def _tail() -> None:
        async for chunk in jobs.tail_job_logs(submission_id):
            write(chunk)

    try:
        asyncio.run(_tail())
        return str(jobs.get_job_status(submission_id))
    except RuntimeError as exc:
        raise JobsError(f"following job {submission_id} on {address}: {exc}") from None


def stop_job(address: str, submission_id: str) -> bool:
    """Ask the cluster to stop the job; False if it had already ended."""
    try:
        return bool(client(address).stop_job(submission_id))
    except RuntimeError as exc:
        raise JobsError(f"stopping job {submission_id} on {address}: {exc}") from None
