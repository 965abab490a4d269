"""Where a run's dataset lives (``run.dataset``): a local folder, ``file://...`` or ``s3://bucket/prefix``.

The driver plans from a listing (object names, sizes, versions: S3 ETags, local mtimes) through
:func:`marepo.datasets.discovery.discover`; it never opens a scene file. A unit opens the one scene it
works on with :func:`open_scene`: a local dataset is read in place, an S3 one is fetched into the node's
:class:`pipelines.store.dataset_cache.SceneCache` first. Problems found by the readers in a cached copy name
the object on storage, not the cache path. S3 credentials and the endpoint come from the ``AWS_*``
environment, as for the run's outputs (:mod:`pipelines.store.storage`).

One ``marepo run`` lists each dataset once (one :class:`RunDatasets` shared by preflight and every stage)
and saves that listing with its fingerprint in the run folder (:data:`LISTING_KEY`,
:meth:`RunDatasets.save`); the next run compares fingerprints and names the scenes that changed, and
``marepo status`` plans from the saved listing instead of listing the dataset (:meth:`RunDatasets.saved`).
"""

from __future__ import annotations

import gzip
import hashlib
import io
import json
import logging
import os
from collections.abc import Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

from botocore.exceptions import ClientError

from marepo.datasets import DatasetError, Problem, read_scene
from marepo.datasets import discovery
from marepo.image import orient_scene
from pipelines.store.dataset_cache import MissingObject, SceneCache, default_root
from pipelines.store.listing import Listing, ObjectInfo
from pipelines.store.storage import TMP_PREFIX, LocalStorage, S3Storage, Storage, _error_code
from pipelines.store.units import digest

log = logging.getLogger(__name__)

def list_objects(storage: Storage, prefix: str = "") -> Listing:
    """Every object under the string ``prefix`` of ``storage`` with its size and version, by key."""
    if isinstance(storage, S3Storage):
        return _list_s3(storage, prefix)
    return _list_local(storage, prefix)


def _list_s3(storage: S3Storage, prefix: str) -> Listing:
    root = f"{storage.prefix}/" if storage.prefix else ""
    pages = []  # each page's objects in columns at once: no Python object per listed object outlives its page
    for page in storage.client.get_paginator("list_objects_v2").paginate(Bucket=storage.bucket, Prefix=root + prefix):
        keys, sizes, versions = [], [], []
        for item in page.get("Contents", []):
            key = item["Key"][len(root):]
            if key and not key.endswith("/") and TMP_PREFIX not in key:
                keys.append(key)
                sizes.append(int(item["Size"]))
                versions.append(item["ETag"].strip('"'))
        pages.append(Listing.from_columns(keys, sizes, versions))
    return Listing.concat(pages)


def _list_local(storage: LocalStorage, prefix: str) -> Listing:
    folder = storage.root / prefix.rsplit("/", 1)[0] if "/" in prefix else storage.root
    keys, sizes, versions = [], [], []
    for dirpath, dirnames, filenames in os.walk(folder):
        dirnames[:] = [d for d in dirnames if not d.startswith(".")]
        for name in filenames:
            path = Path(dirpath) / name
            key = path.relative_to(storage.root).as_posix()
            if key.startswith(prefix) and TMP_PREFIX not in key:
                st = path.stat()
                keys.append(key)
                sizes.append(st.st_size)
                versions.append(str(st.st_mtime_ns))
    return Listing.from_columns(keys, sizes, versions)


def scene_objects(listing: Listing, prefix: str) -> dict[str, ObjectInfo]:
    """The files of the scene at ``prefix`` (names relative to it) that its readers use."""
    start = f"{prefix}/"
    return {key[len(start):]: info for key, info in listing.under(start).items()
            if not discovery.is_ignored(key[len(start):])}


# The run folder's copy of the listing its last `marepo run` took (gzip JSON, one column per field), and
# what discovery found in it (small JSON: what `marepo status` plans from without the 1 M-key listing).
LISTING_KEY = "_dataset/listing.json.gz"
SCENES_KEY = "_dataset/scenes.json"
LISTING_FORMAT = 1


def listing_fingerprint(listing: Listing) -> str:
    """sha256 over the sorted (key, size, version) of every listed object: equal iff nothing changed."""
    h = hashlib.sha256()
    for key, info in listing.items():  # in key order
        h.update(f"{key}\0{info.size}\0{info.version}\n".encode())
    return h.hexdigest()


