"""Launchers for the real services the project runs beside itself: SeaweedFS (S3), MLflow, a Ray head.

Each service binds to 127.0.0.1 on ports chosen free at start, runs in its own process group, is
ready once a poll against its real endpoint answers (with a deadline, no fixed sleeps) and is stopped
through its own process handle (SIGTERM to its own group, SIGKILL if it does not exit in time).
All are context managers whose ``env()`` gives the variables that point a client at them.
"""

from __future__ import annotations

import json
import logging
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Collection
from pathlib import Path

import boto3
from botocore.config import Config
from botocore.exceptions import BotoCoreError, ClientError

log = logging.getLogger(__name__)

LOOPBACK = "127.0.0.1"


class ServiceError(RuntimeError):
    """A service failed to start or become ready; the message carries the tail of its log."""


def free_ports(count: int, *, offset_free: int = 0) -> list[int]:
    """``count`` distinct free TCP ports on 127.0.0.1 (held open together while choosing, so they differ).
    With ``offset_free``, each ``port + offset_free`` is also free at the time of the check."""
    held: list[socket.socket] = []
    ports: list[int] = []
    try:
        while len(ports) < count:
            sock = socket.socket()
            sock.bind((LOOPBACK, 0))
            held.append(sock)
            port = sock.getsockname()[1]
            if offset_free:
                if port + offset_free > 65535:
                    continue
                extra = socket.socket()
                try:
                    extra.bind((LOOPBACK, port + offset_free))
                except OSError:
                    extra.close()
                    continue
                held.append(extra)
            ports.append(port)
    finally:
        for sock in held:
            sock.close()
    return ports


def free_port_range(size: int, avoid: Collection[int] = ()) -> tuple[int, int]:
    """A run of ``size`` consecutive free ports on 127.0.0.1 (e.g. for Ray's worker ports) holding none
    of ``avoid``: ports already chosen for other components, free now because nothing has bound them yet."""
    for _ in range(200):
        start = free_ports(1)[0]
        if start + size > 65535 or any(start <= port < start + size for port in avoid):
            continue
        held = []
        try:
            for port in range(start, start + size):
                sock = socket.socket()
                held.append(sock)
                sock.bind((LOOPBACK, port))
            return start, start + size - 1
        except OSError:
            continue
        finally:
            for sock in held:
                sock.close()
    raise ServiceError(f"no run of {size} free ports found on {LOOPBACK}")


def venv_bin(name: str) -> str:
    """An executable next to this interpreter (the project's venv), else from PATH."""
    candidate = Path(sys.executable).parent / name
    if candidate.exists():
        return str(candidate)
    found = shutil.which(name)
    if not found:
        raise ServiceError(f"executable {name!r} not found next to {sys.executable} or on PATH")
    return found


def http_status(url: str, headers: dict[str, str] | None = None, timeout: float = 2.0) -> int | None:
    """The HTTP status of a GET (errors included), or None if nothing answers."""
    request = urllib.request.Request(url, headers=headers or {})
    try:
        with urllib.request.urlopen(request, timeout=timeout) as response:
            return response.status
    except urllib.error.HTTPError as exc:
        return exc.code
    except (urllib.error.URLError, ConnectionError, TimeoutError, OSError):
        return None


def port_open(host: str, port: int, timeout: float = 2.0) -> bool:
    """Whether something accepts TCP connections at ``host:port``."""
    try:
        socket.create_connection((host, port), timeout=timeout).close()
        return True
    except OSError:
        return False


