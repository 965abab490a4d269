"""Where a run's dataset lives (``run.dataset``): a local folder, ``file://...`` or ``s3://bucket/prefix``.

The driver plans from a listing (object names, sizes, versions: S3 ETags, local mtimes) through
:func:`marepo.datasets.discovery.discover`; it never opens a scene file. A unit opens the one scene it
works on with :func:`open_scene`: a local dataset is read in place, an S3 one is fetched into the node's
:class:`pipelines.store.dataset_cache.SceneCache` first. Problems found by the readers in a cached copy name
the object on storage, not the cache path. S3 credentials and the endpoint come from the ``AWS_*``
environment, as for the run's outputs (:mod:`pipelines.store.storage`).
"""

from __future__ import annotations

import os
from contextlib import contextmanager
from functools import cached_property
from pathlib import Path

from botocore.exceptions import ClientError

from marepo.datasets import DatasetError, Problem, read_scene
from marepo.datasets import discovery
from marepo.image import orient_scene
from pipelines.store.dataset_cache import MissingObject, ObjectInfo, SceneCache, default_root
from pipelines.store.storage import TMP_PREFIX, LocalStorage, S3Storage, Storage, _error_code
from pipelines.store.units import digest


def list_objects(storage: Storage, prefix: str = "") -> dict[str, ObjectInfo]:
    """Every object under the string ``prefix`` of ``storage`` with its size and version, by key."""
    if isinstance(storage, S3Storage):
        return _list_s3(storage, prefix)
    return _list_local(storage, prefix)


def _list_s3(storage: S3Storage, prefix: str) -> dict[str, ObjectInfo]:
    root = f"{storage.prefix}/" if storage.prefix else ""
    out = {}
    for page in storage.client.get_paginator("list_objects_v2").paginate(Bucket=storage.bucket, Prefix=root + prefix):
        for item in page.get("Contents", []):
            key = item["Key"][len(root):]
            if key and not key.endswith("/") and TMP_PREFIX not in key:
                out[key] = ObjectInfo(int(item["Size"]), item["ETag"].strip('"'))
    return out


def _list_local(storage: LocalStorage, prefix: str) -> dict[str, ObjectInfo]:
    folder = storage.root / prefix.rsplit("/", 1)[0] if "/" in prefix else storage.root
    out = {}
    for dirpath, dirnames, filenames in os.walk(folder):
        dirnames[:] = [d for d in dirnames if not d.startswith(".")]
        for name in filenames:
            path = Path(dirpath) / name
            key = path.relative_to(storage.root).as_posix()
            if key.startswith(prefix) and TMP_PREFIX not in key:
                st = path.stat()
                out[key] = ObjectInfo(st.st_size, str(st.st_mtime_ns))
    return out


def scene_objects(listing: dict[str, ObjectInfo], prefix: str) -> dict[str, ObjectInfo]:
    """The files of the scene at ``prefix`` (names relative to it) that its readers use."""
    start = f"{prefix}/"
    return {key[len(start):]: info for key, info in listing.items()
            if key.startswith(start) and not discovery.is_ignored(key[len(start):])}


class DatasetSource:
    """A dataset root and its listing (taken once, when first needed)."""

    def __init__(self, uri: str, layout: str, split: str = ""):
        self.layout, self.split = layout, split
        self.storage = Storage.from_uri(str(uri))
        # The storage's own URI: a relative folder made absolute here, on the driver, for the units that
        # read it in workers whose working directory is another.
        self.uri = self.storage.uri

    @cached_property
    def listing(self) -> dict[str, ObjectInfo]:
        return list_objects(self.storage)

    @cached_property
    def found(self) -> discovery.Discovery:
        try:
            return discovery.discover(self.listing, self.layout, self.split, where=self.storage.uri)
        except discovery.DiscoveryError as exc:
            raise DatasetError([Problem(exc.where, None, exc.reason)]) from None

    def scene_ids(self) -> list[str]:
        return list(self.found.scenes)

    def scene_prefix(self, scene_id: str) -> str:
        return self.found.scenes[scene_id]

    @cached_property
    def _files_by_scene(self) -> dict[str, dict[str, ObjectInfo]]:
        """Scene prefix -> its files (:func:`scene_objects`), grouped in one pass over the listing."""
        out: dict[str, dict[str, ObjectInfo]] = {prefix: {} for prefix in self.found.scenes.values()}
        for key, info in self.listing.items():
            parts = key.split("/")
            for depth in (1, 2):  # scene prefixes are <scene> or <split>/<scene>
                files = out.get("/".join(parts[:depth]))
                if files is not None and len(parts) > depth:
                    name = "/".join(parts[depth:])
                    if not discovery.is_ignored(name):
                        files[name] = info
                    break
        return out

    def scene_files(self, scene_id: str) -> list[str]:
        """The names (relative to the scene) of the scene's files its readers use, from the listing."""
        return list(self._files_by_scene[self.scene_prefix(scene_id)])

    def scan_digest(self, scene_id: str, *scan_indices: int) -> str:
        """Hash of the listed files (name, size, version) the scans ``scan_indices`` are read from: a
        unit's "inputs" fingerprint, from the listing alone. Copying a dataset elsewhere (new mtimes,
        another store) therefore counts as a change; use ``--force`` after a deliberate move."""
        objects = self._files_by_scene[self.scene_prefix(scene_id)]
        names = sorted({n for i in scan_indices for n in discovery.scan_names(self.found.layout, objects, i)})
        return digest([[n, objects[n].size, objects[n].version] for n in names])

    def unit_payload(self, run_cfg, scene_id: str) -> dict:
        """What a unit needs to open its scene anywhere (:func:`open_scene`); no secrets."""
        return {"dataset": self.uri, "scene_prefix": self.scene_prefix(scene_id), "layout": self.found.layout,
                "dataset_cache": run_cfg.dataset_cache, "dataset_cache_gb": run_cfg.dataset_cache_gb}


