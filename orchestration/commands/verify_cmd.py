"""``marepo verify RUN [--deep]``: do the finished stages' objects still match their manifests?"""

from __future__ import annotations

import sys
from pathlib import Path

from orchestration.cli_args import HelpFormatter, UserError
from pipelines.store.run_config import CONFIG_KEY


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "verify", help="check a run's stored objects against the stages' manifests (sizes; --deep: sha256)",
        formatter_class=HelpFormatter,
        description="Read-only. Lists every damaged or missing object and unit marker of the finished "
                    "stages and the units a rerun of `marepo run` would redo. Exit code 1 when something "
                    "is damaged. A plain rerun checks sizes; damage that keeps the size (found by --deep) "
                    "is redone by a rerun with --set <stage>.verify=checksum.")
    parser.add_argument("run", help="the run folder (a path, file://... or s3://bucket/prefix/<run>), or a "
                                    "preset / YAML config whose run.storage and run.name name it")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="config overrides when RUN is a config (e.g. run.name=...)")
    parser.add_argument("--deep", action="store_true", help="also compare every object's sha256 (reads all bytes)")
    parser.set_defaults(func=_verify)


def run_storage_of(text: str, overrides: list[str]):
    """The Storage of a run folder named by its URI, or by a config (preset name or YAML file)."""
    # Imported when the command runs, not for --help: pyarrow, and pipelines.config's stages (torch).
    from pipelines.config import PRESET_DIR, load_config
    from pipelines.store.storage import Storage
    is_config = text.endswith((".yaml", ".yml")) or (not Path(text).is_dir() and (PRESET_DIR / f"{text}.yaml").is_file())
    if not is_config:
        return Storage.from_uri(text)
    cfg = load_config(text, overrides)
    return Storage.from_uri(cfg.run.storage).child(cfg.run.name)


def _verify(args) -> int:
    from pipelines.store.verify import check_run, format_checks  # as in run_storage_of
    storage = run_storage_of(args.run, args.overrides)
    if not storage.exists(CONFIG_KEY):
        raise UserError(f"{storage.uri_of('')}: not a run folder (no config.yaml)")
    checks = check_run(storage, deep=args.deep)
    sys.stdout.write(format_checks(checks, storage.uri_of(""), args.deep))
    return 0 if all(c.ok for c in checks) else 1
