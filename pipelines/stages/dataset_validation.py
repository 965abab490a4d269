"""Validation of a whole dataset, one scene per task: the planning half (a listing, no scene opened) and
the per-scene check, which runs wherever the task lands (``orchestration.dataset_tasks`` fans it out
on Ray). The checks are :func:`marepo.datasets.validate.validate_scene`'s, on the scene as the units
see it (in place, or fetched into the node's cache), with problems naming the objects on storage.
:func:`check_scene_sample` is preflight's cheaper check of a scene: every text file the readers parse
and a few images per scan, fetched alone."""

from __future__ import annotations

import dataclasses
import tempfile
from pathlib import Path

from marepo.datasets import DatasetError, ListedFiles, Problem
from marepo.datasets import discovery
from marepo.datasets.validate import SceneCheck, check_scene as check_scene_folder, sample_files
from pipelines.store.dataset_cache import MissingObject
from pipelines.store.dataset_source import DatasetSource, downloader, on_storage, open_scene
from pipelines.store.storage import S3Storage, Storage


def plan(uri: str, layout: str | None = None, split: str = "", cache: str = "",
         cache_gb: float = 50.0) -> tuple[list[dict], list[Problem]]:
    """``(one payload per scene, problems of the root itself)`` of the dataset at ``uri``. Every split
    of a Map-free extraction root is checked unless ``split`` names one. ``cache`` (empty: each node's
    default) and ``cache_gb`` are the node-local cache of S3 scenes (``run.dataset_cache``)."""
    source = DatasetSource(uri, layout or "", split)
    where = source.storage.uri
    try:
        found = ([discovery.discover(source.listing, layout, split, where)] if split else
                 discovery.discover_splits(source.listing, layout, where))
    except discovery.DiscoveryError as exc:
        return [], [Problem(exc.where, None, exc.reason)]
    used = set(found[0].splits) | {p.split("/")[0] for one in found for p in one.scenes.values()}
    problems = [Problem(source.storage.uri_of(folder), None, f"folder is not a {found[0].layout} scene "
                                                              "(skipped by the readers)")
                for folder in sorted(set(found[0].other_folders) - used)]
    payloads = [{"dataset": uri, "scene_prefix": prefix, "layout": one.layout, "dataset_cache": cache,
                 "dataset_cache_gb": cache_gb, "split": one.split} for one in found for prefix in one.scenes.values()]
    return payloads, problems


def check_scene(payload: dict) -> SceneCheck:
    """What validating one scene read and every problem (none: valid); a scene that cannot be fetched
    is one problem."""
    check = SceneCheck(payload["scene_prefix"].rsplit("/", 1)[-1], {}, [], [])
    try:
        with open_scene(payload) as (folder, _):
            check = check_scene_folder(folder, payload["layout"])
            if check.problems:
                raise DatasetError(check.problems)  # open_scene renames cached paths to the objects' URIs
    except DatasetError as exc:
        return dataclasses.replace(check, problems=exc.problems)
    return check


def check_scene_sample(payload: dict, names: list[str], per_scan: int) -> list[Problem]:
    """The problems of one scene (``payload`` as :meth:`DatasetSource.unit_payload` makes it, ``names``
    its files from the dataset's listing) that the readers find in its text files (Map-free
    ``poses.txt`` and ``intrinsics.txt``; DSAC* file names and counts), and, for ``per_scan`` frames of
    each scan, in their images (header and full decode), per-frame pose and calibration files and depth
    maps. An S3 scene's sampled files are fetched into a temporary folder, not the scene cache."""
    storage, prefix, layout = Storage.from_uri(payload["dataset"]), payload["scene_prefix"], payload["layout"]
    images, fetch = sample_files(layout, names, per_scan)
    if not isinstance(storage, S3Storage):
        folder = Path(storage.uri_of(prefix))
        return check_scene_folder(folder, layout, ListedFiles(folder, names, images)).problems
    with tempfile.TemporaryDirectory(prefix="marepo-preflight-") as tmp:
        folder = Path(tmp) / prefix.rsplit("/", 1)[-1]  # the readers take the scene id from the folder name
        download = downloader(storage)
        try:
            for name in fetch:
                (folder / name).parent.mkdir(parents=True, exist_ok=True)
                download(f"{prefix}/{name}", folder / name)
        except MissingObject as exc:
            return [Problem(exc.uri, None, f"scene {prefix}: object {exc.key} was listed but is missing on storage")]
        problems = check_scene_folder(folder, layout, ListedFiles(folder, names, images)).problems
        return [on_storage(p, folder, storage.uri_of(prefix)) for p in problems]