class RunDatasets:
    """A run's datasets: ``run.dataset`` and each of ``run.eval_datasets`` (own root and layout), every
    one listed once, when first needed; a scene is looked up in the dataset it belongs to."""

    def __init__(self, run_cfg):
        self.main = DatasetSource(run_cfg.dataset, run_cfg.layout, run_cfg.split)
        self.extra = {d.name: DatasetSource(d.path, d.layout) for d in run_cfg.eval_datasets}
        self._of_scene = {s: self.extra[d.name] for d in run_cfg.eval_datasets for s in d.scenes}

    def of_scene(self, scene_id: str) -> DatasetSource:
        return self._of_scene.get(scene_id, self.main)

    def scene_files(self, scene_id: str) -> list[str]:
        """The names (relative to the scene) of the scene's files its readers use, from the listing."""
        return list(self._files_by_scene[self.scene_prefix(scene_id)])

    def scan_digest(self, scene_id: str, *scan_indices: int) -> str:
        return self.of_scene(scene_id).scan_digest(scene_id, *scan_indices)

    def unit_payload(self, run_cfg, scene_id: str) -> dict:
        return self.of_scene(scene_id).unit_payload(run_cfg, scene_id)


@contextmanager
def open_scene(payload: dict):
    """Yield ``(local scene folder, fetch record)`` for the scene a unit's ``payload`` names
    (:meth:`DatasetSource.unit_payload`). Local datasets are read in place; S3 scenes come from the
    node's cache, fetched when missing, changed or truncated. A :class:`DatasetError` raised inside
    names the objects on storage instead of their cached copies."""
    storage, prefix = Storage.from_uri(payload["dataset"]), payload["scene_prefix"]
    if not isinstance(storage, S3Storage):
        yield Path(storage.uri_of(prefix)), {"dataset": storage.uri, "scene": prefix, "fetched_objects": 0,
                                             "fetched_bytes": 0, "fetch_s": 0.0, "in_place": True}
        return
    objects = scene_objects(list_objects(storage, f"{prefix}/"), prefix)
    if not objects:
        raise DatasetError([Problem(storage.uri_of(prefix), None, f"scene {prefix}: no objects under this prefix")])
    cache = SceneCache(default_root(payload["dataset_cache"]), int(payload["dataset_cache_gb"] * 1e9))
    try:
        with cache.scene(storage.uri, prefix, objects, downloader(storage)) as (folder, record):
            try:
                yield folder, {**record, "in_place": False}
            except DatasetError as exc:
                raise DatasetError([on_storage(p, folder, storage.uri_of(prefix)) for p in exc.problems]) from None
    except MissingObject as exc:
        raise DatasetError([Problem(exc.uri, None, f"scene {prefix}: object {exc.key} was listed but is "
                                                   "missing on storage")]) from None


@contextmanager
def open_unit_scene(payload: dict, preprocess_cfg):
    """Yield ``(scene, fetch record)``: the scene a unit's ``payload`` names, read from its folder
    (:func:`open_scene`) and turned as ``preprocess_cfg.orientation`` says (:func:`marepo.image.orient_scene`).
    Work on the scene's files inside the ``with``: a cached copy is only held (locked) that long."""
    with open_scene(payload) as (folder, fetch):
        yield orient_scene(read_scene(folder, payload["layout"]), preprocess_cfg), fetch


def on_storage(problem: Problem, folder: Path, scene_uri: str) -> Problem:
    """``problem`` naming the object at ``scene_uri`` instead of its local copy under ``folder``."""
    name = problem.file
    if name == str(folder) or name.startswith(f"{folder}/"):
        name = scene_uri + name[len(str(folder)):]
    return Problem(name, problem.line, problem.message)


def downloader(storage: S3Storage):
    """``download(key, path)``: the object ``key`` of ``storage`` into ``path``; MissingObject if absent."""
    root = f"{storage.prefix}/" if storage.prefix else ""

    def download(key: str, path: Path) -> None:
        try:
            storage.client.download_file(storage.bucket, root + key, str(path))
        except ClientError as exc:
            if _error_code(exc)[0] in ("404", "NoSuchKey", "NotFound"):
                raise MissingObject(key, storage.uri_of(key)) from None
            raise

    return download
