"""A node-local, size-bounded cache of dataset scenes fetched from object storage.

Layout under the cache root (``run.dataset_cache``; default ``$MAREPO_DATASET_CACHE`` or
``~/.cache/marepo/datasets``), one folder per dataset URI (a hash of it)::

    <root>/<dataset hash>/scenes/<scene prefix>/...   the scene's files, as on storage
    <root>/<dataset hash>/index/<scene>.json          what they were fetched from: {name: [size, etag]}
    <root>/<dataset hash>/locks/<scene>.lock          flock(2) lock file of the scene

A cached file is used when its index entry has the object's current size and ETag and the file on disk
has that size; otherwise it is fetched again (a changed object, a truncated or deleted copy). Files are
downloaded to a temporary name and renamed into place, so a reader never sees half a file.

Concurrency: workers of one node share the cache. Readers hold the scene's lock shared for as long as
they read; the one that finds the scene incomplete upgrades to exclusive and fetches while the others
wait, then re-checks under the shared lock. Eviction (least recently used scenes first, down to the
size bound) takes a scene's lock exclusive without waiting and skips scenes in use; a scene larger
than the bound is still fetched (the unit needs it) and a warning says so.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import logging
import os
import shutil
import time
import uuid
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from pipelines.store.listing import ObjectInfo

log = logging.getLogger(__name__)

CACHE_ENV = "MAREPO_DATASET_CACHE"
TMP_MARK = ".marepo-fetch-"
DOWNLOAD_THREADS = 8
# download(key relative to the dataset root, destination path); raises MissingObject if it is gone.
Download = Callable[[str, Path], None]


def default_root(configured: str = "") -> Path:
    return Path(configured or os.environ.get(CACHE_ENV) or Path.home() / ".cache" / "marepo" / "datasets")


class MissingObject(FileNotFoundError):
    """An object of a scene's listing is gone from storage (``key`` is relative to the dataset root)."""

    def __init__(self, key: str, uri: str):
        self.key, self.uri = key, uri
        super().__init__(f"{uri}: no such object")


def _flat(prefix: str) -> str:
    return prefix.replace("/", "%")


class SceneCache:
    """The cache of one node (see the module docstring); ``max_bytes`` bounds its total size."""

    def __init__(self, root: Path | str, max_bytes: int):
        self.root = Path(root)
        self.max_bytes = int(max_bytes)

    def _dataset_dir(self, dataset_uri: str) -> Path:
        return self.root / hashlib.sha256(dataset_uri.encode()).hexdigest()[:16]

    @contextmanager
    def scene(self, dataset_uri: str, prefix: str, objects: dict[str, ObjectInfo], download: Download):
        """Yield ``(local folder, fetch record)`` for the scene at ``prefix`` of the dataset at
        ``dataset_uri`` whose files are ``objects`` (names relative to the scene); ``download(key, path)``
        writes the object ``key`` (relative to the dataset root) to ``path``. The folder stays valid (not
        evicted) until the context exits."""
        base = self._dataset_dir(dataset_uri)
        paths = _ScenePaths(base / "scenes" / prefix, base / "index" / f"{_flat(prefix)}.json",
                            base / "locks" / f"{_flat(prefix)}.lock")
        for folder in (paths.folder.parent, paths.index.parent, paths.lock.parent):
            folder.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        fetched = {"objects": 0, "bytes": 0}
        with open(paths.lock, "a+b") as lock:
            while True:
                fcntl.flock(lock, fcntl.LOCK_SH)
                if _complete(paths, objects):
                    break
                fcntl.flock(lock, fcntl.LOCK_UN)
                fcntl.flock(lock, fcntl.LOCK_EX)
                try:
                    got = _fetch(download, prefix, paths, objects)
                finally:
                    fcntl.flock(lock, fcntl.LOCK_UN)
                fetched = {k: fetched[k] + got[k] for k in fetched}
            os.utime(paths.index)  # recently used: evicted last
            record = {"dataset": dataset_uri, "scene": prefix, "cache": str(paths.folder),
                      "objects": len(objects), "bytes": sum(o.size for o in objects.values()),
                      "fetched_objects": fetched["objects"], "fetched_bytes": fetched["bytes"],
                      "fetch_s": round(time.perf_counter() - t0, 4)}
            self._evict(keep=paths.lock)
            yield paths.folder, record

    def _evict(self, keep: Path) -> None:
        entries = []
        for index in self.root.glob("*/index/*.json"):
            try:
                entries.append((index.stat().st_mtime, index, json.loads(index.read_text())["bytes"]))
            except (OSError, ValueError, KeyError):
                continue  # being written or removed by another worker
        total = sum(size for _, _, size in entries)
        for _, index, size in sorted(entries):
            if total <= self.max_bytes:
                return
            lock_path = index.parent.parent / "locks" / (index.stem + ".lock")
            if lock_path == keep or _evict_one(index, lock_path):
                continue
            total -= size
        if total > self.max_bytes:
            log.warning("dataset cache %s holds %.1f GB in use, above its bound of %.1f GB (run.dataset_cache_gb)",
                        self.root, total / 1e9, self.max_bytes / 1e9)