class ManagedProcess:
    """A child process in its own session/process group, with its output in a log file."""

    def __init__(self, name: str, log_path: Path):
        self.name = name
        self.log_path = Path(log_path)
        self.proc: subprocess.Popen | None = None

    def spawn(self, argv: list[str], env: dict[str, str], cwd: Path | None = None) -> None:
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.log_path, "ab") as log_file:
            self.proc = subprocess.Popen(argv, env=env, cwd=cwd, stdin=subprocess.DEVNULL, stdout=log_file,
                                         stderr=subprocess.STDOUT, start_new_session=True)
        log.info("started %s (pid %d), log %s", self.name, self.proc.pid, self.log_path)

    @property
    def pid(self) -> int:
        if self.proc is None:
            raise ServiceError(f"{self.name} is not running")
        return self.proc.pid

    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def log_tail(self, lines: int = 30) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-lines:])
        except FileNotFoundError:
            return "(no log)"

    def wait_until(self, ready: Callable[[], bool], timeout_s: float, what: str) -> None:
        """Poll ``ready()`` until it is true; fail early if the process exits, or at the deadline."""
        deadline = time.monotonic() + timeout_s
        while True:
            if not self.running():
                code = self.proc.returncode if self.proc else None
                raise ServiceError(f"{self.name} exited (code {code}) before {what}; "
                                   f"log {self.log_path}:\n{self.log_tail()}")
            if ready():
                return
            if time.monotonic() > deadline:
                raise ServiceError(f"{self.name}: not {what} after {timeout_s:.0f} s; "
                                   f"log {self.log_path}:\n{self.log_tail()}")
            time.sleep(0.1)

    def stop(self, timeout_s: float = 20.0) -> None:
        """SIGTERM this service's own process group; SIGKILL it if it is still there after the timeout."""
        if self.proc is None:
            return
        proc, self.proc = self.proc, None
        if proc.poll() is None:
            self._signal_group(proc, signal.SIGTERM)
            try:
                proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                log.warning("%s (pid %d) still running %.0f s after SIGTERM; killing it. Log tail:\n%s",
                            self.name, proc.pid, timeout_s, self.log_tail(15))
                self._signal_group(proc, signal.SIGKILL)
                proc.wait(timeout=10)
        # Children that outlived the leader (same group) get the same treatment.
        self._signal_group(proc, signal.SIGKILL)
        log.info("stopped %s (pid %d)", self.name, proc.pid)

    @staticmethod
    def _signal_group(proc: subprocess.Popen, sig: signal.Signals) -> None:
        try:
            os.killpg(proc.pid, sig)  # start_new_session made the child leader of group == its pid
        except ProcessLookupError:
            pass


class _Service:
    """Context-manager plumbing shared by the launchers."""

    _process: ManagedProcess

    def start(self):
        raise NotImplementedError

    def stop(self) -> None:
        self._process.stop()

    def running(self) -> bool:
        return self._process.running()

    @property
    def pid(self) -> int:
        """PID of the service's process (also its process-group id)."""
        return self._process.pid

    @property
    def log_path(self) -> Path:
        return self._process.log_path

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


