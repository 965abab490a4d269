"""``marepo serve s3|mlflow``: run a local S3 server (SeaweedFS) or MLflow server in the foreground."""

from __future__ import annotations

import os
import signal
import sys
import threading
from pathlib import Path

from orchestration.cli_args import HelpFormatter, UserError

_SECRET_NOTE = ("The S3 secret key is printed once, to this terminal only, because you asked for the server; "
                "it is not written to any file or log. Keep it out of shell history and shared logs.")
_S3_DESCRIPTION = (_SECRET_NOTE[:-1] + " (unless --keep-credentials). Data persists in --data across restarts; "
                   "the credentials are new on every start unless --keep-credentials.")


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "serve", help="run a local S3 or MLflow server until Ctrl-C", formatter_class=HelpFormatter,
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
