"""``marepo serve s3|mlflow|ray``: run a local S3 server (SeaweedFS), MLflow server or Ray head (Ray Jobs)
in the foreground."""

from __future__ import annotations

import os
import signal
import sys
import tempfile
import threading
from pathlib import Path

from orchestration.cli_args import DEFAULT_JOBS_ADDRESS, HelpFormatter, UserError

_SECRET_NOTE = ("The S3 secret key is printed once, to this terminal only, because you asked for the server; "
                "it is not written to any file or log. Keep it out of shell history and shared logs.")
_S3_DESCRIPTION = (_SECRET_NOTE[:-1] + " (unless --keep-credentials). Data persists in --data across restarts; "
                   "the credentials are new on every start unless --keep-credentials.")


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "serve", help="run a local S3 server, MLflow server or Ray head until Ctrl-C", formatter_class=HelpFormatter,
        description="Start a service on 127.0.0.1, print the `export` lines that point marepo at it, and "
                    "keep it running until Ctrl-C (then stop it cleanly).")
    sub = parser.add_subparsers(dest="service", metavar="SERVICE", required=True)

    s3 = sub.add_parser(
        "s3", help="SeaweedFS S3 server with fresh random credentials and one bucket",
        formatter_class=HelpFormatter, description=_S3_DESCRIPTION)
    s3.add_argument("--data", required=True, metavar="DIR", help="folder for the server's data and log")
    s3.add_argument("--bucket", default="marepo", help="bucket to create (if missing)")
    s3.add_argument("--keep-credentials", action="store_true",
                    help="use AWS_ACCESS_KEY_ID/AWS_SECRET_ACCESS_KEY from this environment instead of fresh "
                         "random ones (then the secret is not printed)")
    s3.set_defaults(func=_serve_s3)

    mlflow = sub.add_parser(
        "mlflow", help="MLflow tracking server: SQLite store and proxied artifacts in one folder",
        formatter_class=HelpFormatter)
    mlflow.add_argument("--dir", required=True, metavar="DIR",
                        help="folder for mlflow.db, the artifacts and the server log")
    mlflow.add_argument("--port", type=int, default=0, help="port on 127.0.0.1 (0 = any free port)")
    mlflow.set_defaults(func=_serve_mlflow)

    ray = sub.add_parser(
        "ray", help="a Ray head on 127.0.0.1 with its dashboard and Jobs API, for `marepo submit`",
        formatter_class=HelpFormatter,
        description="A one-machine Ray cluster to submit jobs to: loopback only, token auth with the token "
                    "in ~/.ray/auth_token (or the file $RAY_AUTH_TOKEN_PATH names; made if missing, reused "
                    "if there), where `marepo submit`, `marepo jobs` and `ray job` read it. Jobs run with "
                    "this environment's python and see this machine's files.")
    ray.add_argument("--dir", default=str(Path(tempfile.gettempdir()) / f"marepo-ray-head-{os.getuid()}"),
                     metavar="DIR", help="Ray's temp folder: sessions, logs, sockets (keep the path short)")
    ray.add_argument("--num-cpus", type=int, default=os.cpu_count() or 1, help="CPUs the head offers to tasks")
    ray.add_argument("--port", type=int, default=int(DEFAULT_JOBS_ADDRESS.rsplit(":", 1)[1]),
                     help="dashboard / Jobs API port on 127.0.0.1 (0 = any free port)")
    ray.set_defaults(func=_serve_ray)


def wait_for_interrupt(service) -> int:
    """Block until Ctrl-C/SIGTERM (returns 0) or until the service dies on its own (returns 1)."""
    stop = threading.Event()
    previous = signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        while not stop.wait(1.0):
            if not service.running():
                print(f"error: the server exited on its own; see {service.log_path}", file=sys.stderr)
                return 1
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, previous)
    return 0


def _serve_s3(args) -> int:
    # Imported when the command runs, not for --help: it loads boto3.
    from orchestration.services import SeaweedS3Server
    keys = {}
    if args.keep_credentials:
        keys = {"access_key": os.environ.get("AWS_ACCESS_KEY_ID"), "secret_key": os.environ.get("AWS_SECRET_ACCESS_KEY")}
        if not all(keys.values()):
            raise UserError("--keep-credentials needs AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY set")
    with SeaweedS3Server(Path(args.data), bucket=args.bucket, **keys) as server:
        print(f"SeaweedFS S3 at {server.endpoint_url}, bucket {server.bucket!r}. In another shell:\n")
        for name, value in server.env().items():
            if args.keep_credentials and name in ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY"):
                continue
            print(f"export {name}={value}")
        note = "" if args.keep_credentials else _SECRET_NOTE
        print(f"\nthen use --storage s3://{server.bucket}/runs (or run.storage). {note}")
        print("Ctrl-C stops the server.", flush=True)
        code = wait_for_interrupt(server)
    print("stopped.")
    return code


def _serve_mlflow(args) -> int:
    from orchestration.services import MlflowServer  # as in _serve_s3
    folder = Path(args.dir).resolve()
    with MlflowServer(f"sqlite:///{folder / 'mlflow.db'}", str(folder / "artifacts"), port=args.port or None,
                      log_dir=folder) as server:
        print(f"MLflow at {server.tracking_uri} (UI and API). In another shell:\n")
        print(f"export MLFLOW_TRACKING_URI={server.tracking_uri}")
        print(f"\nor pass --mlflow-uri {server.tracking_uri}. Ctrl-C stops the server.", flush=True)
        code = wait_for_interrupt(server)
    print("stopped.")
    return code


def _serve_ray(args) -> int:
    from orchestration.ray_auth import TOKEN_ENV, TOKEN_PATH_ENV, ray_home_token_path  # as in _serve_s3
    from orchestration.services import RayHead
    if os.environ.get(TOKEN_ENV, "").strip():
        raise UserError(f"{TOKEN_ENV} is set: the head keeps its token in a file (~/.ray/auth_token or "
                        f"${TOKEN_PATH_ENV}); unset {TOKEN_ENV} here and in the shells that submit")
    path_env = os.environ.get(TOKEN_PATH_ENV, "").strip()
    token = Path(path_env).expanduser() if path_env else ray_home_token_path()
    made = not (token.is_file() and token.read_text().strip())
    with RayHead(args.dir, num_cpus=args.num_cpus, auth_token_path=token, dashboard_port=args.port or None) as head:
        print(f"Ray head at {head.address}: dashboard and Jobs API at {head.dashboard_url}, "
              f"{args.num_cpus} CPUs, logs in {args.dir}.")
        print(f"Auth token {'made in' if made else 'read from'} {token}: marepo submit, marepo jobs and "
              "ray job read it there. In another shell:\n")
        print(f"export RAY_ADDRESS={head.dashboard_url}")
        print(f"\nor pass --address {head.dashboard_url}, e.g. marepo submit configs/demo.yaml --address "
              f"{head.dashboard_url}")
        print(f"Ctrl-C (or kill -TERM {os.getpid()}) stops the head and every job on it.", flush=True)
        code = wait_for_interrupt(head)
    print("stopped.")
    return code
