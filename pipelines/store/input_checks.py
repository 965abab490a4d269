"""Checks of a run's inputs and storage that need neither Ray nor MLflow (the first half of ``marepo
preflight``): every dataset lists and holds the scenes the config names, and each scene the run uses
parses as the stages will parse it (its text files in full, :data:`IMAGES_PER_SCAN` images per scan
decoded: :func:`pipelines.stages.dataset_validation.check_scene_sample`, scenes in parallel; not the
scenes this run's finished heads read with the same files, so a rerun reads no scene file); the
encoder exists and loads, so does the regressor's ``regressor.init`` (in the configured architecture),
the storage root is writable. Each problem is one line naming the setting and the root cause; nothing
is written anywhere except one probe object on object storage, deleted again.
"""

from __future__ import annotations

import os
import uuid
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

from marepo.checkpoints import load_ace_encoder
from marepo.datasets import DatasetError
from marepo.regressor.checkpoint import init_state_dict
from marepo.weights_path import weights_location
from pipelines.stages.dataset_validation import check_scene_sample
from pipelines.stages.map_stage import scenes_read_by_heads
from pipelines.store.dataset_source import DatasetSource, RunDatasets
from pipelines.store.input_files import InputFileError, is_remote, open_input_file
from pipelines.store.storage import LocalStorage, Storage, describe_error
from pipelines.store.units import resolve_scenes

PROBE_FOLDER = "_preflight"
# Images decoded per scan of each scene (first, middle, last): corrupt files anywhere are the units'
# to find (and quarantine); a dataset that is wrong throughout is found here, in seconds.
IMAGES_PER_SCAN = 3
# Scenes checked at once: S3 round trips dominate (a few small objects per scene).
SCENE_CHECK_THREADS = 16
# Problems listed per scene, and in all, before "... and N more" (`marepo datasets validate` lists all).
SHOWN_PROBLEMS = 5, 20


@dataclass
class InputReport:
    """What the checks found: ``problems`` (each a reason the run cannot work), ``lines`` (what was
    checked, for the plan), and the scenes the stages would work on (empty when unknown)."""

    problems: list[str] = field(default_factory=list)
    lines: list[str] = field(default_factory=list)
    train_scenes: list[str] = field(default_factory=list)
    eval_scenes: list[str] = field(default_factory=list)


