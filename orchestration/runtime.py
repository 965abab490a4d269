"""Embedded defaults: local Ray sized to this machine, MLflow on local SQLite, S3 settings for Ray workers.

Each default is overridable from the config (``ray.address``, ``mlflow.tracking_uri``, ``run.storage``)
and therefore from the command line (``--set``/``--ray-address``/``--mlflow-uri``/``--storage``). The
Ray address follows Ray's own convention: ``--ray-address`` > ``RAY_ADDRESS`` > ``ray.address`` > a
local Ray (:func:`resolve_ray_address`).
"""

from __future__ import annotations

import ctypes
import gc
import logging
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

from orchestration import console
from orchestration.ray_auth import auth_disabled, find_ray_token, missing_token_message, token_env_for_local_ray
from pipelines.config import RayConfig, TrackingConfig
from pipelines.store.storage import Storage

log = logging.getLogger(__name__)

# Variables that configure S3 access (pipelines.store.storage reads them in each process); their values are
# never written into files, configs or MLflow.
S3_ENV_VARS = ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY", "AWS_SESSION_TOKEN", "AWS_DEFAULT_REGION",
               "AWS_REGION", "AWS_ENDPOINT_URL", "AWS_ENDPOINT_URL_S3", "AWS_PROFILE",
               "AWS_SHARED_CREDENTIALS_FILE", "AWS_CONFIG_FILE")
# The non-secret ones, forwarded to Ray workers so that they reach the driver's endpoint. Credentials
# never travel in a runtime_env (the dashboard shows it to anyone who can open it): workers of a local
# Ray inherit them from the driver's process, cluster nodes have their own (IAM role, Secret, env).
S3_FORWARDED_ENV_VARS = ("AWS_DEFAULT_REGION", "AWS_REGION", "AWS_ENDPOINT_URL", "AWS_ENDPOINT_URL_S3")


def release_free_memory(collect_garbage: bool = True) -> bool:
    """Free the driver's unreachable cycles (a full ``gc.collect()``, unless ``collect_garbage`` is False)
    and return the C allocator's free memory to the OS (glibc's ``malloc_trim(0)``); False where the C
    library has no ``malloc_trim`` (musl, macOS: the collection is still done).

    Both grew with a stage's units although the driver held nothing more (benchmarks/scale.py,
    docs/benchmarks/scale.md): every ``download_file`` of boto3 (the preflight's scene checks fetch each
    scene's files) leaves ~5 KB of reference cycles (its transfer futures and their threads' locks) that
    Python's automatic full collection reaches only after a quarter as many objects as the ~420 k the
    imports made have survived; and glibc keeps what a thread frees in that thread's arena for the thread
    to reuse (Ray's core worker, the storage reads, the scene checks' threads). The collection takes ~40
    ms after :func:`freeze_startup_objects`, ~0.5 s without; the trim a few ms.
    """
    if collect_garbage:
        gc.collect()
    try:
        trim = ctypes.CDLL(None).malloc_trim
    except (AttributeError, OSError):
        return False
    trim(0)
    return True


def freeze_startup_objects() -> None:
    """Move every object alive now into the collector's permanent generation (``gc.freeze()``), after one
    collection. Called by ``marepo run`` once Ray, MLflow and torch are imported: their ~420 k objects
    live as long as the process. Left out of every later collection, they make a full one take ~40 ms
    instead of ~0.5 s, and no longer count in the growth by a quarter of the long-lived objects that
    Python waits for before it collects in full by itself: the driver's own cycles are freed as it goes."""
    gc.collect()
    gc.freeze()


class RayTokenMissing(RuntimeError):
    """The driver is to join a cluster but has no token to present (:mod:`orchestration.ray_auth`)."""


