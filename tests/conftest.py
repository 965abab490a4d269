"""Shared test fixtures: real services on 127.0.0.1, started lazily (only when a test asks) and stopped at
session end. Under pytest-xdist each worker is a session of its own: its own temp folder (SESSION_DIR),
services on their own free ports, its own Ray.

Fixtures:
    s3_server      session  SeaweedFS ``weed mini`` with its own random credentials and bucket; its AWS_*
                            variables are exported into ``os.environ`` for the session.
    s3_uri         function a fresh ``s3://<bucket>/<test>-<uuid>`` root per test.
    local_uri      function a fresh local folder per test (a plain path).
    storage_uri    function parametrised over both backends, ids ``local`` and ``s3``.
    storage        function ``Storage.from_uri(storage_uri)``.
    mlflow_server  session  ``mlflow server`` on SQLite with proxied artifacts (``.tracking_uri``).
    ray_cluster    session  a local ``ray.init(num_cpus=2, include_dashboard=False)``.
    ray_head       session  a ``ray start --head`` with its dashboard (Ray Jobs), ``.dashboard_url``.

The test-wide environment is set at import time: Ray usage stats off, loopback-only Ray, MLflow telemetry
off, a Ray auth token file in this session's temp folder, and no AWS/Ray/MLflow settings inherited from
the user's shell (tests must never talk to a real cloud account or cluster).
"""

from __future__ import annotations

import atexit
import os
import re
import shutil
import tempfile
import uuid
from pathlib import Path

import pytest
import torch

from orchestration.runtime import S3_ENV_VARS
from orchestration.services import MlflowServer, RayHead, SeaweedS3Server, write_ray_token
from pipelines.store.storage import Storage

# Short on purpose: Ray puts unix sockets under its temp dir, and AF_UNIX paths are limited to 107 bytes.
SESSION_DIR = Path(tempfile.mkdtemp(prefix="marepo-tests-"))
atexit.register(shutil.rmtree, SESSION_DIR, ignore_errors=True)

TEST_BUCKET = "marepo-test"

for _name in (*S3_ENV_VARS, "RAY_ADDRESS", "RAY_AUTH_TOKEN", "MLFLOW_TRACKING_URI", "MLFLOW_S3_ENDPOINT_URL"):
    os.environ.pop(_name, None)
os.environ.update({
    "RAY_USAGE_STATS_ENABLED": "0",
    "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0",
    "RAY_AUTH_TOKEN_PATH": str(write_ray_token(SESSION_DIR / "ray_auth_token")),
    # Ray Train's controller polls workers at this interval and each report() waits for it (2 s default).
    "RAY_TRAIN_HEALTH_CHECK_INTERVAL_S": "0.2",
    "MLFLOW_DISABLE_TELEMETRY": "true",
    "DO_NOT_TRACK": "true",
})

