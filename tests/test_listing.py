"""The compact dataset listing (:class:`pipelines.store.listing.Listing`): the same answers as a dict of
:class:`ObjectInfo`, prefix slices, refused duplicates, and no Python object held per listed object."""

from __future__ import annotations

import hashlib
import pathlib
import random
import tracemalloc

import pyarrow as pa
import pytest

from pipelines.store.dataset_source import list_objects, listing_fingerprint
from pipelines.store.listing import Listing, ObjectInfo
from pipelines.store.storage import Storage


def _random_objects(rng: random.Random, n: int) -> dict[str, ObjectInfo]:
    parts = ["a", "b", "seq0", "seq1", "é", "z", "frame_0001.jpg", "x.y", "日本", "\U0001f600"]
    keys = ("/".join(rng.choice(parts) for _ in range(rng.randint(1, 4))) + f"{i}" for i in range(n))
    return {key: ObjectInfo(rng.randint(0, 2**40), f"v{i}") for i, key in enumerate(keys)}


def test_a_listing_answers_as_the_dict_it_was_made_from():
    objects = _random_objects(random.Random(0), 3000)
    listing = Listing.of(objects)
    assert len(listing) == len(objects)
    assert list(listing) == sorted(objects)  # key order: Python's string order
    assert listing == objects and dict(listing.items()) == objects
    for key in random.Random(1).sample(sorted(objects), 200):
        assert listing[key] == objects[key] and key in listing
    for missing in ("", "a", "a/", "zzzz", "\U0010ffff"):
        assert missing not in listing and listing.get(missing) is None
        with pytest.raises(KeyError):
            listing[missing]
    assert Listing.of(listing) is listing
    assert Listing.concat([Listing.of(dict(list(objects.items())[:1000])),
                           Listing.of(dict(list(objects.items())[1000:]))]) == listing


@pytest.mark.parametrize("prefix", ["a/", "a", "é/", "日本/seq0/", "\U0001f600", "seq1/b/", "nothing/", ""])
def test_under_is_the_objects_whose_keys_start_with_the_prefix(prefix):
    objects = _random_objects(random.Random(2), 3000)
    below = Listing.of(objects).under(prefix)
    assert dict(below.items()) == {k: v for k, v in objects.items() if k.startswith(prefix)}


def test_a_key_listed_twice_is_refused_by_name():
    with pytest.raises(ValueError, match=r"listing: key 'b/x' listed twice"):
        Listing.from_columns(["b/x", "a", "b/x"], [1, 2, 3], ["v1", "v2", "v3"])
    with pytest.raises(ValueError, match=r"unequal length: 2 keys, 1 sizes"):
        Listing.from_columns(["a", "b"], [1], ["v1", "v2"])


def test_the_fingerprint_is_the_sha256_of_the_sorted_objects():
    """Equal to the definition the run folders saved before the compact listing: a rerun of such a run
    sees no change."""
    objects = _random_objects(random.Random(3), 500)
    h = hashlib.sha256()
    for key in sorted(objects):
        h.update(f"{key}\0{objects[key].size}\0{objects[key].version}\n".encode())
    assert listing_fingerprint(Listing.of(objects)) == h.hexdigest()


def test_a_listing_holds_no_python_object_per_listed_object(tmp_path):
    """2,000 listed files keep under 20 bytes each of Python objects (a dict of ObjectInfo kept ~300) and
    under 120 bytes each in Arrow's buffers (names of Map-free's length)."""
    for i in range(2000):
        (tmp_path / f"seq{i % 2}").mkdir(exist_ok=True)
        (tmp_path / f"seq{i % 2}" / f"frame_{i:05d}.color.jpg").write_bytes(b"")
    storage = Storage.from_uri(tmp_path)
    list_objects(storage)  # once first: imports, caches
    # pathlib interns path parts: the interpreter's table of interned strings may grow during the call
    ignored = [tracemalloc.Filter(False, pathlib.__file__)]
    tracemalloc.start()
    try:
        before = tracemalloc.take_snapshot().filter_traces(ignored)
        arrow_before = pa.total_allocated_bytes()
        listing = list_objects(storage)
        after = tracemalloc.take_snapshot().filter_traces(ignored)
        arrow_held = pa.total_allocated_bytes() - arrow_before
    finally:
        tracemalloc.stop()
    held = sum(stat.size_diff for stat in after.compare_to(before, "filename"))
    assert len(listing) == 2000 and listing["seq1/frame_01999.color.jpg"].size == 0
    assert held < 20 * 2000, held
    assert arrow_held < 120 * 2000, arrow_held
