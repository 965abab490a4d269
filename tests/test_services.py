"""Acceptance tests of the storage guarantees under real process failure and concurrency (both backends),
and of the service launchers (loopback only, real auth, stopped by their own handle)."""

from __future__ import annotations

import base64
import hashlib
import ipaddress
import multiprocessing
import os
import pickle
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import boto3
import pytest
from botocore.config import Config
from botocore.exceptions import ClientError
from mlflow import MlflowClient
from ray.job_submission import JobSubmissionClient

from orchestration import services, tracking
from orchestration.runtime import (apply_mlflow_env, default_artifact_location, forward_s3_env, local_artifact_root,
                                   resolve_mlflow_uri, tracking_uri_for)
from orchestration.services import MlflowServer, SeaweedS3Server, http_status, venv_bin
from pipelines.config import TrackingConfig, load_config
from pipelines.store.storage import TMP_PREFIX, LocalStorage, Storage
from conftest import SESSION_DIR
from spawn_workers import race_create_only

REPO_ROOT = Path(__file__).resolve().parents[1]
OBJECT_BYTES = 64 * 2**20

# Overwrites one object in a loop with distinct versions, announcing each write on stdout before it
# starts ("begin <version> <sha256>") and after it returns ("end <version>").
_WRITER = """
import base64, hashlib, pickle, sys
storage = pickle.loads(base64.b64decode(sys.argv[1]))
key, size = sys.argv[2], int(sys.argv[3])
for version in range(10_000):
    data = f"{version:015d}\\n".encode() * (size // 16)
    print("begin", version, hashlib.sha256(data).hexdigest(), flush=True)
    storage.write_bytes(key, data)
    print("end", version, flush=True)
"""


def _local_write_in_flight(storage: LocalStorage, key: str) -> bool:
    folder = (storage.root / key).parent
    return folder.is_dir() and any(name.startswith(TMP_PREFIX) for name in os.listdir(folder))


def _s3_write_in_flight(storage, key: str) -> bool:
    """A multipart upload of ``key`` is open and still has parts to go (so it cannot complete at once)."""
    object_key = f"{storage.prefix}/{key}"
    uploads = storage.client.list_multipart_uploads(Bucket=storage.bucket, Prefix=object_key).get("Uploads", [])
    for upload in uploads:
        parts = storage.client.list_parts(Bucket=storage.bucket, Key=object_key, UploadId=upload["UploadId"])
        if len(parts.get("Parts", [])) < OBJECT_BYTES // (16 * 2**20):
            return True
    return False


def _abort_uploads(storage) -> int:
    """Abort (and count) the unfinished multipart uploads under the storage root."""
    uploads = storage.client.list_multipart_uploads(Bucket=storage.bucket, Prefix=storage.prefix + "/")
    uploads = uploads.get("Uploads", [])
    for upload in uploads:
        storage.client.abort_multipart_upload(Bucket=storage.bucket, Key=upload["Key"], UploadId=upload["UploadId"])
    return len(uploads)


@pytest.mark.parametrize("completed_versions", [0, 1], ids=["during-first-write", "during-overwrite"])
def test_sigkill_mid_write_leaves_old_object_or_none(storage, completed_versions):
    key = "shards/s1/part-0.parquet"
    in_flight = _local_write_in_flight if isinstance(storage, LocalStorage) else _s3_write_in_flight
    writer = subprocess.Popen([sys.executable, "-c", _WRITER, base64.b64encode(pickle.dumps(storage)).decode(),
                               key, str(OBJECT_BYTES)], stdout=subprocess.PIPE, text=True, cwd=REPO_ROOT)
    hashes: dict[int, str] = {}
    ended: list[int] = []
    try:
        while True:
            words = writer.stdout.readline().split()
            assert words, f"writer exited early (code {writer.poll()})"
            if words[0] == "end":
                ended.append(int(words[1]))
                continue
            version = int(words[1])
            hashes[version] = words[2]
            if version < completed_versions:
                continue
            deadline = time.monotonic() + 30
            while not in_flight(storage, key):
                assert time.monotonic() < deadline, "never observed the write in flight"
            writer.send_signal(signal.SIGKILL)
            break
        writer.wait(timeout=30)
        ended += [int(line.split()[1]) for line in writer.stdout.read().splitlines() if line.startswith("end")]
    finally:
        if writer.poll() is None:
            writer.kill()
            writer.wait()
        writer.stdout.close()

    # The interrupted write is still there, unfinished (staged temp file / open multipart upload) ...
    if isinstance(storage, LocalStorage):
        assert in_flight(storage, key)
    else:
        assert _abort_uploads(storage) >= 1
    # ... and readers see exactly the last complete version, or nothing if none completed.
    if ended:
        assert hashlib.sha256(storage.read_bytes(key)).hexdigest() == hashes[max(ended)]
        assert storage.list() == [key]
    else:
        assert not storage.exists(key) and storage.list() == []
    assert len(ended) >= completed_versions