class DatasetSource:
    """A dataset root and its listing (taken once, when first needed, unless ``listing`` is given)."""

    def __init__(self, uri: str, layout: str, split: str = "", listing: Mapping[str, ObjectInfo] | None = None):
        self.layout, self.split = layout, split
        self.storage = Storage.from_uri(str(uri))
        # The storage's own URI: a relative folder made absolute here, on the driver, for the units that
        # read it in workers whose working directory is another.
        self.uri = self.storage.uri
        if listing is not None:
            self.__dict__["listing"] = Listing.of(listing)  # the cached_property below, already taken
        self._take_listing = lambda: list_objects(self.storage)  # RunDatasets.saved reads the saved one
        self._last_scene: tuple[str | None, dict[str, ObjectInfo]] = (None, {})

    @cached_property
    def listing(self) -> Listing:
        return self._take_listing()

    @cached_property
    def fingerprint(self) -> str:
        return listing_fingerprint(self.listing)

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

    def objects_of(self, scene_id: str) -> dict[str, ObjectInfo]:
        """The scene's files its readers use (names relative to the scene), from the listing; the last
        scene's are kept (planners ask for each scene's units in a row). Not to be modified."""
        last = self._last_scene
        if last[0] != scene_id:
            last = self._last_scene = (scene_id, scene_objects(self.listing, self.scene_prefix(scene_id)))
        return last[1]

    def scene_files(self, scene_id: str) -> list[str]:
        """The names (relative to the scene) of the scene's files its readers use, from the listing."""
        return list(self.objects_of(scene_id))

    def scan_digest(self, scene_id: str, *scan_indices: int) -> str:
        """Hash of the listed files (name, size, version) the scans ``scan_indices`` are read from: a
        unit's "inputs" fingerprint, from the listing alone. Copying a dataset elsewhere (new mtimes,
        another store) therefore counts as a change; use ``--force`` after a deliberate move."""
        objects = self.objects_of(scene_id)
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

    def sources(self) -> dict[str, DatasetSource]:
        """Every dataset of the run by its setting: ``run.dataset``, ``run.eval_datasets <name>``."""
        return {"run.dataset": self.main, **{f"run.eval_datasets {n}": s for n, s in self.extra.items()}}

    def save(self, run_storage: Storage) -> list[str]:
        """Write every dataset's listing and fingerprint to ``run_storage`` (:data:`LISTING_KEY`, atomic) and
        return what changed since the listing saved there before (:func:`listing_changes`, one line per
        changed dataset; empty when every fingerprint is equal or none was saved)."""
        try:
            before = read_saved_listing(run_storage)
        except ValueError as exc:  # replaced below: nothing to compare with
            log.warning("%s", exc)
            before = None
        run_storage.write_bytes(LISTING_KEY, _saved_listing_bytes(self.sources()))
        run_storage.write_json(SCENES_KEY, {"format": LISTING_FORMAT, "datasets": {
            setting: {"uri": s.uri, "fingerprint": s.fingerprint, **_discovered(s)} for setting, s in self.sources().items()}})
        return listing_changes(before, self)

    @classmethod
    def saved(cls, run_cfg, run_storage: Storage) -> RunDatasets | None:
        """The run's datasets as its last ``marepo run`` saved them, without a request to the datasets: the
        scenes from :data:`SCENES_KEY`, the listing read from :data:`LISTING_KEY` only if used. None when
        the run folder has none, or one of other dataset locations than ``run_cfg`` names; ValueError
        (naming the object) for one that does not parse."""
        try:
            stored = run_storage.read_json(SCENES_KEY)
        except FileNotFoundError:
            return None
        except ValueError as exc:
            raise ValueError(f"{run_storage.uri_of(SCENES_KEY)}: unreadable saved scene list ({exc}); delete "
                             "it, the next `marepo run` writes it again") from None
        datasets = cls(run_cfg)
        for setting, source in datasets.sources().items():
            entry = stored.get("datasets", {}).get(setting)
            if entry is None or entry["uri"] != source.uri or entry.get("scenes") is None:
                return None
            source.__dict__["found"] = discovery.Discovery(entry["layout"], entry["scenes"], entry["split"])
            source.__dict__["fingerprint"] = entry["fingerprint"]
            source._take_listing = lambda setting=setting: (read_saved_listing(run_storage) or {})[setting]["listing"]
        return datasets

    def scan_digest(self, scene_id: str, *scan_indices: int) -> str:
        return self.of_scene(scene_id).scan_digest(scene_id, *scan_indices)

    def unit_payload(self, run_cfg, scene_id: str) -> dict:
        return self.of_scene(scene_id).unit_payload(run_cfg, scene_id)


