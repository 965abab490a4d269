"""``marepo datasets validate PATH|s3://...``: check a dataset or scene and list every problem as
``file:line: message`` (an S3 dataset is checked as Ray tasks, one scene each);
``marepo datasets upload LOCAL_DIR s3://...``: copy a dataset to object storage, resumable."""

from __future__ import annotations

import json
import os
import sys

from orchestration.cli_args import HelpFormatter


def register(subparsers) -> None:
    parser = subparsers.add_parser("datasets", help="dataset tools (validation, upload to S3)",
                                   formatter_class=HelpFormatter)
    sub = parser.add_subparsers(dest="datasets_command", metavar="ACTION", required=True)
    validate = sub.add_parser("validate", help="check a dataset root or one scene; exit code 1 on problems",
                              formatter_class=HelpFormatter)
    validate.add_argument("path", help="dataset root or scene folder, or s3://bucket/prefix of a dataset root")
    validate.add_argument("--layout", choices=["mapfree", "dsac"], default=None, help="layout (default: detect)")
    validate.add_argument("--split", choices=["train", "val", "test"], default="",
                          help="only this split of a Map-free extraction root (default: every split)")
    validate.add_argument("--ray-address", metavar="ADDR", default=os.environ.get("RAY_ADDRESS", ""),
                          help="Ray cluster for an s3:// dataset (default: $RAY_ADDRESS, else a local Ray)")
    validate.add_argument("--json", action="store_true", help="print a JSON report instead of one line per problem")
    validate.set_defaults(func=_validate)
    upload = sub.add_parser("upload", help="copy a local dataset folder to s3://bucket/prefix (skips objects "
                                           "already there with the same size and checksum)",
                            formatter_class=HelpFormatter)
    upload.add_argument("local_dir", help="dataset root on this machine")
    upload.add_argument("uri", help="destination s3://bucket/prefix (credentials and endpoint: AWS_* variables)")
    upload.add_argument("--workers", type=int, default=16, help="parallel uploads")
    upload.add_argument("--quiet", action="store_true", help="print the summary only, not one line per object")
    upload.set_defaults(func=_upload)


def _validate(args) -> int:
    # Imported when the command runs, not for --help: Ray, pyarrow and the stages' configs are heavy.
    if args.path.startswith("s3://"):
        from orchestration.dataset_tasks import validate_on_ray
        from pipelines.config import RayConfig
        problems = validate_on_ray(args.path, args.layout, args.split, RayConfig(address=args.ray_address))
    else:
        from marepo.datasets.validate import validate_dataset
        from pipelines.store.storage import Storage
        problems = validate_dataset(Storage.from_uri(args.path).uri, args.layout, args.split)  # path or file://
    if args.json:
        print(json.dumps({"path": args.path, "ok": not problems, "problems": [p.to_dict() for p in problems]},
                         indent=2))
    else:
        for problem in problems:
            print(problem)
        print(f"{args.path}: {'OK' if not problems else f'{len(problems)} problem(s)'}", file=sys.stderr)
    return 1 if problems else 0


def _upload(args) -> int:
    # Imported when the command runs, not for --help: it loads pyarrow and boto3.
    from pipelines.stages.dataset_upload import upload_dataset

    def show(action: str, key: str, size: int) -> None:
        if not args.quiet:
            print(f"{action:<8} {key} ({size} bytes)")

    report = upload_dataset(args.local_dir, args.uri, args.workers, show)
    print(report.summary(args.uri))
    return 0