def _shown(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def _local_missing(location: str) -> str:
    """Why a local dataset root cannot be listed ('' when it is a folder; S3 roots are listed instead)."""
    storage = Storage.from_uri(location)
    if not isinstance(storage, LocalStorage):
        return ""
    if not storage.root.exists():
        return f"{storage.root}: no such folder"
    return "" if storage.root.is_dir() else f"{storage.root}: not a folder"


def _check_dataset(setting: str, source_uri: str, make_source, report: InputReport) -> DatasetSource | None:
    try:
        if missing := _local_missing(source_uri):
            report.problems.append(f"{setting}: {missing}")
            return None
        source = make_source()
        count = len(source.scene_ids())
    except (DatasetError, OSError, ValueError) as exc:  # a listing error: bad URI, no bucket, no access
        report.problems.append(f"{setting}: {_shown(exc)}")
        return None
    except Exception as exc:  # noqa: BLE001 - botocore's endpoint and credential errors have no common base
        report.problems.append(f"{setting}: {source_uri}: cannot list ({describe_error(exc)})")
        return None
    report.lines.append(f"{setting}: {source.storage.uri} ({source.found.layout}): {count} scenes")
    return source


def check_datasets(cfg, report: InputReport, datasets: RunDatasets | None = None) -> None:
    """``run.dataset`` and every ``run.eval_datasets`` entry list, and hold the scenes named (``datasets``:
    the run's, whose listings the stages then reuse; a new one when not given)."""
    run_cfg = cfg.run
    datasets = datasets or RunDatasets(run_cfg)
    ok = _check_dataset("run.dataset", run_cfg.dataset, lambda: datasets.main, report) is not None
    for extra in run_cfg.eval_datasets:
        setting = f"run.eval_datasets {extra.name}"
        ok = _check_dataset(setting, extra.path, lambda e=extra: datasets.extra[e.name], report) is not None and ok
    if not ok:
        return
    try:
        report.train_scenes, report.eval_scenes = resolve_scenes(run_cfg, datasets)
    except ValueError as exc:
        report.problems.append(_shown(exc))
        return
    check_scene_files(cfg, datasets, report)


def check_scene_files(cfg, datasets: RunDatasets, report: InputReport) -> None:
    """Every scene the run uses parses (:func:`check_scene_sample`), from the listing already taken;
    except the scenes whose files finished heads of this run already read unchanged
    (:func:`pipelines.stages.map_stage.scenes_read_by_heads`): a rerun does not read their files again,
    one request per file, to learn what its completed units prove."""
    run_cfg = cfg.run
    wanted = list(dict.fromkeys(report.train_scenes + report.eval_scenes))
    read_before = _scenes_read_by_heads(cfg, datasets, report.train_scenes)
    scenes = [scene for scene in wanted if scene not in read_before]

    def check(scene: str) -> list:
        source = datasets.of_scene(scene)
        try:
            return check_scene_sample(source.unit_payload(run_cfg, scene), source.scene_files(scene), IMAGES_PER_SCAN)
        except Exception as exc:  # noqa: BLE001 - endpoint and credential errors of the S3 client
            return [f"{source.storage.uri_of(source.scene_prefix(scene))}: cannot read ({describe_error(exc)})"]

    with ThreadPoolExecutor(SCENE_CHECK_THREADS) as pool:
        found = dict(zip(scenes, pool.map(check, scenes)))
    bad = {scene: problems for scene, problems in found.items() if problems}
    per_scene, in_all = SHOWN_PROBLEMS
    lines = [f"scene {scene}: {problem}" for scene, problems in bad.items() for problem in problems[:per_scene]]
    total = sum(len(problems) for problems in bad.values())
    report.problems += lines[:in_all]
    if total > min(len(lines), in_all):
        report.problems.append(f"... and {total - min(len(lines), in_all)} more problem(s) in {len(bad)} scene(s): "
                               "`marepo datasets validate DATASET` lists every one")
    unchanged = f"; {len(read_before)} read by this run's finished heads, unchanged since" if read_before else ""
    report.lines.append(f"scenes: {len(scenes)} parsed (text files in full, {IMAGES_PER_SCAN} images per scan "
                        f"decoded), {len(bad)} with problems{unchanged}")


def _scenes_read_by_heads(cfg, datasets: RunDatasets, train_scenes: list[str]) -> set[str]:
    try:
        run_storage = Storage.from_uri(cfg.run.storage).child(cfg.run.name)
    except ValueError:  # run.storage's own check reports it
        return set()
    return scenes_read_by_heads(cfg, run_storage, train_scenes, datasets)


def check_val_scenes(cfg, report: InputReport) -> None:
    """``train.val_scenes`` are training scenes of the run (mapped and generated like them: their shards
    are what validates), refused here rather than at the train stage after the mapping."""
    absent = sorted(set(cfg.train.val_scenes) - set(report.train_scenes))
    if report.train_scenes and absent:
        report.problems.append(f"train.val_scenes: {absent} are not training scenes of {cfg.run.dataset} (its "
                               f"training scenes: {', '.join(report.train_scenes)}); render them (marepo synth) "
                               "or name others")


def _check_weights_file(setting: str, location: str, cfg, load, what: str, report: InputReport) -> None:
    """The weights file of ``setting`` at ``location`` exists (fetched if on S3) and ``load(path)`` takes it."""
    try:
        with open_input_file(location, cfg.run.dataset_cache, cfg.run.dataset_cache_gb) as path:
            load(path)
            size = path.stat().st_size
    except (InputFileError, ValueError) as exc:  # CheckpointError is a ValueError
        report.problems.append(f"{setting}: {_shown(exc)}")
        return
    except Exception as exc:  # noqa: BLE001 - endpoint and credential errors of the S3 client
        report.problems.append(f"{setting}: {location}: cannot read ({describe_error(exc)})")
        return
    report.lines.append(f"{setting}: {location}: {what}, {size / 1e6:.1f} MB")


def check_encoder(cfg, report: InputReport) -> None:
    """``encoder.path`` exists (fetched if on S3) and loads as an ACE encoder in the official format."""
    _check_weights_file("encoder.path", cfg.encoder.location(), cfg, load_ace_encoder, "ACE encoder", report)


def check_regressor_init(cfg, report: InputReport) -> None:
    """``regressor.init`` (a file or an ``s3://`` object; a ``models:/`` entry is the train stage's to
    fetch) exists and holds weights of the configured architecture."""
    _check_weights_file("regressor.init", weights_location(cfg.regressor.init), cfg,
                        lambda path: init_state_dict(path, cfg.regressor),
                        "regressor weights of the configured architecture", report)


def _writable_folder(root: Path) -> str:
    """'' if a run folder can be made under ``root`` (nothing is created to find out), else why not."""
    existing = root.absolute()
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        return f"{existing} is not a folder"
    return "" if os.access(existing, os.W_OK | os.X_OK) else f"{existing} is not writable"


def check_storage(run_cfg, report: InputReport) -> None:
    """``run.storage`` parses and is writable: a local folder by its permissions, object storage by
    writing and deleting a probe object under ``<storage>/_preflight/``."""
    try:
        storage = Storage.from_uri(run_cfg.storage)
    except ValueError as exc:
        report.problems.append(f"run.storage: {_shown(exc)}")
        return
    if isinstance(storage, LocalStorage):
        if why := _writable_folder(storage.root):
            report.problems.append(f"run.storage: {storage.root}: {why}")
            return
    else:
        key = f"{PROBE_FOLDER}/{uuid.uuid4().hex}"
        try:
            storage.write_bytes(key, b"marepo preflight probe\n")
            storage.delete(key)
        except Exception as exc:  # noqa: BLE001 - ClientError (no bucket, denied), endpoint errors
            report.problems.append(f"run.storage: {storage.uri}: not writable ({describe_error(exc)})")
            return
    report.lines.append(f"run.storage: {storage.uri}: writable")


def check_inputs(cfg, *, local_paths: bool = True, datasets: RunDatasets | None = None) -> InputReport:
    """Every check of this module. ``local_paths=False`` (``marepo submit``: the cluster's own paths are
    not visible here) checks only what is on object storage; the job's driver checks the rest.
    ``datasets``: as in :func:`check_datasets`."""
    report = InputReport()
    if local_paths or is_remote(cfg.run.storage):
        check_storage(cfg.run, report)
    paths = [cfg.run.dataset] + [d.path for d in cfg.run.eval_datasets]
    if local_paths or all(is_remote(p) for p in paths):
        check_datasets(cfg, report, datasets)
        check_val_scenes(cfg, report)
    if local_paths or is_remote(cfg.encoder.location()):
        check_encoder(cfg, report)
    init = cfg.regressor.init
    if init and not init.startswith("models:/") and (local_paths or is_remote(weights_location(init))):
        check_regressor_init(cfg, report)
    return report
