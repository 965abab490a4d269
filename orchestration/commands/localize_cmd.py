"""``marepo localize``: poses for a folder of new images, given a map (ACE head) and a regressor."""

from __future__ import annotations

import tempfile
from pathlib import Path

from orchestration.cli_args import HelpFormatter, user_errors


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "localize", help="poses for a folder of images from an ACE head and a marepo regressor",
        formatter_class=HelpFormatter,
        description="Writes OUT/poses.txt in the method's official format (marepo: name qw qx qy qz tx ty tz "
                    "r_err t_err; ace: the same plus the inlier count; world-to-camera, errors nan: no ground "
                    "truth) and OUT/submission.txt (Map-free: frame_path qw qx qy qz tx ty tz confidence, "
                    "world-to-camera). The image settings (--short-side, --orientation, --precision, "
                    "--encoder) and RANSAC's come from the run the head belongs to (<run>/config.yaml beside "
                    "<run>/heads/<scene>/<dir>.pt: what its evaluate stage used), each flag given overrides "
                    "its value, and the settings used are printed; a head outside a run needs all four "
                    "flags. Under orientation landscape portrait images are turned for the networks (as the "
                    "released weights expect) and their poses turned back.")
    parser.add_argument("--images", required=True, type=Path, help="folder of .jpg/.png images")
    parser.add_argument("--head", required=True, type=Path, help="ACE head file of the scene (official format)")
    parser.add_argument("--regressor", default=None,
                        help="marepo regressor: a released marepo*.pt, this project's regressor.pt, or a "
                             "registered model, e.g. models:/marepo-regressor@champion (required for --method marepo)")
    parser.add_argument("--mlflow-uri", metavar="URI", default=None,
                        help="tracking server of a models:/ regressor; beats $MLFLOW_TRACKING_URI; "
                             "default: the local store ./runs/mlflow.db")
    parser.add_argument("--method", choices=["marepo", "ace"], default="marepo",
                        help="marepo (the regressor) or ace (RANSAC on the head's scene coordinates)")
    parser.add_argument("--mapfree-submission", type=Path, default=None, metavar="OUT.zip",
                        help="add this scene's pose_sXXXXX.txt to a Map-free leaderboard zip (--images is the "
                             "scene's seq1 folder; run once per scene)")
    parser.add_argument("--orientation", choices=["landscape_ccw", "landscape_cw", "native"], default=None,
                        help="how portrait images are turned for the networks (90 deg counter-clockwise, "
                             "clockwise, or not at all; default: preprocess.orientation of the head's run; "
                             "`marepo datasets orientation` tells which one a head was mapped with)")
    calib = parser.add_mutually_exclusive_group(required=True)
    calib.add_argument("--intrinsics", type=Path,
                       help="Map-free intrinsics.txt, or a file with one 3x3 K (9 numbers) or one focal length")
    calib.add_argument("--focal", type=float, help="focal length in pixels; principal point at the image centre")
    parser.add_argument("--encoder", type=Path, default=None,
                        help="ACE encoder file (default: <run>/encoder/encoder.pt of the head's run)")
    parser.add_argument("--out", required=True, type=Path, help="output folder")
    parser.add_argument("--short-side", type=int, default=None,
                        help="shorter image side fed to the encoder (default: preprocess.short_side of the head's run)")
    parser.add_argument("--precision", choices=["auto", "fp32", "bf16", "fp16"], default=None,
                        help="encoder + head precision (default: evaluate.precision of the head's run)")
    parser.add_argument("--batch-size", type=int, default=8, help="images per forward pass")
    parser.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N")
    parser.set_defaults(func=_localize)


def _localize(args) -> int:
    # Imported when the command runs, not for --help: the networks load torch.
    from pipelines.stages.localize import localize_folder, resolve_settings
    # A bad image folder, head, regressor or calibration (ConfigError, DatasetError and CheckpointError
    # are ValueErrors).
    with user_errors(ValueError, FileNotFoundError), tempfile.TemporaryDirectory() as tmp:
        settings = resolve_settings(args.head, args.short_side, args.orientation, args.precision, args.encoder)
        print("\n".join(settings.describe()), flush=True)
        regressor = _regressor_file(args, Path(tmp)) if args.regressor else None
        written = localize_folder(args.images, args.head, regressor, args.out, settings, args.intrinsics,
                                  args.focal, args.batch_size, args.device, args.method, args.mapfree_submission)
    for what, path in written.items():
        print(f"{what}: {path}")
    return 0


def _regressor_file(args, tmp: Path) -> Path:
    """``--regressor`` as a local file: a ``models:/`` URI is downloaded from the registry."""
    if not args.regressor.startswith("models:/"):
        return Path(args.regressor)
    # Imported only for a models:/ URI: the registry loads MLflow.
    from orchestration.registry import resolve_regressor
    from orchestration.runtime import apply_mlflow_env, resolve_mlflow_uri
    from pipelines.config import RunConfig, TrackingConfig
    tracking_cfg = TrackingConfig()
    apply_mlflow_env(tracking_cfg, args.mlflow_uri)
    return resolve_regressor(args.regressor, resolve_mlflow_uri(tracking_cfg, RunConfig().storage, create=False), tmp)
