"""The MLflow half of ``marepo preflight``: the tracking server answers the calls the run makes.

A ``/health`` answer proves little: MLflow exempts it from its Host check and it never touches the
artifact store. So the check makes the run's own first call, the experiment lookup by name (Host-checked,
with MLflow's own client credentials from the ``MLFLOW_TRACKING_*`` environment), and, where the artifacts
live remotely (``mlflow-artifacts:`` proxied through the server, ``s3://`` and other object stores),
writes one small probe artifact and deletes it again. A server that does not answer yet (a pod still
starting) is retried until ``mlflow.wait_s``; an answer that refuses (403 for a Host it does not list, an
artifact store it cannot write) fails at once. Messages never carry the URI's user-info.
"""

from __future__ import annotations

import logging
import os
import posixpath
import tempfile
import time
import uuid
from urllib.parse import urlsplit

from mlflow.store.artifact.artifact_repository_registry import get_artifact_repository
from mlflow.store.artifact.mlflow_artifacts_repo import MlflowArtifactsRepository
from mlflow.utils.credentials import get_default_host_creds
from mlflow.utils.rest_utils import http_request

from orchestration.runtime import TRACKING_URI_ENV
from orchestration.tracking import redact_value
from pipelines.config import PipelineConfig

log = logging.getLogger(__name__)

REQUEST_TIMEOUT_S = 10.0
RETRY_INTERVAL_S = 2.0
EXPERIMENT_LOOKUP = "/api/2.0/mlflow/experiments/get-by-name"
EXPERIMENT_GET = "/api/2.0/mlflow/experiments/get"
DEFAULT_EXPERIMENT_ID = "0"  # created with the server's default artifact root (new experiments get <root>/<id>)
PROBE_FOLDER = "_preflight"
# A proxy or load balancer in front of a server that is not ready yet answers these; so does nothing.
NOT_READY = {502, 503, 504}
LOCAL_SCHEMES = ("", "file")


class NotAnswering(Exception):
    """The server did not answer (refused, timed out, or a gateway said it is not ready)."""


class Refused(Exception):
    """The server answered, and what it answered means the run cannot work."""


def _request(uri: str, endpoint: str, method: str = "GET", **kwargs):
    """One try of an MLflow REST call (MLflow's own retries off: the caller's deadline decides)."""
    try:
        return http_request(get_default_host_creds(uri), endpoint, method, max_retries=0,
                            timeout=REQUEST_TIMEOUT_S, raise_on_status=False, **kwargs)
    except Exception as exc:  # noqa: BLE001 - connection refused, DNS, timeout: MlflowException wraps them all
        raise NotAnswering(_cause(exc)) from None


def _cause(exc: BaseException) -> str:
    """The name of the error under MLflow's wrapper (its text names the URI, credentials included)."""
    return type(exc.__cause__ or exc.__context__ or exc).__name__


def _answer_text(response) -> str:
    """The MLflow error of a response (its ``error_code: message``), cut short; else its status."""
    try:
        body = response.json()
        text = f"{body.get('error_code', '')}: {body.get('message', '')}".strip(": ")
    except ValueError:
        text = response.text
    text = " ".join(str(text).split())[:200]
    return f"HTTP {response.status_code}" + (f" ({text})" if text else "")


def _checked(response, what: str) -> dict:
    if response.status_code in NOT_READY:
        raise NotAnswering(f"HTTP {response.status_code}")
    if response.status_code == 403:
        raise Refused(f"{what}: {_answer_text(response)}; the server's --allowed-hosts must list the host "
                      f"and port this URI names")
    if response.status_code != 200:
        raise Refused(f"{what}: {_answer_text(response)}")
    return response.json()


