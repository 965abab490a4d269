"""``marepo verify RUN [--deep]``: do the finished stages' objects (and the registered model) still match
their manifests?"""

from __future__ import annotations

import sys
from pathlib import Path

import yaml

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
    parser.add_argument("--mlflow-uri", metavar="URI", default=None,
                        help="tracking server holding the run's registered model; beats $MLFLOW_TRACKING_URI; "
                             "default: the run's (its config.yaml, else <storage>/mlflow.db)")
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
    checks = check_run(storage, deep=args.deep, external=_registry_check(storage, args.mlflow_uri))
    sys.stdout.write(format_checks(checks, storage.uri_of(""), args.deep))
    return 0 if all(c.ok for c in checks) else 1


def _registry_check(storage, mlflow_uri: str | None):
    """The check of the run's registry entries against its tracking store, or None (entries then show
    as not checked) when the run's config.yaml cannot be read."""
    # Imported when the command runs: MLflow, and pipelines.config's stages (torch).
    from orchestration import registry
    from orchestration.runtime import apply_mlflow_env, tracking_uri_for
    from pipelines.config import config_from_dict
    try:
        cfg = config_from_dict(yaml.safe_load(storage.read_bytes(CONFIG_KEY)))
    except (yaml.YAMLError, ValueError, TypeError, AttributeError):
        return None
    cfg.run.storage = storage.uri_of("").rstrip("/").rsplit("/", 1)[0]  # where the run folder is now
    apply_mlflow_env(cfg.mlflow, mlflow_uri)
    tracking_uri = tracking_uri_for(cfg, storage)
    return lambda row: registry.entry_problem(tracking_uri, row)