def test_concurrent_create_only_exactly_one_wins(storage):
    rounds = 8
    ctx = multiprocessing.get_context("spawn")
    barrier, results = ctx.Barrier(2), ctx.Queue()
    procs = [ctx.Process(target=race_create_only, args=(storage, me, rounds, barrier, results)) for me in (0, 1)]
    for p in procs:
        p.start()
    try:
        outcomes = [results.get(timeout=120) for _ in range(2 * rounds)]
    finally:
        for p in procs:
            p.join(timeout=60)
            if p.is_alive():
                p.kill()
    assert all(p.exitcode == 0 for p in procs)
    for r in range(rounds):
        winners = [me for (rr, me, won) in outcomes if rr == r and won]
        assert len(winners) == 1, f"round {r}: winners {winners}"
        assert storage.read_bytes(f"_markers/round-{r}.json") == f"writer {winners[0]} round {r}".encode()


def _proc_net_ip(hex_ip: str) -> str:
    """Decode an address from /proc/net/tcp{,6}: 32-bit words in host (little-endian) byte order."""
    raw = b"".join(bytes.fromhex(hex_ip[i:i + 8])[::-1] for i in range(0, len(hex_ip), 8))
    address = ipaddress.ip_address(raw)
    return str(address.ipv4_mapped or address) if address.version == 6 else str(address)


