"""A node-local cache of whole shard objects, so that later training epochs read from local disk.

Without it every epoch downloads the dataset again (at the paper's size ~97 GB per epoch, 150 epochs).
The training loader (:mod:`pipelines.stages.train_data`) asks it for a shard before reading storage.

* **Content-addressed and verified.** A shard is kept as ``<root>/<sha256>.parquet`` under the sha256
  that the generate manifest records for it, so the ranks of one node (and later runs over the same
  dataset) share entries. A fetched object is checked against that hash before it is stored (a
  mismatch is damage on storage: :class:`CacheChecksumError`), and an entry is checked again every
  time it is used (reading 12 MB from NVMe and hashing it costs ~10 ms, <1 % of a paper epoch): a
  corrupt or truncated entry is deleted and fetched again.
* **Bounded** by ``capacity_bytes``, decided before a fetch (:meth:`ShardCache.reserve`): a shard is
  fetched whole and kept only if it fits, after evicting entries the current dataset does not use
  (least recently used first). Entries of the current dataset are never evicted for each other: the
  epochs visit shards in a new random order each time, under which LRU over a dataset larger than the
  cache hits almost never; keeping the first ``capacity`` bytes hits ``capacity / dataset`` of the
  reads, and the other shards are read from storage by version, uncached.
* **Shared by the node's processes.** Usage is the folder's size, counted under an exclusive
  ``fcntl`` lock, plus this process's fetches in flight; another process's fetches in flight (at
  most its fetch threads x one shard) are not counted, which bounds the overshoot. Entries are
  written atomically (a temp file, then ``os.replace``), so a reader never sees a partial one.
"""

from __future__ import annotations

import fcntl
import hashlib
import logging
import os
import threading
import uuid
from collections.abc import Iterable
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger(__name__)

SUFFIX = ".parquet"
_TMP = ".tmp-"


class CacheChecksumError(RuntimeError):
    """An object fetched from storage does not have the sha256 the manifest records for it."""


@dataclass
class CacheStats:
    hits: int = 0
    fetched: int = 0  # shards fetched whole into the cache
    refetched: int = 0  # entries found corrupt, deleted and fetched again
    not_admitted: int = 0  # shards that did not fit (read from storage by version)


class ShardCache:
    """Whole shard objects on local disk, at most ``capacity_bytes``; ``keep`` is the sha256 of every
    shard of the current dataset (entries outside it may be evicted)."""

    def __init__(self, root: str | os.PathLike, capacity_bytes: int, keep: Iterable[str] = ()):
        if capacity_bytes <= 0:
            raise ValueError(f"shard cache capacity: expected > 0 bytes, got {capacity_bytes}")
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.capacity_bytes = int(capacity_bytes)
        self.keep = set(keep)
        self.stats = CacheStats()
        self._in_flight = 0  # bytes reserved by this process's fetches
        self._mutex = threading.Lock()

    def path(self, sha256: str) -> Path:
        return self.root / f"{sha256}{SUFFIX}"

    def get(self, sha256: str) -> bytes | None:
        """The verified bytes of the entry, or None (absent, or corrupt: then deleted)."""
        path = self.path(sha256)
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            return None
        if hashlib.sha256(data).hexdigest() != sha256:
            log.warning("shard cache: %s does not match its sha256 (corrupt or truncated); fetching it again", path)
            path.unlink(missing_ok=True)
            with self._mutex:
                self.stats.refetched += 1
            return None
        os.utime(path)  # recency, for evicting entries of other datasets
        with self._mutex:
            self.stats.hits += 1
        return data

    def reserve(self, sha256: str, size: int) -> bool:
        """Whether a shard of ``size`` bytes may be fetched into the cache (room is held for it until
        :meth:`put` or :meth:`release`); False: read it from storage without caching."""
        with self._locked():
            entries = self._entries()
            used = sum(st.st_size for _, st in entries)
            with self._mutex:
                need = used + self._in_flight + size - self.capacity_bytes
                stale = sorted((st.st_mtime, path, st.st_size) for path, st in entries
                               if path.name[:-len(SUFFIX)] not in self.keep)
                if need > sum(s for _, _, s in stale):
                    self.stats.not_admitted += 1
                    return False
                for _, path, s in stale:
                    if need <= 0:
                        break
                    path.unlink(missing_ok=True)
                    need -= s
                self._in_flight += size
        return True

    def put(self, sha256: str, data: bytes, where: str) -> None:
        """Store fetched bytes (room reserved with :meth:`reserve`, released by the caller);
        :class:`CacheChecksumError` naming ``where`` if they are not what the manifest recorded."""
        actual = hashlib.sha256(data).hexdigest()
        if actual != sha256:
            raise CacheChecksumError(f"{where}: sha256 {actual[:12]} differs from the manifest's {sha256[:12]}: "
                                     "the object changed or was damaged on storage after generate wrote it")
        tmp = self.root / f"{_TMP}{uuid.uuid4().hex}"
        tmp.write_bytes(data)
        with self._locked():  # not while reserve() counts: its listing could miss the entry it renames
            os.replace(tmp, self.path(sha256))
        with self._mutex:
            self.stats.fetched += 1

    def release(self, size: int) -> None:
        """Give back the room :meth:`reserve` held for a fetch, once it is stored or abandoned."""
        # Under the lock, so that reserve() sees a stored entry either in its listing or still in flight.
        with self._locked(), self._mutex:
            self._in_flight = max(0, self._in_flight - size)

    def used_bytes(self) -> int:
        return sum(st.st_size for _, st in self._entries())

    def _entries(self) -> list[tuple[Path, os.stat_result]]:
        out = []
        for entry in os.scandir(self.root):
            if entry.name.endswith(SUFFIX) and not entry.name.startswith(_TMP):
                try:
                    out.append((Path(entry.path), entry.stat()))
                except FileNotFoundError:  # removed by another process meanwhile
                    continue
        return out

    @contextmanager
    def _locked(self):
        with open(self.root / ".lock", "a") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(lock, fcntl.LOCK_UN)