class SeaweedS3Server(_Service):
    """A real S3 endpoint: ``weed mini`` (SeaweedFS) with SigV4 auth, on-disk data, one bucket.

    ``access_key``/``secret_key`` default to fresh random values; they reach ``weed`` through its
    environment only (not its command line, which other users can read).
    """

    def __init__(self, data_dir: str | os.PathLike, bucket: str = "marepo", access_key: str | None = None,
                 secret_key: str | None = None, region: str = "us-east-1", start_timeout_s: float = 60.0):
        self.data_dir = Path(data_dir).resolve()
        self.bucket = bucket
        self.access_key = access_key or "ak" + secrets.token_hex(8)
        self.secret_key = secret_key or secrets.token_hex(24)
        self.region = region
        self.start_timeout_s = start_timeout_s
        self.port: int | None = None
        self._ports: dict[str, int] | None = None  # chosen at the first start, kept by a restart
        self._process = ManagedProcess("weed mini", self.data_dir / "weed.log")

    def __repr__(self) -> str:
        return f"SeaweedS3Server(endpoint={self.endpoint_url!r}, bucket={self.bucket!r})"

    @property
    def endpoint_url(self) -> str:
        if self.port is None:
            raise ServiceError("SeaweedS3Server is not started")
        return f"http://{LOOPBACK}:{self.port}"

    def env(self) -> dict[str, str]:
        """The AWS_* variables a client needs (includes the secret: put it in a process env, never a file)."""
        return {"AWS_ACCESS_KEY_ID": self.access_key, "AWS_SECRET_ACCESS_KEY": self.secret_key,
                "AWS_DEFAULT_REGION": self.region, "AWS_ENDPOINT_URL": self.endpoint_url}

    def client(self):
        return boto3.session.Session().client(
            "s3", endpoint_url=self.endpoint_url, region_name=self.region, aws_access_key_id=self.access_key,
            aws_secret_access_key=self.secret_key, config=Config(s3={"addressing_style": "path"}))

    def start(self) -> SeaweedS3Server:
        self.data_dir.mkdir(parents=True, exist_ok=True)
        names = ["master", "volume", "filer", "s3", "admin"]
        # Each HTTP port gets its gRPC twin at +10000 (SeaweedFS's convention, also used by components
        # that ignore the explicit gRPC flags), so both must be free.
        # A restart (stop, then start: e.g. a test's outage) reuses the ports, so clients reconnect.
        ports = self._ports or dict(zip(names, free_ports(len(names), offset_free=10000)))
        self._ports = ports
        argv = [venv_bin("weed"), "mini", f"-dir={self.data_dir / 'data'}", f"-ip={LOOPBACK}",
                f"-ip.bind={LOOPBACK}", "-s3.port.iceberg=0", "-s3.port.lance=0", "-webdav=false",
                "-admin.ui=false", "-master.telemetry=false",
                f"-s3.localSocket={self.data_dir / 's3.sock'}", f"-filer.localSocket={self.data_dir / 'filer.sock'}"]
        argv += [f"-{name}.port={port}" for name, port in ports.items()]
        argv += [f"-{name}.port.grpc={port + 10000}" for name, port in ports.items()]
        env = {**os.environ, "AWS_ACCESS_KEY_ID": self.access_key, "AWS_SECRET_ACCESS_KEY": self.secret_key}
        (self.data_dir / "data").mkdir(exist_ok=True)
        self._process.spawn(argv, env, cwd=self.data_dir)
        self.port = ports["s3"]
        try:
            # Anonymous GET answers 403 once the gateway is up; the bucket call needs the filer too.
            self._process.wait_until(lambda: http_status(self.endpoint_url + "/") is not None,
                                     self.start_timeout_s, "answering HTTP")
            client = self.client()
            self._process.wait_until(lambda: self._ensure_bucket(client), self.start_timeout_s, "creating the bucket")
        except BaseException:
            self.stop()
            raise
        log.info("SeaweedFS S3 ready at %s, bucket %s", self.endpoint_url, self.bucket)
        return self

    def _ensure_bucket(self, client) -> bool:
        try:
            client.create_bucket(Bucket=self.bucket)
            return True
        except ClientError as exc:
            code = exc.response.get("Error", {}).get("Code", "")
            if code in ("BucketAlreadyOwnedByYou", "BucketAlreadyExists"):
                return True
            log.debug("bucket not created yet: %s", code)
            return False
        except BotoCoreError:
            return False


