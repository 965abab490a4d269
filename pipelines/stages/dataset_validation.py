"""Validation of a whole dataset, one scene per task: the planning half (a listing, no scene opened) and
the per-scene check, which runs wherever the task lands (``orchestration.dataset_tasks`` fans it out
on Ray). The checks are :func:`marepo.datasets.validate.validate_scene`'s, on the scene as the units
see it (in place, or fetched into the node's cache), with problems naming the objects on storage."""

from __future__ import annotations

import dataclasses

from marepo.datasets import DatasetError, Problem
from marepo.datasets import discovery
from marepo.datasets.validate import SceneCheck, check_scene as check_scene_folder
from pipelines.store.dataset_source import DatasetSource, open_scene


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