def ray_env(local: bool = True) -> dict[str, str]:
    """The environment Ray needs here: usage stats off; for a local cluster loopback-only binding and, if
    Ray would find no auth token, a token made for it (Ray 2.61 enables token auth and needs the token in
    every client). A cluster the driver joins keeps its own token: none is made, and a missing one is a
    :class:`RayTokenMissing` naming where it was looked for."""
    env = {"RAY_USAGE_STATS_ENABLED": "0"}
    if local:
        # Without it a local cluster advertises the routable address and binds some listeners to 0.0.0.0.
        env["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
        env.update(token_env_for_local_ray())
    elif not auth_disabled() and not (lookup := find_ray_token()).found:
        raise RayTokenMissing(missing_token_message(lookup, "the Ray cluster this driver joins"))
    return env


def default_ray_temp_dir() -> Path:
    """Where a local Ray keeps sessions, logs and sockets (short: unix socket paths are limited)."""
    return Path(tempfile.gettempdir()) / f"marepo-ray-{os.getuid()}"


def resolve_ray_address(flag: str | None, preset: str) -> str:
    """Ray's precedence: the ``--ray-address`` flag, else ``RAY_ADDRESS`` (Ray Jobs set it for every
    entrypoint), else the preset's ``ray.address``; empty means a local Ray. An ``http(s)://`` value of
    ``RAY_ADDRESS`` names a Jobs API for ``ray job``/``marepo submit``, not a cluster to join: skipped."""
    env = os.environ.get("RAY_ADDRESS", "").strip()
    return flag or ("" if env.startswith(("http://", "https://")) else env) or preset


def forward_s3_env(runtime_env: dict | None = None) -> dict:
    """``runtime_env`` with the driver's non-secret S3 settings (:data:`S3_FORWARDED_ENV_VARS`) added to
    ``env_vars`` so that Ray workers on any node reach the same endpoint. Values set explicitly in
    ``runtime_env`` win."""
    runtime_env = dict(runtime_env or {})
    forwarded = {name: os.environ[name] for name in S3_FORWARDED_ENV_VARS if os.environ.get(name)}
    runtime_env["env_vars"] = {**forwarded, **runtime_env.get("env_vars", {})}
    return runtime_env


@dataclass
class RayHandle:
    """The result of :func:`init_ray`: the dashboard URL (empty if none) and whether this call started
    (or connected) Ray, in which case :meth:`shutdown` disconnects it; otherwise it leaves Ray alone."""

    dashboard_url: str
    started: bool

    def shutdown(self) -> None:
        if self.started:
            import ray  # imported by init_ray already (see there)
            ray.shutdown()
            self.started = False


class LazyRay:
    """Ray for a pipeline whose stages may all be done: :func:`init_ray` on the first :meth:`start` (a
    stage with work), so that a rerun which only verifies finished stages starts no local Ray."""

    def __init__(self, ray_cfg: RayConfig):
        self.ray_cfg = ray_cfg
        self.handle: RayHandle | None = None

    @property
    def started(self) -> bool:
        return self.handle is not None

    def start(self) -> None:
        if self.handle is None:
            self.handle = init_ray(self.ray_cfg)

    @property
    def dashboard_url(self) -> str:
        """``http://...`` of the started Ray's dashboard; empty if none (not started, or off)."""
        url = self.handle.dashboard_url if self.handle else ""
        return f"http://{url}" if url and "://" not in url else url

    def shutdown(self) -> None:
        if self.handle is not None:
            self.handle.shutdown()


# Ray Train's PlacementGroupCleaner asks the state API (served by the dashboard) every second whether
# the training controller still lives and warns on every failed query. Without a dashboard no query
# can succeed, and on a local Ray the placement groups end with the driver's Ray anyway: noise only.
PG_CLEANER_LOGGER = "ray.train.v2._internal.execution.controller.placement_group_cleaner"


def quiet_placement_group_cleaner() -> None:
    """Worker setup hook of a local Ray without dashboard (see :data:`PG_CLEANER_LOGGER`)."""
    logging.getLogger(PG_CLEANER_LOGGER).setLevel(logging.ERROR)


def connected_dashboard_url() -> str:
    """The dashboard of the Ray this process is connected to ('' if it has none); like ``ray.init``'s
    result, it honours ``RAY_OVERRIDE_DASHBOARD_URL`` (set where the dashboard is reached through a proxy)."""
    from ray._private.worker import get_dashboard_url  # no public API in Ray 2.61 once ray.init has returned
    return get_dashboard_url() or ""


def init_ray(ray_cfg: RayConfig, runtime_env: dict | None = None,
             temp_dir: str | os.PathLike | None = None) -> RayHandle:
    """Connect to ``ray_cfg.address``, or start a local Ray sized to this machine (``ray_cfg.num_cpus``
    or all cores; dashboard on 127.0.0.1 only if ``ray_cfg.include_dashboard``). The driver's S3
    variables are forwarded to the workers. Idempotent: if Ray is already initialised in this process
    it is reused and the returned handle's ``shutdown`` does nothing.

    The workers' and actors' output reaches this console only with ``--verbose``
    (:mod:`orchestration.console`); otherwise it stays in the Ray session's log files, and what fails
    there reaches the driver as the exception Ray raises."""
    local = not ray_cfg.address
    for name, value in ray_env(local=local).items():
        os.environ.setdefault(name, value)
    # Imported here, after ray_env() is applied: Ray reads RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER once, at
    # import (a process that imported it earlier is handled below).
    import ray
    from ray._private import ray_constants

    if ray.is_initialized():
        # E.g. the cluster that preflight joined: the run's summary still names its dashboard.
        log.debug("Ray already initialised; reusing it")
        return RayHandle(dashboard_url=connected_dashboard_url(), started=False)
    if local and os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] == "0":
        # Ray reads this variable once, at import; if ray was imported before it was set, the driver would
        # still advertise the routable address while its child processes (which read the variable) use
        # loopback. Apply the same setting to the already-imported constant.
        ray_constants.ENABLE_RAY_CLUSTER = False
    runtime_env = forward_s3_env(runtime_env)
    if not local:
        log.info("connecting to Ray at %s", ray_cfg.address)
        context = ray.init(address=ray_cfg.address, runtime_env=runtime_env, logging_level=logging.WARNING,
                           log_to_driver=console.verbose())
        return RayHandle(dashboard_url=context.dashboard_url or "", started=True)
    num_cpus = ray_cfg.num_cpus or os.cpu_count() or 1
    temp_dir = Path(temp_dir) if temp_dir else default_ray_temp_dir()
    temp_dir.mkdir(parents=True, exist_ok=True)
    object_store = ray_cfg.object_store_memory_mb * 2**20 if ray_cfg.object_store_memory_mb else None
    if not ray_cfg.include_dashboard:
        runtime_env = {**runtime_env, "worker_process_setup_hook": f"{__name__}.quiet_placement_group_cleaner"}
    worker_output = ("on this console" if console.verbose()
                     else f"in {temp_dir / 'session_latest' / 'logs'} (--verbose shows it)")
    log.info("starting local Ray: %d CPUs, dashboard %s, temp dir %s; worker output %s", num_cpus,
             "on 127.0.0.1" if ray_cfg.include_dashboard else "off", temp_dir, worker_output)
    # address="local" so that a RAY_ADDRESS left in the environment cannot redirect the embedded default.
    context = ray.init(address="local", num_cpus=num_cpus, include_dashboard=ray_cfg.include_dashboard,
                       dashboard_host="127.0.0.1", object_store_memory=object_store, _temp_dir=str(temp_dir),
                       runtime_env=runtime_env, logging_level=logging.WARNING, log_to_driver=console.verbose())
    return RayHandle(dashboard_url=context.dashboard_url or "", started=True)