class MlflowServer(_Service):
    """``mlflow server`` on 127.0.0.1: a SQLite (or other SQL) backend and proxied artifacts, so clients
    (Ray workers included) need only the tracking URI."""

    def __init__(self, backend_uri: str, artifacts_destination: str, port: int | None = None,
                 log_dir: str | os.PathLike | None = None, start_timeout_s: float = 120.0,
                 extra_args: tuple[str, ...] = (), env: dict[str, str] | None = None):
        self.backend_uri = backend_uri
        self.extra_args = tuple(extra_args)  # further `mlflow server` flags, e.g. --allowed-hosts=...
        self.extra_env = dict(env or {})  # over this process's environment, e.g. the server's own credentials
        self.artifacts_destination = artifacts_destination
        self.port = port
        self.start_timeout_s = start_timeout_s
        if log_dir is None:
            log_dir = Path(backend_uri.removeprefix("sqlite:///")).parent if backend_uri.startswith("sqlite:///") \
                else Path.cwd()
        self._process = ManagedProcess("mlflow server", Path(log_dir) / "mlflow-server.log")

    def __repr__(self) -> str:
        return f"MlflowServer(port={self.port}, backend={self.backend_uri!r})"

    @property
    def tracking_uri(self) -> str:
        if self.port is None:
            raise ServiceError("MlflowServer is not started")
        return f"http://{LOOPBACK}:{self.port}"

    def env(self) -> dict[str, str]:
        return {"MLFLOW_TRACKING_URI": self.tracking_uri}

    def start(self) -> MlflowServer:
        self.launch()
        try:
            self._process.wait_until(lambda: http_status(self.tracking_uri + "/health") == 200,
                                     self.start_timeout_s, "healthy")
        except BaseException:
            self.stop()
            raise
        log.info("MLflow server ready at %s", self.tracking_uri)
        return self

    def launch(self) -> MlflowServer:
        """Start the server process and return at once, before it answers (:meth:`start` waits)."""
        if self.backend_uri.startswith("sqlite:///"):
            Path(self.backend_uri.removeprefix("sqlite:///")).parent.mkdir(parents=True, exist_ok=True)
        if "://" not in self.artifacts_destination:
            Path(self.artifacts_destination).mkdir(parents=True, exist_ok=True)
        self.port = self.port or free_ports(1)[0]
        argv = [venv_bin("mlflow"), "server", "--host", LOOPBACK, "--port", str(self.port), "--workers", "1",
                "--backend-store-uri", self.backend_uri, "--artifacts-destination", self.artifacts_destination,
                "--serve-artifacts", *self.extra_args]
        # The job runner is an extra ~270 MiB process we never use.
        env = {**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false", "MLFLOW_DISABLE_TELEMETRY": "true",
               **self.extra_env}
        self._process.spawn(argv, env)
        return self