def _listening_addresses(leader_pid: int) -> set[str]:
    """IP addresses of every listening TCP socket owned by the process group led by ``leader_pid``."""
    pids = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = Path(f"/proc/{entry}/stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[2]) == leader_pid:  # field 5: process group id
                pids.append(entry)
    inodes = set()
    for pid in pids:
        try:
            for fd in os.listdir(f"/proc/{pid}/fd"):
                target = os.readlink(f"/proc/{pid}/fd/{fd}")
                if target.startswith("socket:["):
                    inodes.add(target[8:-1])
        except OSError:
            continue
    addresses = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            fields = line.split()
            if fields[3] == "0A" and fields[9] in inodes:  # 0A = LISTEN
                addresses.add(_proc_net_ip(fields[1].split(":")[0]))
    return addresses


@pytest.mark.slow
def test_seaweed_is_loopback_only_with_real_auth_and_stops_by_its_own_handle(tmp_path):
    with SeaweedS3Server(tmp_path / "s3", bucket="launcher-test") as server:
        pid = server.pid
        addresses = _listening_addresses(pid)
        assert addresses and addresses <= {"127.0.0.1"}, addresses
        client = server.client()
        client.put_object(Bucket="launcher-test", Key="k", Body=b"v")
        assert client.get_object(Bucket="launcher-test", Key="k")["Body"].read() == b"v"
        wrong = boto3.session.Session().client(
            "s3", endpoint_url=server.endpoint_url, region_name="us-east-1", aws_access_key_id=server.access_key,
            aws_secret_access_key="wrong-secret", config=Config(s3={"addressing_style": "path"}))
        with pytest.raises(ClientError, match="SignatureDoesNotMatch"):
            wrong.get_object(Bucket="launcher-test", Key="k")
        assert server.secret_key not in repr(server)
        assert server.secret_key not in (tmp_path / "s3" / "weed.log").read_text()
        endpoint = server.endpoint_url
    assert http_status(endpoint + "/") is None
    with pytest.raises(ProcessLookupError):
        os.killpg(pid, 0)
    assert not list(Path("/tmp").glob(f"seaweedfs-*-{endpoint.rsplit(':', 1)[1]}.sock"))


@pytest.mark.slow
def test_mlflow_server_tracks_and_proxies_artifacts(mlflow_server, tmp_path):
    assert http_status(mlflow_server.tracking_uri + "/health") == 200
    addresses = _listening_addresses(mlflow_server.pid)
    assert addresses and addresses <= {"127.0.0.1"}, addresses
    client = MlflowClient(tracking_uri=mlflow_server.tracking_uri)
    experiment = client.create_experiment(f"services-{os.getpid()}-{time.monotonic_ns()}")
    run = client.create_run(experiment)
    client.log_param(run.info.run_id, "lr", "0.0003")
    client.log_metric(run.info.run_id, "loss", 0.25, step=3)
    (tmp_path / "note.txt").write_text("artifact body")
    client.log_artifact(run.info.run_id, str(tmp_path / "note.txt"))
    assert run.info.artifact_uri.startswith("mlflow-artifacts:")
    fetched = client.download_artifacts(run.info.run_id, "note.txt", str(tmp_path / "dl"))
    assert Path(fetched).read_text() == "artifact body"
    assert client.get_run(run.info.run_id).data.params == {"lr": "0.0003"}


def test_a_nodes_worker_port_range_holds_none_of_its_other_ports(monkeypatch):
    # Ray refuses to start a node whose worker range holds a component's port ("used by other
    # components"); the components' ports are chosen free but not yet bound, so the range must skip them.
    start, _ = services.free_port_range(100)
    real_free_ports = services.free_ports
    calls = []

    def first_this_range(count, **kwargs):  # the first candidate drawn is the run holding start + 5
        calls.append(count)
        return [start] if len(calls) == 1 else real_free_ports(count, **kwargs)

    monkeypatch.setattr(services, "free_ports", first_this_range)
    lo, hi = services.free_port_range(100, avoid=[start + 5])
    assert len(calls) >= 2 and not lo <= start + 5 <= hi and hi - lo == 99
    calls.clear()  # the same first candidate for a node's argv
    argv = services.ray_start_argv(["ray", "start"], "127.0.0.1", taken=[start + 5])
    low = int(next(a for a in argv if a.startswith("--min-worker-port=")).split("=")[1])
    assert not low <= start + 5 <= low + 99


@pytest.mark.slow
def test_ray_head_serves_jobs_on_loopback_with_auth(ray_head):
    addresses = _listening_addresses(ray_head.pid)
    assert addresses and addresses <= {"127.0.0.1"}, addresses
    assert http_status(ray_head.dashboard_url + "/api/jobs/") == 401  # no token, no access
    jobs = JobSubmissionClient(ray_head.dashboard_url)
    assert isinstance(jobs.list_jobs(), list)
    assert ray_head.env() == {"RAY_ADDRESS": ray_head.dashboard_url,
                              "RAY_AUTH_TOKEN_PATH": os.environ["RAY_AUTH_TOKEN_PATH"]}


@pytest.mark.slow
def test_serve_s3_prints_working_exports_and_stops_on_ctrl_c(tmp_path):
    serve = subprocess.Popen([sys.executable, "-m", "orchestration.cli", "serve", "s3", "--data", str(tmp_path / "s3"),
                              "--bucket", "served"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             cwd=REPO_ROOT, env={k: v for k, v in os.environ.items() if not k.startswith("AWS_")})
    try:
        exports = {}
        for line in serve.stdout:
            if line.startswith("export "):
                name, value = line[len("export "):].strip().split("=", 1)
                exports[name] = value
            if line.startswith("Ctrl-C"):
                break
        assert set(exports) == {"AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY", "AWS_DEFAULT_REGION", "AWS_ENDPOINT_URL"}
        with pytest.MonkeyPatch.context() as mp:
            for name, value in exports.items():
                mp.setenv(name, value)
            served = Storage.from_uri("s3://served/runs")
            served.write_bytes("k", b"v")
            assert served.list() == ["k"] and served.read_bytes("k") == b"v"
        serve.send_signal(signal.SIGINT)
        assert serve.wait(timeout=60) == 0
        assert "stopped." in serve.stdout.read()
        assert exports["AWS_SECRET_ACCESS_KEY"] not in (tmp_path / "s3" / "weed.log").read_text()
        assert http_status(exports["AWS_ENDPOINT_URL"] + "/") is None
    finally:
        if serve.poll() is None:
            serve.kill()
            serve.wait()


def _processes_mentioning(text: str) -> dict[int, int]:
    """``pid -> process group`` of every process whose command line holds ``text``."""
    found = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                if text.encode() in Path(f"/proc/{entry}/cmdline").read_bytes():
                    found[int(entry)] = os.getpgid(int(entry))
            except OSError:  # ended meanwhile
                continue
    return found


@pytest.mark.slow
def test_serve_ray_is_a_loopback_jobs_head_that_ray_job_and_marepo_find_and_stops_by_pid(tmp_path):
    home, head_dir = tmp_path / "home", SESSION_DIR / "serve-ray"  # Ray's socket paths: keep it short
    home.mkdir()
    # A new user's shell: no token anywhere yet; the head makes ~/.ray/auth_token.
    env = {**{k: v for k, v in os.environ.items() if k not in ("RAY_AUTH_TOKEN_PATH", "RAY_ADDRESS")},
           "HOME": str(home)}
    serve = subprocess.Popen([sys.executable, "-m", "orchestration.cli", "serve", "ray", "--dir", str(head_dir),
                              "--port", "0", "--num-cpus", "1"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True, cwd=REPO_ROOT, env=env, start_new_session=True)
    try:
        printed = []
        for line in serve.stdout:
            printed.append(line)
            if line.startswith("Ctrl-C"):
                break
        text = "".join(printed)
        address = next(line.split("=", 1)[1].strip() for line in printed if line.startswith("export RAY_ADDRESS="))
        token = home / ".ray" / "auth_token"
        assert f"Auth token made in {token}" in text and f"--address {address}" in text
        assert f"kill -TERM {serve.pid}" in text
        assert token.stat().st_mode & 0o077 == 0 and token.read_text().strip()
        head_groups = set(_processes_mentioning(str(head_dir)).values())
        listening = set().union(*(_listening_addresses(group) for group in head_groups))
        assert listening and listening <= {"127.0.0.1"}, listening
        # Ray's own CLI finds the token and the address; the job's `python` is this environment's.
        ran = subprocess.run([venv_bin("ray"), "job", "submit", "--address", address, "--", "python", "-c",
                              "import sys; print('ran by', sys.executable)"],
                             capture_output=True, text=True, env=env, timeout=300)
        assert ran.returncode == 0 and f"ran by {Path(sys.executable).parent}" in ran.stdout, ran.stdout + ran.stderr
        listed = subprocess.run([sys.executable, "-m", "orchestration.cli", "jobs", "list", "--address", address],
                                capture_output=True, text=True, env=env, cwd=REPO_ROOT, timeout=120)
        assert listed.returncode == 0 and "SUCCEEDED" in listed.stdout, listed.stdout + listed.stderr
        os.kill(serve.pid, signal.SIGTERM)
        assert serve.wait(timeout=60) == 0
        assert "stopped." in serve.stdout.read()
        assert not _processes_mentioning(str(head_dir))  # the head, its GCS, raylet, dashboard and workers
        assert http_status(address + "/api/jobs/") is None
    finally:
        if serve.poll() is None:
            serve.terminate()  # stops the head too
            serve.wait(timeout=60)
        for group in set(_processes_mentioning(str(head_dir)).values()):  # only after a failure above
            os.killpg(group, signal.SIGKILL)


@pytest.mark.slow
def test_mlflow_server_with_an_s3_artifact_store(s3_server, tmp_path):
    """A tracking server whose artifacts live in S3 (SeaweedFS), as on a cluster: a stage run's
    artifact goes through the server into the bucket and back."""
    prefix = f"mlflow-artifacts-{uuid.uuid4().hex[:8]}"
    with MlflowServer(f"sqlite:///{tmp_path / 'mlflow.db'}", f"s3://{s3_server.bucket}/{prefix}",
                      log_dir=tmp_path) as server:
        run_id = tracking.start_stage_run(server.tracking_uri, "s3-artifacts", None, "train", {"train": {"seed": 3}})
        tracking.log_artifact_bytes(server.tracking_uri, run_id, b"\x89PNG fake", "plots/curves.png")
        keys = [o["Key"] for o in s3_server.client().list_objects_v2(Bucket=s3_server.bucket, Prefix=prefix)
                .get("Contents", [])]
        assert any(k.endswith("/artifacts/config.yaml") for k in keys) and \
            any(k.endswith("/artifacts/plots/curves.png") for k in keys), keys
        fetched = tracking.client(server.tracking_uri).download_artifacts(run_id, "plots/curves.png", str(tmp_path))
        assert Path(fetched).read_bytes() == b"\x89PNG fake"


def test_mlflow_uri_precedence_flag_env_preset_then_one_sqlite_store_per_storage_root(tmp_path, monkeypatch):
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    monkeypatch.delenv("MLFLOW_EXPERIMENT_NAME", raising=False)
    # Nothing set: one store at the storage root for every run, its artifacts beside it.
    cfg = load_config("demo", [f"run.storage={tmp_path / 'runs'}"])
    run_a = Storage.from_uri(cfg.run.storage).child("a")
    uri = tracking_uri_for(cfg, run_a)
    assert uri == f"sqlite:///{tmp_path / 'runs' / 'mlflow.db'}" == tracking_uri_for(
        cfg, Storage.from_uri(cfg.run.storage).child("b"))
    # Artifacts relative to the store (a moved root keeps them), in the folder beside it.
    assert default_artifact_location(uri) == "mlflow-artifacts:/"
    assert local_artifact_root(uri) == tmp_path / "runs" / "mlartifacts"
    # A run folder made before (its own mlflow.db) keeps its store, so its resume records stay valid.
    (tmp_path / "runs" / "old").mkdir(parents=True)
    (tmp_path / "runs" / "old" / "mlflow.db").write_bytes(b"")
    assert tracking_uri_for(cfg, Storage.from_uri(cfg.run.storage).child("old")) == \
        f"sqlite:///{tmp_path / 'runs' / 'old' / 'mlflow.db'}"
    # Preset < environment < flag, for the URI and the experiment alike.
    preset = TrackingConfig(tracking_uri="http://127.0.0.1:5000", experiment="from-preset")
    assert resolve_mlflow_uri(preset, tmp_path) == "http://127.0.0.1:5000"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://127.0.0.1:6000")
    monkeypatch.setenv("MLFLOW_EXPERIMENT_NAME", "from-env")
    assert resolve_mlflow_uri(TrackingConfig(), tmp_path) == "http://127.0.0.1:6000"
    apply_mlflow_env(preset)
    assert (preset.tracking_uri, preset.experiment) == ("http://127.0.0.1:6000", "from-env")
    apply_mlflow_env(preset, "http://127.0.0.1:7000", "from-flag")
    assert (preset.tracking_uri, preset.experiment) == ("http://127.0.0.1:7000", "from-flag")
    assert default_artifact_location("http://127.0.0.1:5000") is None


def test_forward_s3_env_copies_the_endpoint_never_credentials(monkeypatch):
    monkeypatch.setenv("AWS_ENDPOINT_URL", "http://127.0.0.1:1234")
    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "from-driver")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "driver-secret")
    for name in ("AWS_SESSION_TOKEN", "AWS_DEFAULT_REGION", "AWS_REGION", "AWS_ENDPOINT_URL_S3"):
        monkeypatch.delenv(name, raising=False)
    env = forward_s3_env({"working_dir": ".", "env_vars": {"AWS_REGION": "explicit", "OTHER": "1"}})
    assert env["working_dir"] == "."
    assert env["env_vars"] == {"AWS_ENDPOINT_URL": "http://127.0.0.1:1234", "AWS_REGION": "explicit", "OTHER": "1"}


_INIT_RAY = """
import logging, os, stat, ray
from pathlib import Path
from orchestration.runtime import PG_CLEANER_LOGGER, init_ray
from pipelines.config import RayConfig
handle = init_ray(RayConfig(num_cpus=1), temp_dir=os.environ["TEST_RAY_TMP"])
again = init_ray(RayConfig(num_cpus=2))
token = Path(os.environ["HOME"]) / ".cache/marepo/ray_auth_token"
node = ray.nodes()[0]
cleaner_level = ray.get(ray.remote(lambda: logging.getLogger(PG_CLEANER_LOGGER).level).remote())
print(handle.started, again.started, ray.cluster_resources()["CPU"], node["NodeManagerAddress"],
      oct(stat.S_IMODE(token.stat().st_mode)), os.environ["RAY_AUTH_TOKEN_PATH"] == str(token),
      logging.getLevelName(cleaner_level))
again.shutdown()
assert ray.is_initialized()
handle.shutdown()
assert not ray.is_initialized()
"""


@pytest.mark.slow
def test_init_ray_starts_a_sized_loopback_local_ray_once(tmp_path):
    env = {k: v for k, v in os.environ.items() if not k.startswith(("AWS_", "RAY_AUTH"))}
    ray_tmp = tempfile.mkdtemp(prefix="r", dir="/tmp")  # short: Ray's unix socket paths are limited to 107 bytes
    env.update(HOME=str(tmp_path / "home"), TEST_RAY_TMP=ray_tmp)
    env.pop("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", None)
    try:
        out = subprocess.run([sys.executable, "-c", _INIT_RAY], capture_output=True, text=True, timeout=180,
                             cwd=REPO_ROOT, env=env)
    finally:
        shutil.rmtree(ray_tmp, ignore_errors=True)
    assert out.returncode == 0, out.stderr[-3000:]
    # Workers of a local Ray without dashboard run the hook that mutes the PlacementGroupCleaner's
    # once-a-second state-API warning (measured: 64 lines a minute of a Ray Train run without it).
    assert out.stdout.split() == ["True", "False", "1.0", "127.0.0.1", "0o600", "True", "ERROR"]