TRACKING_URI_ENV = "MLFLOW_TRACKING_URI"
EXPERIMENT_ENV = "MLFLOW_EXPERIMENT_NAME"
LEGACY_STORE = "mlflow.db"  # a run folder's own store, from before one store per storage root


def apply_mlflow_env(tracking_cfg: TrackingConfig, flag_uri: str | None = None,
                     flag_experiment: str | None = None) -> None:
    """The command line's precedence, applied to ``tracking_cfg`` in place: a flag beats
    ``MLFLOW_TRACKING_URI`` / ``MLFLOW_EXPERIMENT_NAME``, which beat the preset (the local SQLite store
    is the last resort, :func:`resolve_mlflow_uri`)."""
    tracking_cfg.tracking_uri = flag_uri or os.environ.get(TRACKING_URI_ENV) or tracking_cfg.tracking_uri
    tracking_cfg.experiment = flag_experiment or os.environ.get(EXPERIMENT_ENV) or tracking_cfg.experiment


LOCAL_ARTIFACTS = "mlartifacts"  # beside a local store's mlflow.db
PROXIED_ARTIFACTS = "mlflow-artifacts:/"


def resolve_mlflow_uri(tracking_cfg: TrackingConfig, storage_root_local_dir: str | os.PathLike | None,
                       run_local_dir: str | os.PathLike | None = None, create: bool = True) -> str:
    """``tracking_cfg.tracking_uri`` if set; else ``MLFLOW_TRACKING_URI``; else one SQLite store per
    storage root, ``<root>/mlflow.db`` (``./mlflow/mlflow.db`` when the storage is not local), so that
    every run of a project is in one experiment list. A run folder that already holds its own
    ``mlflow.db`` (the layout before) keeps it: its resume records name runs of that store. Create
    experiments with :func:`default_artifact_location` so that their artifacts land beside the database.
    ``create=False`` (a reader of an existing store) leaves a missing folder missing."""
    if tracking_cfg.tracking_uri:
        return tracking_cfg.tracking_uri
    if os.environ.get(TRACKING_URI_ENV):
        return os.environ[TRACKING_URI_ENV]
    if run_local_dir and (Path(run_local_dir) / LEGACY_STORE).is_file():
        return f"sqlite:///{Path(run_local_dir).resolve() / LEGACY_STORE}"
    folder = Path(storage_root_local_dir).resolve() if storage_root_local_dir else Path("mlflow").resolve()
    if create:
        folder.mkdir(parents=True, exist_ok=True)
    return f"sqlite:///{folder / 'mlflow.db'}"


def tracking_uri_for(cfg, run_storage) -> str:
    """The tracking URI of ``cfg``'s run (``run_storage``: its folder), by :func:`resolve_mlflow_uri`."""
    root = Storage.from_uri(cfg.run.storage)
    return resolve_mlflow_uri(cfg.mlflow, getattr(root, "root", None), getattr(run_storage, "root", None))


def local_artifact_root(tracking_uri: str) -> Path | None:
    """The artifact folder of a local SQLite store ``sqlite:///<dir>/mlflow.db``: ``<dir>/mlartifacts``
    (None for other stores)."""
    if not tracking_uri.startswith("sqlite:///"):
        return None
    return Path(tracking_uri.removeprefix("sqlite:///")).parent / LOCAL_ARTIFACTS


def default_artifact_location(tracking_uri: str) -> str | None:
    """For a local SQLite store: ``mlflow-artifacts:/``, a location relative to the store, so that a
    copied or moved storage root opens with its own artifacts. This process writes them into
    :func:`local_artifact_root` (``orchestration.tracking`` resolves the scheme so for SQLite stores),
    and ``marepo ui`` serves that folder as the server's ``--artifacts-destination``. None for servers,
    which decide themselves."""
    return PROXIED_ARTIFACTS if tracking_uri.startswith("sqlite:///") else None