def write_ray_token(path: str | os.PathLike) -> Path:
    """A fresh random Ray auth token file (owner-only), as RAY_AUTH_TOKEN_PATH expects."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(secrets.token_hex(32) + "\n")
    return path


class RayHead(_Service):
    """``ray start --head --block`` with every port chosen free on 127.0.0.1 and the dashboard (Ray Jobs)
    on 127.0.0.1. Stopped by SIGTERM to its own process group (never ``ray stop``, which kills every
    Ray on the machine). Auth: ``auth_token_path`` or a fresh token file under ``temp_dir``.

    For a multi-node cluster on one machine give ``node_ip`` another loopback address (127.0.0.2, ...):
    Ray then runs in cluster mode (``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=1``, which would rewrite
    127.0.0.1 to the routable address) and :class:`RayWorkerNode` processes can join it.
    ``extra_args`` go to ``ray start`` (e.g. ``--num-gpus=0``), ``extra_env`` to its environment;
    ``gcs_port``: the GCS port, where it must be known before the start (e.g. for an autoscaler config
    that names it), else one is chosen free; ``dashboard_port`` fixes the Jobs API's port (e.g. Ray's
    usual 8265) instead of a free one."""

    def __init__(self, temp_dir: str | os.PathLike, num_cpus: int = 2, auth_token_path: str | os.PathLike | None = None,
                 start_timeout_s: float = 120.0, node_ip: str = LOOPBACK, extra_args: list[str] = (),
                 extra_env: dict[str, str] | None = None, gcs_port: int | None = None,
                 dashboard_port: int | None = None):
        # Ray puts unix sockets under temp_dir; keep it short (AF_UNIX paths are limited to 107 bytes).
        self.temp_dir = Path(temp_dir).resolve()
        self.num_cpus = num_cpus
        self.auth_token_path = Path(auth_token_path) if auth_token_path else self.temp_dir / "auth_token"
        self.start_timeout_s = start_timeout_s
        self.node_ip = node_ip
        self.extra_args, self.extra_env = list(extra_args), dict(extra_env or {})
        self.gcs_port: int | None = gcs_port
        self.dashboard_port: int | None = None
        self._fixed_dashboard_port = dashboard_port
        self._process = ManagedProcess("ray head", self.temp_dir / "ray-head.log")

    def __repr__(self) -> str:
        return f"RayHead(address={self.gcs_port and self.address!r}, temp_dir={str(self.temp_dir)!r})"

    @property
    def address(self) -> str:
        if self.gcs_port is None:
            raise ServiceError("RayHead is not started")
        return f"{self.node_ip}:{self.gcs_port}"

    @property
    def dashboard_url(self) -> str:
        if self.dashboard_port is None:
            raise ServiceError("RayHead is not started")
        return f"http://{self.node_ip}:{self.dashboard_port}"

    def env(self) -> dict[str, str]:
        """What a client needs: ``RAY_ADDRESS`` (the dashboard, for Ray Jobs) and the token file."""
        return {"RAY_ADDRESS": self.dashboard_url, "RAY_AUTH_TOKEN_PATH": str(self.auth_token_path)}

    def _auth_headers(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.auth_token_path.read_text().strip()}"}

    def start(self) -> RayHead:
        self.temp_dir.mkdir(parents=True, exist_ok=True)
        if not (self.auth_token_path.exists() and self.auth_token_path.read_text().strip()):
            write_ray_token(self.auth_token_path)
        names = ["port", "dashboard-port", "ray-client-server-port", "node-manager-port", "object-manager-port",
                 "dashboard-agent-listen-port", "dashboard-agent-grpc-port", "runtime-env-agent-port",
                 "metrics-export-port"]
        chosen = free_ports(len(names) + 2)
        if self.gcs_port:
            chosen[0] = self.gcs_port
        if self._fixed_dashboard_port:
            chosen[names.index("dashboard-port")] = self._fixed_dashboard_port
        ports = dict(zip(names, chosen))
        # Ray's own metric ports are fixed (44217, 44227) unless set through the environment; a second
        # cluster on the same host (a test session's local Ray, a user's) would otherwise collide there.
        metric_ports = chosen[len(names):]
        argv = [venv_bin("ray"), "start", "--head", f"--num-cpus={self.num_cpus}",
                f"--dashboard-host={self.node_ip}", "--include-dashboard=true", f"--temp-dir={self.temp_dir}"]
        argv += [f"--{name}={port}" for name, port in ports.items()]
        env = {**ray_node_env(self.node_ip, self.auth_token_path),
               "AUTOSCALER_METRIC_PORT": str(metric_ports[0]), "DASHBOARD_METRIC_PORT": str(metric_ports[1]),
               **self.extra_env}
        self._process.spawn(ray_start_argv(argv, self.node_ip, chosen) + self.extra_args, env)
        self.gcs_port, self.dashboard_port = ports["port"], ports["dashboard-port"]
        try:
            # The Jobs API answering 200 with our token means the dashboard, GCS and auth are all up.
            self._process.wait_until(
                lambda: http_status(self.dashboard_url + "/api/jobs/", self._auth_headers()) == 200,
                self.start_timeout_s, "serving the Jobs API")
            # Jobs are handed to the head node's agent: until it listens, a submission is refused.
            agent_port = ports["dashboard-agent-listen-port"]
            self._process.wait_until(lambda: port_open(self.node_ip, agent_port), self.start_timeout_s,
                                     "running its job agent")
        except BaseException:
            self.stop()
            raise
        log.info("Ray head ready: gcs %s, dashboard %s", self.address, self.dashboard_url)
        return self


def ray_node_env(node_ip: str, auth_token_path: Path) -> dict[str, str]:
    """The environment of a ``ray start`` on this machine: loopback-only single node at 127.0.0.1,
    cluster mode on any other loopback address (see :class:`RayHead`), this interpreter's folder first
    on ``PATH``."""
    # This environment's interpreter first on PATH: a job's `python` entrypoint has the package's dependencies.
    path = os.pathsep.join([str(Path(sys.executable).parent), os.environ.get("PATH", "")])
    env = {**os.environ, "PATH": path, "RAY_USAGE_STATS_ENABLED": "0",
           "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0" if node_ip == LOOPBACK else "1",
           "RAY_AUTH_TOKEN_PATH": str(auth_token_path),
           # SIGTERM would otherwise drain the node for up to 30 s (meant for Serve on Kubernetes).
           "RAY_GRACEFUL_SHUTDOWN_DRAIN_TIMEOUT_S": "0"}
    env.pop("RAY_ADDRESS", None)
    return env


def ray_start_argv(argv: list[str], node_ip: str, taken: Collection[int]) -> list[str]:
    """``argv`` plus what every node started here needs: blocking (stopped through its own process),
    no usage stats, its own address and a free worker port range apart from the node's other ports
    (``taken``; Ray refuses to start when the range holds one of them)."""
    min_worker, max_worker = free_port_range(100, avoid=taken)
    return argv + ["--block", "--disable-usage-stats", f"--node-ip-address={node_ip}",
                   f"--min-worker-port={min_worker}", f"--max-worker-port={max_worker}"]


class RayWorkerNode(_Service):
    """``ray start --address=HEAD --block`` joining a :class:`RayHead` started with another loopback
    ``node_ip``: a worker node of a multi-node cluster on this machine, with its own free ports.
    ``extra_args`` declare its resources (``--num-gpus=1``, ``--labels=...``). :attr:`node_id` is its Ray
    node id once started."""

    def __init__(self, head: RayHead, node_ip: str, num_cpus: int = 1, extra_args: list[str] = (),
                 start_timeout_s: float = 120.0):
        if head.node_ip == LOOPBACK or node_ip == LOOPBACK:
            raise ServiceError("a worker node needs a head and an address in 127.0.0.0/8 other than 127.0.0.1")
        self.head, self.node_ip, self.num_cpus = head, node_ip, num_cpus
        self.extra_args = list(extra_args)
        self.start_timeout_s = start_timeout_s
        self.node_id: str | None = None
        self._process = ManagedProcess(f"ray node {node_ip}", head.temp_dir / f"ray-node-{node_ip}-{id(self)}.log")

    def start(self) -> RayWorkerNode:
        names = ["node-manager-port", "object-manager-port", "dashboard-agent-listen-port",
                 "dashboard-agent-grpc-port", "runtime-env-agent-port", "metrics-export-port"]
        argv = [venv_bin("ray"), "start", f"--address={self.head.address}", f"--num-cpus={self.num_cpus}"]
        chosen = free_ports(len(names))
        argv += [f"--{name}={port}" for name, port in zip(names, chosen)]
        before = self._alive_nodes()
        self._process.spawn(ray_start_argv(argv, self.node_ip, chosen) + self.extra_args,
                            {**ray_node_env(self.node_ip, self.head.auth_token_path), **self.head.extra_env})
        try:
            self._process.wait_until(lambda: bool(self._alive_nodes() - before), self.start_timeout_s,
                                     "joining the cluster")
        except BaseException:
            self.stop()
            raise
        (self.node_id,) = self._alive_nodes() - before
        log.info("Ray node %s (%s) joined %s", self.node_ip, self.node_id, self.head.address)
        return self

    def stop(self) -> None:
        # A worker node has nothing to flush (the head holds the cluster's state): do not wait long.
        self._process.stop(timeout_s=5.0)

    def _alive_nodes(self) -> set[str]:
        """Ids of the head's live nodes at this node's address (from the dashboard's node list)."""
        request = urllib.request.Request(self.head.dashboard_url + "/api/v0/nodes?limit=1000",
                                         headers=self.head._auth_headers())
        try:
            with urllib.request.urlopen(request, timeout=5) as response:
                nodes = json.load(response)["data"]["result"]["result"]
        except OSError:
            return set()
        return {n["node_id"] for n in nodes if n["state"] == "ALIVE" and n["node_ip"] == self.node_ip}

    def raylet_pid(self) -> int:
        """The pid of this node's raylet (a child of its ``ray start`` process)."""
        for proc in Path("/proc").iterdir():
            if not proc.name.isdigit():
                continue
            try:
                argv = (proc / "cmdline").read_bytes().split(b"\0")
            except OSError:
                continue
            if argv and argv[0].endswith(b"/raylet") and f"--node_ip_address={self.node_ip}".encode() in argv \
                    and os.getpgid(int(proc.name)) == self.pid:
                return int(proc.name)
        raise ServiceError(f"no raylet of node {self.node_ip} in process group {self.pid}")