# Under pytest-xdist each worker's torch (and the processes it starts) gets its share of the cores: with a
# thread per core in every worker the cores are oversubscribed, and OpenMP's spinning threads then slow
# CPU-bound tests badly (in a first try, on a loaded host, a 19 s pretraining test ran into its 600 s timeout).
_WORKERS = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
if _WORKERS > 1:
    torch.set_num_threads(int(os.environ.setdefault(
        "OMP_NUM_THREADS", str(max(1, len(os.sched_getaffinity(0)) // _WORKERS)))))


def pytest_collection_modifyitems(items):
    """Under pytest-xdist's ``--dist loadgroup`` (scripts/test.sh), a test that names no ``xdist_group``
    runs with the rest of its file, on one worker: a module's fixtures (a trained model, a rendered world)
    are built once, as with ``--dist loadfile``, while tests that share a resource across files (the
    loopback clusters at 127.0.0.2 and up) name a group of their own. Without xdist the mark does nothing."""
    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            item.add_marker(pytest.mark.xdist_group(item.nodeid.split("::", 1)[0]))


@pytest.fixture(scope="session")
def s3_server():
    """A real S3 endpoint (SeaweedFS) on 127.0.0.1 with bucket ``marepo-test`` and random credentials.

    For the whole session ``AWS_ACCESS_KEY_ID``, ``AWS_SECRET_ACCESS_KEY``, ``AWS_DEFAULT_REGION`` and
    ``AWS_ENDPOINT_URL`` are set in ``os.environ``, so ``Storage.from_uri("s3://...")`` works in this
    process, in subprocesses and in Ray workers started afterwards (``ray_cluster`` and ``ray_head``
    depend on this fixture for that reason). Yields the :class:`SeaweedS3Server` (``.endpoint_url``,
    ``.bucket``, ``.env()``, ``.client()`` for a boto3 client).
    """
    with SeaweedS3Server(SESSION_DIR / "s3", bucket=TEST_BUCKET) as server:
        with pytest.MonkeyPatch.context() as mp:
            for name, value in server.env().items():
                mp.setenv(name, value)
            yield server


def _unique_prefix(request) -> str:
    name = re.sub(r"[^A-Za-z0-9._-]+", "-", request.node.name).strip("-")[:60]
    return f"{name}-{uuid.uuid4().hex[:8]}"


@pytest.fixture
def s3_uri(request, s3_server) -> str:
    """A fresh, empty ``s3://marepo-test/<test name>-<uuid>`` root for this test (starts ``s3_server``)."""
    return f"s3://{s3_server.bucket}/{_unique_prefix(request)}"


@pytest.fixture
def local_uri(tmp_path) -> str:
    """A fresh local storage root for this test: a plain path (not yet created)."""
    return str(tmp_path / "storage")


@pytest.fixture(params=["local", "s3"])
def storage_uri(request) -> str:
    """A fresh storage root on each backend in turn: the test runs once per id (``local``, ``s3``)."""
    return request.getfixturevalue("local_uri" if request.param == "local" else "s3_uri")


@pytest.fixture
def storage(storage_uri):
    """``Storage.from_uri(storage_uri)``: parametrised over both backends like ``storage_uri``."""
    return Storage.from_uri(storage_uri)


@pytest.fixture(scope="session")
def mlflow_server():
    """A real ``mlflow server`` on 127.0.0.1: SQLite backend, artifacts proxied to a local folder (clients
    need only ``.tracking_uri``, e.g. ``http://127.0.0.1:PORT``). About 6 s to start, once per session."""
    folder = SESSION_DIR / "mlflow"
    with MlflowServer(f"sqlite:///{folder / 'mlflow.db'}", str(folder / "artifacts")) as server:
        yield server


@pytest.fixture(scope="session")
def ray_cluster(s3_server):
    """A local Ray for the session: ``ray.init(num_cpus=2, include_dashboard=False)`` in this process,
    loopback only, with ``RAY_TRAIN_HEALTH_CHECK_INTERVAL_S=0.2``. Workers inherit the S3 variables.
    Yields the ``ray`` module; code under test that calls ``orchestration.runtime.init_ray`` reuses it."""
    import ray  # after the environment above is set: Ray reads RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER at import
    os.environ["RAY_TRAIN_HEALTH_CHECK_INTERVAL_S"] = "0.2"
    temp_dir = SESSION_DIR / "ray"
    temp_dir.mkdir(exist_ok=True)
    ray.init(address="local", num_cpus=2, include_dashboard=False, _temp_dir=str(temp_dir),
             logging_level="WARNING")
    try:
        yield ray
    finally:
        ray.shutdown()


@pytest.fixture(scope="session")
def ray_head(s3_server):
    """A separate Ray cluster started with ``ray start --head --block`` (2 CPUs, dashboard on 127.0.0.1)
    for Ray Jobs tests: ``.dashboard_url`` (for ``JobSubmissionClient``), ``.address`` (GCS, for
    ``ray.init(address=...)``), ``.env()``. It uses this session's ``RAY_AUTH_TOKEN_PATH``, so clients in
    the test process are authorised without further set-up. Jobs inherit the S3 variables."""
    with RayHead(SESSION_DIR / "rayhead", num_cpus=2, auth_token_path=os.environ["RAY_AUTH_TOKEN_PATH"]) as head:
        yield head