def experiment_location(uri: str, name: str) -> tuple[str, bool]:
    """``(artifact location, exists)`` of the experiment the run uses: its own location, or (not created
    yet) the server's default artifact root, which the run's ``create_experiment`` will put it under."""
    response = _request(uri, EXPERIMENT_LOOKUP, params={"experiment_name": name})
    if response.status_code == 404 and "RESOURCE_DOES_NOT_EXIST" in response.text:
        default = _checked(_request(uri, EXPERIMENT_GET, params={"experiment_id": DEFAULT_EXPERIMENT_ID}),
                           "default experiment lookup")
        return posixpath.dirname(default["experiment"]["artifact_location"].rstrip("/")), False
    return _checked(response, f"experiment lookup of {name!r}")["experiment"]["artifact_location"], True


def _probe_artifact(uri: str, location: str) -> None:
    """Write and delete ``<location>/_preflight/<uuid>.txt`` as the run's artifact uploads would."""
    folder = f"{location.rstrip('/')}/{PROBE_FOLDER}"
    name = f"{uuid.uuid4().hex}.txt"
    if urlsplit(location).scheme == "mlflow-artifacts":
        # Through the server (MLflow's proxied artifact API), one try each: the server's answer is final.
        base = MlflowArtifactsRepository.resolve_uri(folder, uri)
        for method, data in (("PUT", b"marepo preflight probe\n"), ("DELETE", None)):
            try:
                response = http_request(get_default_host_creds(base), f"/{name}", method, data=data,
                                        max_retries=0, timeout=REQUEST_TIMEOUT_S, raise_on_status=False)
            except Exception as exc:  # noqa: BLE001 - as in _request
                raise Refused(f"{method} of a probe artifact under {folder}: no answer ({_cause(exc)})") from None
            if response.status_code != 200:
                raise Refused(f"{method} of a probe artifact under {folder}: {_answer_text(response)}")
        return
    # The client writes there itself (s3://, gs://, ...) with this process's own credentials.
    repo = get_artifact_repository(folder)
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, name)
        with open(path, "wb") as f:
            f.write(b"marepo preflight probe\n")
        try:
            repo.log_artifact(path)
            repo.delete_artifacts(name)
        except Exception as exc:  # noqa: BLE001 - boto/gcs errors have no common base
            raise Refused(f"writing a probe artifact under {folder}: {type(exc).__name__}") from None


def _server_checks(uri: str, experiment: str) -> str:
    """The lookup and the artifact probe; the plan line's tail on success."""
    location, exists = experiment_location(uri, experiment)
    known = f"experiment {experiment!r}" if exists else f"experiment {experiment!r} (created by the run)"
    if urlsplit(location).scheme in LOCAL_SCHEMES:
        return f"{known}; artifacts {location} (written by each process on its own disk)"
    _probe_artifact(uri, location)
    return f"{known}; artifacts {location}: writable"


def check_mlflow(cfg: PipelineConfig) -> tuple[list[str], str]:
    """``(problems, plan line)``: a tracking server answers the run's experiment lookup and takes a probe
    artifact, within ``mlflow.wait_s`` of not answering; a local SQLite store is made on first use (its
    folder's permissions are those of ``run.storage``)."""
    uri = cfg.mlflow.tracking_uri or os.environ.get(TRACKING_URI_ENV, "")
    if not uri.startswith(("http://", "https://")):
        return [], f"mlflow: {uri or 'local SQLite store beside the runs'}"
    shown = redact_value(uri)
    start = time.monotonic()
    deadline = start + cfg.mlflow.wait_s
    while True:
        try:
            tail = _server_checks(uri, cfg.mlflow.experiment)
        except Refused as exc:
            return [f"mlflow.tracking_uri: {shown}: {exc}"], ""
        except NotAnswering as exc:
            if time.monotonic() + RETRY_INTERVAL_S > deadline:
                return [f"mlflow.tracking_uri: {shown} does not answer ({exc}) after {cfg.mlflow.wait_s:g} s "
                        f"(mlflow.wait_s)"], ""
            log.info("mlflow: %s does not answer yet (%s); retrying", shown, exc)
            time.sleep(RETRY_INTERVAL_S)
            continue
        waited = time.monotonic() - start
        after = f" (answered after {waited:.0f} s)" if waited >= RETRY_INTERVAL_S else ""
        return [], f"mlflow: {shown}: {tail}{after}"
