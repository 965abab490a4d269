"""A dataset's listing held compactly: every object's key, size and version (S3: the ETag; local: the mtime
in ns) in three Arrow arrays sorted by key.

The driver keeps its run's listing from the preflight to the last stage (one listing per ``marepo run``).
As a ``dict`` of :class:`ObjectInfo` an object cost ~350 bytes of Python objects (its key, its record,
its version string, the dict's slot, once more in a per-scene index): ~350 MB for the ~1 M objects of the
Map-free training scenes. Here an object costs its key's and version's bytes plus 24 bytes of offsets
and size (~90 bytes at Map-free's names).

A :class:`Listing` reads like a ``dict[str, ObjectInfo]`` (a read-only Mapping: a lookup is a binary
search, iteration is in key order) and :meth:`Listing.under` is the slice below a prefix (one scene's
objects) in O(log n), without a copy. Keys compare as Python strings do (by code point, which is the
UTF-8 byte order Arrow sorts by and S3 lists in).
"""

from __future__ import annotations

import bisect
from collections.abc import ItemsView, Iterable, Iterator, Mapping
from dataclasses import dataclass

import pyarrow as pa
import pyarrow.compute as pc

# Keys turned into Python strings at a time while iterating (bounded transient memory).
ITER_BATCH = 65536


@dataclass(frozen=True, slots=True)
class ObjectInfo:
    """One object of a listing: its size and version (S3: the ETag; local: the mtime in ns)."""

    size: int
    version: str


class _Keys:
    """The sorted keys as a sequence of Python strings, one converted per index: what :mod:`bisect`
    searches."""

    __slots__ = ("_keys",)

    def __init__(self, keys: pa.Array):
        self._keys = keys

    def __len__(self) -> int:
        return len(self._keys)

    def __getitem__(self, i: int) -> str:
        return self._keys[i].as_py()


class _Items(ItemsView):
    """``listing.items()``: (key, ObjectInfo) pairs straight from the columns, a batch at a time."""

    def __iter__(self):
        yield from self._mapping.iter_items()


class Listing(Mapping):
    """Objects by key (module docstring). Build one with :meth:`of` or :meth:`from_columns`."""

    __slots__ = ("_keys", "_sizes", "_versions")

    def __init__(self, keys: pa.Array, sizes: pa.Array, versions: pa.Array):
        """Arrays of equal length, ``keys`` sorted and unique (as :meth:`from_columns` makes them)."""
        self._keys, self._sizes, self._versions = keys, sizes, versions

    @classmethod
    def from_columns(cls, keys: Iterable[str], sizes: Iterable[int], versions: Iterable[str]) -> Listing:
        """The listing of objects ``keys[i]`` (any order) of ``sizes[i]`` bytes at ``versions[i]``;
        ValueError naming a key listed twice."""
        return cls._sorted(pa.array(list(keys), pa.large_string()), pa.array(list(sizes), pa.int64()),
                           pa.array(list(versions), pa.large_string()))

    @classmethod
    def of(cls, objects: Mapping[str, ObjectInfo]) -> Listing:
        """``objects`` as a Listing (itself if it is one)."""
        if isinstance(objects, Listing):
            return objects
        return cls.from_columns(objects, (o.size for o in objects.values()), (o.version for o in objects.values()))

    @classmethod
    def concat(cls, parts: Iterable[Listing]) -> Listing:
        """The objects of every part (e.g. the pages of one LIST), in key order."""
        parts = list(parts) or [cls.from_columns([], [], [])]
        return cls._sorted(*(pa.concat_arrays([getattr(p, name) for p in parts])
                             for name in ("_keys", "_sizes", "_versions")))

    @classmethod
    def _sorted(cls, keys: pa.Array, sizes: pa.Array, versions: pa.Array) -> Listing:
        if not len(keys) == len(sizes) == len(versions):
            raise ValueError(f"listing columns of unequal length: {len(keys)} keys, {len(sizes)} sizes, "
                             f"{len(versions)} versions")
        if not _ascending(keys):  # S3's pages come sorted: no reordered copy of a 1 M-key listing then
            order = pc.sort_indices(keys)
            keys, sizes, versions = (pc.take(a, order) for a in (keys, sizes, versions))
            if len(keys) > 1:
                repeated = pc.equal(keys.slice(1), keys.slice(0, len(keys) - 1))
                if pc.any(repeated).as_py():
                    raise ValueError(f"listing: key {keys[pc.index(repeated, True).as_py()].as_py()!r} listed twice")
        return cls(keys, sizes, versions)

    def __len__(self) -> int:
        return len(self._keys)

    def _index(self, key: str) -> int | None:
        i = bisect.bisect_left(_Keys(self._keys), key)
        return i if i < len(self._keys) and self._keys[i].as_py() == key else None

    def __getitem__(self, key: str) -> ObjectInfo:
        i = self._index(key) if isinstance(key, str) else None
        if i is None:
            raise KeyError(key)
        return ObjectInfo(self._sizes[i].as_py(), self._versions[i].as_py())

    def __contains__(self, key) -> bool:
        return isinstance(key, str) and self._index(key) is not None

    def __iter__(self) -> Iterator[str]:
        for keys in _batches(self._keys):
            yield from keys

    def items(self) -> _Items:
        return _Items(self)

    def iter_items(self) -> Iterator[tuple[str, ObjectInfo]]:
        for keys, sizes, versions in zip(_batches(self._keys), _batches(self._sizes), _batches(self._versions)):
            yield from zip(keys, map(ObjectInfo, sizes, versions))

    def __eq__(self, other) -> bool:
        if isinstance(other, Listing):
            return (self._keys.equals(other._keys) and self._sizes.equals(other._sizes)
                    and self._versions.equals(other._versions))
        return Mapping.__eq__(self, other)

    def under(self, prefix: str) -> Listing:
        """The objects whose keys start with ``prefix`` (a view: no copy)."""
        if not prefix:
            return self
        keys, above = _Keys(self._keys), _successor(prefix)
        lo = bisect.bisect_left(keys, prefix)
        hi = len(keys) if above is None else bisect.bisect_left(keys, above, lo)
        return Listing(*(a.slice(lo, hi - lo) for a in (self._keys, self._sizes, self._versions)))

    def column_batches(self) -> Iterator[tuple[str, Iterator[list]]]:
        """``("keys" | "sizes" | "versions", batches)``: each column as Python lists of at most
        :data:`ITER_BATCH` values, in key order (what the run's saved listing stores, a batch at a time)."""
        for name, column in (("keys", self._keys), ("sizes", self._sizes), ("versions", self._versions)):
            yield name, _batches(column)

    def nbytes(self) -> int:
        """Bytes the three arrays hold."""
        return self._keys.nbytes + self._sizes.nbytes + self._versions.nbytes

    def __repr__(self) -> str:
        return f"Listing({len(self)} objects)"


def _batches(column: pa.Array) -> Iterator[list]:
    """``column`` as Python lists of at most :data:`ITER_BATCH` values, in order."""
    for start in range(0, len(column), ITER_BATCH):
        yield column.slice(start, ITER_BATCH).to_pylist()


def _ascending(keys: pa.Array) -> bool:
    """Every key above the one before it (sorted, none twice)."""
    return len(keys) < 2 or pc.all(pc.greater(keys.slice(1), keys.slice(0, len(keys) - 1))).as_py()


def _successor(prefix: str) -> str | None:
    """The smallest string above every string that starts with ``prefix`` (None: there is none)."""
    last = prefix.rstrip("\U0010ffff")
    return last[:-1] + chr(ord(last[-1]) + 1) if last else None