@dataclass(frozen=True)
class _ScenePaths:
    folder: Path
    index: Path
    lock: Path


def _evict_one(index: Path, lock_path: Path) -> bool:
    """Remove a scene that nobody reads; True if it was in use (kept)."""
    with open(lock_path, "a+b") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return True
        try:
            folder = Path(json.loads(index.read_text())["folder"])
            index.unlink(missing_ok=True)
            shutil.rmtree(folder, ignore_errors=True)
        except (OSError, ValueError, KeyError):
            return True
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
    log.info("dataset cache: evicted %s", folder)
    return False


def _read_index(paths: _ScenePaths) -> dict[str, list]:
    try:
        return json.loads(paths.index.read_text())["objects"]
    except (OSError, ValueError, KeyError):
        return {}


def _file_size(path: Path) -> int:
    try:
        return path.stat().st_size
    except OSError:
        return -1


def _fresh(paths: _ScenePaths, index: dict[str, list], name: str, info: ObjectInfo) -> bool:
    return index.get(name) == [info.size, info.version] and _file_size(paths.folder / name) == info.size


def _complete(paths: _ScenePaths, objects: dict[str, ObjectInfo]) -> bool:
    index = _read_index(paths)
    return set(index) == set(objects) and all(_fresh(paths, index, n, i) for n, i in objects.items())


def _fetch(download: Download, prefix: str, paths: _ScenePaths, objects: dict[str, ObjectInfo]) -> dict[str, int]:
    """Download what is missing, changed or truncated (under the exclusive lock); write the index."""
    index = _read_index(paths)
    stale = [name for name, info in objects.items() if not _fresh(paths, index, name, info)]
    for name in set(index) - set(objects):  # gone from storage: not part of the scene any more
        (paths.folder / name).unlink(missing_ok=True)
    # The index lists only fresh files while downloading: a crash leaves no false "complete".
    _write_index(paths, {n: index[n] for n in objects if n not in stale and n in index}, objects)
    with ThreadPoolExecutor(DOWNLOAD_THREADS) as pool:
        list(pool.map(lambda name: _download(download, f"{prefix}/{name}", paths.folder / name), stale))
    _write_index(paths, {name: [info.size, info.version] for name, info in objects.items()}, objects)
    return {"objects": len(stale), "bytes": sum(objects[n].size for n in stale)}


def _download(download: Download, key: str, dest: Path) -> None:
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.with_name(f"{TMP_MARK}{dest.name}.{uuid.uuid4().hex}")
    try:
        download(key, tmp)
        os.replace(tmp, dest)
    finally:
        tmp.unlink(missing_ok=True)


def _write_index(paths: _ScenePaths, entries: dict[str, list], objects: dict[str, ObjectInfo]) -> None:
    data = {"folder": str(paths.folder), "objects": entries,
            "bytes": sum(objects[n].size for n in entries if n in objects)}
    tmp = paths.index.with_name(f"{TMP_MARK}{paths.index.name}.{uuid.uuid4().hex}")
    tmp.write_text(json.dumps(data))
    os.replace(tmp, paths.index)