def _saved_listing_bytes(sources: dict[str, DatasetSource]) -> bytes:
    """:data:`LISTING_KEY`'s gzip JSON (``{"format", "datasets": {setting: {"uri", "fingerprint",
    "objects", "keys", "sizes", "versions"}}}``), encoded a batch of objects at a time: a 1 M-object
    listing never exists as Python strings all at once."""
    buf = io.BytesIO()
    with gzip.GzipFile(fileobj=buf, mode="wb", compresslevel=6, mtime=0) as out:
        out.write(f'{{"format": {LISTING_FORMAT}, "datasets": {{'.encode())
        for i, (setting, source) in enumerate(sources.items()):
            head = {"uri": source.uri, "fingerprint": source.fingerprint, "objects": len(source.listing)}
            out.write(f'{", " if i else ""}{json.dumps(setting)}: {json.dumps(head)[:-1]}'.encode())
            for name, batches in source.listing.column_batches():
                out.write(f', "{name}": ['.encode())
                first = True
                for batch in filter(None, batches):
                    out.write(f'{"" if first else ", "}{json.dumps(batch)[1:-1]}'.encode())
                    first = False
                out.write(b"]")
            out.write(b"}")
        out.write(b"}}")
    return buf.getvalue()


def _discovered(source: DatasetSource) -> dict:
    """What discovery found in ``source``'s listing, for :data:`SCENES_KEY` (``scenes`` None where it found
    no scenes: the stages report that themselves)."""
    try:
        found = source.found
    except DatasetError:
        return {"layout": source.layout, "split": source.split, "scenes": None}
    return {"layout": found.layout, "split": found.split, "scenes": found.scenes}


def read_saved_listing(run_storage: Storage) -> dict[str, dict] | None:
    """Setting -> ``{"uri", "fingerprint", "listing"}`` of the listing saved in ``run_storage``; None
    without one. A saved listing that does not parse is named (it is the run's own bookkeeping)."""
    try:
        data = run_storage.read_bytes(LISTING_KEY)
    except FileNotFoundError:
        return None
    try:
        saved = json.loads(gzip.decompress(data))
        if saved.get("format") != LISTING_FORMAT:
            raise ValueError(f"format {saved.get('format')!r}, expected {LISTING_FORMAT}")
        return {setting: {"uri": e["uri"], "fingerprint": e["fingerprint"],
                          "listing": Listing.from_columns(e["keys"], map(int, e["sizes"]), e["versions"])}
                for setting, e in saved["datasets"].items()}
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise ValueError(f"{run_storage.uri_of(LISTING_KEY)}: unreadable saved dataset listing ({exc}); "
                         "delete it, the next `marepo run` lists the dataset again") from None


@dataclass
class SceneChanges:
    """Scenes of one dataset whose listed files differ between two listings."""

    changed: list[str] = field(default_factory=list)
    added: list[str] = field(default_factory=list)
    removed: list[str] = field(default_factory=list)

    def line(self, setting: str, old: str, new: str) -> str:
        def some(names: list[str]) -> str:
            shown = ", ".join(names[:5])
            return f" ({shown}{', ...' if len(names) > 5 else ''})" if names else ""
        return (f"{setting}: changed since the last run's listing (fingerprint {old[:12]} -> {new[:12]}): "
                f"{len(self.changed)} scene(s) changed{some(self.changed)}, {len(self.added)} added"
                f"{some(self.added)}, {len(self.removed)} removed{some(self.removed)}; units of changed scenes "
                "no longer match their fingerprints (`marepo run --force` redoes them, the others are kept)")


def scene_changes(old: DatasetSource, new: DatasetSource) -> SceneChanges:
    """Which scenes (by id) have other listed files in ``new`` than in ``old``."""
    def scenes(source: DatasetSource) -> set[str]:
        try:
            return set(source.found.scenes)
        except DatasetError:  # a listing that discovery refuses holds no scene
            return set()
    before, after = scenes(old), scenes(new)
    return SceneChanges(changed=sorted(s for s in after & before if new.objects_of(s) != old.objects_of(s)),
                        added=sorted(after - before), removed=sorted(before - after))


def listing_changes(before: dict[str, dict] | None, now: RunDatasets) -> list[str]:
    """One line per dataset of ``now`` whose fingerprint differs from the saved listing ``before`` of the
    same location (:func:`read_saved_listing`); a dataset new to the run, or moved, has nothing to compare."""
    lines = []
    for setting, source in now.sources().items():
        entry = (before or {}).get(setting)
        if entry is None or entry["uri"] != source.uri or entry["fingerprint"] == source.fingerprint:
            continue
        old = DatasetSource(source.uri, source.layout, source.split, listing=entry["listing"])
        lines.append(scene_changes(old, source).line(setting, entry["fingerprint"], source.fingerprint))
    return lines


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
