"""``marepo datasets validate PATH|s3://...``: check a dataset or scene and list every problem as
``file:line: message`` (an S3 dataset is checked as Ray tasks, one scene each);
``marepo datasets upload LOCAL_DIR s3://...``: copy a dataset to object storage, resumable;
``marepo datasets orientation --head HEAD.pt --scene DIR``: which way the head's portrait frames were turned."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

from orchestration.cli_args import HelpFormatter, user_errors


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
    orientation = sub.add_parser(
        "orientation", formatter_class=HelpFormatter,
        help="which way a head's portrait mapping frames were turned (landscape_ccw, landscape_cw, native)",
        description="Reads the scene's mapping frames under each orientation (image, K and pose turned "
                    "together), runs encoder + head, and prints the share of cells whose scene coordinate "
                    "reprojects within --threshold px under the ground-truth pose; the best is the "
                    "direction the head was mapped with (set preprocess.orientation to it).")
    orientation.add_argument("--head", required=True, type=Path, help="ACE head of the scene (official format)")
    orientation.add_argument("--scene", required=True, type=Path, help="the head's scene folder (portrait frames)")
    orientation.add_argument("--encoder", type=Path, default=None,
                             help="ACE encoder (default: <run>/encoder/encoder.pt of the run the head belongs to)")
    orientation.add_argument("--short-side", type=int, default=480, help="shorter image side fed to the encoder")
    orientation.add_argument("--frames", type=int, default=20, help="mapping frames used, spread over the scan")
    orientation.add_argument("--threshold", type=float, default=10.0, help="reprojection threshold, pixels")
    orientation.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N")
    orientation.set_defaults(func=_orientation)


def _validate(args) -> int:
    # Imported when the command runs, not for --help: Ray, pyarrow and the stages' configs are heavy.
    if args.path.startswith("s3://"):
        from orchestration.dataset_tasks import validate_on_ray
        from pipelines.config import RayConfig
        report = validate_on_ray(args.path, args.layout, args.split, RayConfig(address=args.ray_address))
    else:
        from marepo.datasets.validate import validation_report
        from pipelines.store.storage import Storage
        report = validation_report(Storage.from_uri(args.path).uri, args.layout, args.split)  # path or file://
    problems = report.problems
    if args.json:
        print(json.dumps({"path": args.path, **report.to_dict()}, indent=2))
    else:
        for problem in problems:
            print(problem)
        for line in report.summary_lines():  # what was checked, so that "OK" says of what
            print(line, file=sys.stderr)
        print(f"{args.path}: {'OK' if not problems else f'{len(problems)} problem(s)'}", file=sys.stderr)
    return 1 if problems else 0


def _orientation(args) -> int:
    # Imported when the command runs, not for --help: the networks load torch.
    from marepo.checkpoints import load_ace_encoder, load_ace_head
    from marepo.device import pick_device
    from marepo.orientation_check import check_orientation
    from pipelines.stages.localize import default_encoder_path
    with user_errors(ValueError, FileNotFoundError):
        if not Path(args.head).is_file():
            raise FileNotFoundError(f"{args.head}: no such head file")
        encoder_path = args.encoder or default_encoder_path(args.head)
        for what, path in (("head", args.head), ("encoder", encoder_path)):
            if not Path(path).is_file():
                raise FileNotFoundError(f"{path}: no such {what} file")
        result = check_orientation(args.scene, load_ace_encoder(encoder_path), load_ace_head(args.head),
                                   args.short_side, args.frames, args.threshold, pick_device(args.device))
    for name, share in result.shares.items():
        print(f"{name:<14} {100 * share:5.1f} % of cells within {result.threshold_px:g} px")
    print(f"the head was mapped with: {result.trained_with} ({result.frames} mapping frames)")
    return 0


def _upload(args) -> int:
    # Imported when the command runs, not for --help: it loads pyarrow and boto3.
    from pipelines.stages.dataset_upload import upload_dataset

    def show(action: str, key: str, size: int) -> None:
        if not args.quiet:
            print(f"{action:<8} {key} ({size} bytes)")

    report = upload_dataset(args.local_dir, args.uri, args.workers, show)
    print(report.summary(args.uri))
    return 0
