"""The storage seam behaves the same on a local folder and on a real S3 server (SeaweedFS)."""

from __future__ import annotations

import base64
import hashlib
import os
import pickle
import subprocess
import sys

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from orchestration.cli import main as cli_main
from orchestration.services import free_ports
from pipelines.config import load_config
from pipelines.store.input_checks import InputReport, check_storage
from pipelines.store.storage import READ_BLOCK, TMP_PREFIX, LocalStorage, S3Storage, Storage

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_bytes_and_json_round_trip(storage):
    assert not storage.exists("a/b.bin")
    storage.write_bytes("a/b.bin", b"\x00first")
    assert storage.read_bytes("a/b.bin") == b"\x00first"
    storage.write_bytes("a/b.bin", b"second, longer")
    assert storage.read_bytes("a/b.bin") == b"second, longer"
    assert storage.size("a/b.bin") == len(b"second, longer")
    assert storage.exists("a/b.bin") and not storage.exists("a")  # a folder/prefix is not an object
    storage.write_json("doc.json", {"rows": 3, "name": "s1"})
    assert storage.read_json("doc.json") == {"rows": 3, "name": "s1"}
    storage.delete("a/b.bin")
    storage.delete("a/b.bin")  # deleting a missing object is not an error
    assert not storage.exists("a/b.bin")
    assert storage.list() == ["doc.json"]


def test_a_large_object_is_read_and_hashed_in_blocks(storage):
    data = np.random.default_rng(0).bytes(2 * READ_BLOCK + 123)
    storage.write_bytes("big/blob.bin", data)
    blocks = list(storage.read_blocks("big/blob.bin"))
    assert len(blocks) >= 3 and max(map(len, blocks)) <= READ_BLOCK
    assert b"".join(blocks) == data
    assert storage.sha256("big/blob.bin") == hashlib.sha256(data).hexdigest()


def test_missing_keys_raise_file_not_found_naming_the_uri(storage):
    for call in (storage.read_bytes, storage.read_blocks, storage.sha256, storage.size, storage.open_input_file,
                 storage.read_json, storage.read_parquet):
        with pytest.raises(FileNotFoundError, match="missing/key"):
            call("missing/key")
    assert storage.uri_of("missing/key") in _message(storage.read_bytes, "missing/key")
    storage.write_bytes("bad.json", b"{not json")
    with pytest.raises(ValueError, match="bad.json: not valid JSON"):
        storage.read_json("bad.json")


def _message(call, key) -> str:
    try:
        call(key)
    except FileNotFoundError as exc:
        return str(exc)
    raise AssertionError(f"{call} did not raise")


@pytest.mark.parametrize("key", ["", "/abs", "a//b", "a/../b", "./a", "dir/", f"x/{TMP_PREFIX}y"])
def test_bad_keys_are_rejected(storage, key):
    with pytest.raises(ValueError, match="storage key"):
        storage.write_bytes(key, b"x")


def test_list_is_recursive_sorted_relative_and_string_prefixed(storage):
    for key in ["shards/s10/orig/part-0.parquet", "shards/s1/orig/part-1.parquet", "shards/s1/orig/part-0.parquet",
                "shards/s1/flip/part-0.parquet", "_markers/map/s1.orig.json", "top.txt"]:
        storage.write_bytes(key, key.encode())
    assert storage.list() == sorted(["shards/s10/orig/part-0.parquet", "shards/s1/orig/part-1.parquet",
                                     "shards/s1/orig/part-0.parquet", "shards/s1/flip/part-0.parquet",
                                     "_markers/map/s1.orig.json", "top.txt"])
    assert storage.list("shards/s1/") == ["shards/s1/flip/part-0.parquet", "shards/s1/orig/part-0.parquet",
                                          "shards/s1/orig/part-1.parquet"]
    assert storage.list("shards/s1") == storage.list("shards/s1/") + ["shards/s10/orig/part-0.parquet"]
    assert storage.list("nothing/here/") == []
    child = storage.child("shards/s1")
    assert child.list() == ["flip/part-0.parquet", "orig/part-0.parquet", "orig/part-1.parquet"]
    assert child.read_bytes("orig/part-1.parquet") == b"shards/s1/orig/part-1.parquet"
    assert child.uri_of("orig/part-1.parquet") == storage.uri_of("shards/s1/orig/part-1.parquet")


def test_local_listing_hides_in_flight_temp_files(local_uri):
    storage = Storage.from_uri(local_uri)
    storage.write_bytes("d/real.bin", b"1")
    # What a writer killed between staging and rename leaves behind.
    (storage.root / "d" / f"{TMP_PREFIX}real.bin.123").write_bytes(b"partial")
    assert storage.list() == ["d/real.bin"]
    assert storage.list("d/") == ["d/real.bin"]


def test_empty_bookkeeping_folders_are_removed_and_others_kept(local_uri):
    storage = Storage.from_uri(local_uri)
    storage.write_json("_running/map/s1.orig.json", {"attempt": 1})
    storage.write_json("_running/generate/s1.orig.json", {"attempt": 1})  # another unit still running
    storage.delete("_running/map/s1.orig.json")
    (storage.root / "_running" / "train" / "deep").mkdir(parents=True)
    storage.remove_empty_folders("_running")
    assert sorted(p.name for p in (storage.root / "_running").iterdir()) == ["generate"]
    assert storage.list("_running/") == ["_running/generate/s1.orig.json"]
    storage.delete("_running/generate/s1.orig.json")
    storage.remove_empty_folders("_running")
    assert not (storage.root / "_running").exists()
    storage.remove_empty_folders("_running")  # nothing there: nothing to do


def test_a_write_whose_folder_was_removed_as_empty_still_lands(local_uri):
    """The folder a writer staged into can be removed by another process's remove_empty_folders before
    the writer opens its temp file: the writer makes it again."""
    storage = Storage.from_uri(local_uri)
    tmp = storage._stage(storage.root / "_running" / "map" / "s1.orig.json")
    storage.remove_empty_folders("_running")
    assert not (storage.root / "_running").exists()
    storage._write_synced(tmp, b"{}")
    assert tmp.read_bytes() == b"{}"


def test_create_only_creates_once_and_never_overwrites(storage):
    assert storage.create_only("_markers/map/s1.orig.json", b'{"rows": 1}') is True
    assert storage.create_only("_markers/map/s1.orig.json", b'{"rows": 2}') is False
    assert storage.read_bytes("_markers/map/s1.orig.json") == b'{"rows": 1}'
    assert storage.create_json("_markers/map/s2.orig.json", {"rows": 5}) is True
    assert storage.create_json("_markers/map/s2.orig.json", {"rows": 6}) is False
    assert storage.read_json("_markers/map/s2.orig.json") == {"rows": 5}
    assert storage.list("_markers/") == ["_markers/map/s1.orig.json", "_markers/map/s2.orig.json"]


def test_parquet_round_trip_folder_read_and_streaming(storage):
    part0 = pa.table({"frame": pa.array(range(0, 1000), pa.int32()), "x": pa.array([0.5] * 1000, pa.float32())})
    part1 = pa.table({"frame": pa.array(range(1000, 1500), pa.int32()), "x": pa.array([1.5] * 500, pa.float32())})
    storage.write_parquet("shards/s1/part-0.parquet", part0, row_group_size=250)
    storage.write_parquet("shards/s1/part-1.parquet", part1, compression="zstd")
    storage.write_bytes("shards/s1/_notes.txt", b"not parquet")  # ignored by a folder read

    assert storage.read_parquet("shards/s1/part-0.parquet").equals(part0)
    folder = storage.read_parquet("shards/s1")
    assert folder.num_rows == 1500 and folder.column("frame").to_pylist() == list(range(1500))
    assert storage.read_parquet(["shards/s1/part-1.parquet", "shards/s1/part-0.parquet"]).num_rows == 1500
    assert storage.read_parquet("shards/s1", columns=["x"]).column_names == ["x"]

    with storage.open_input_file("shards/s1/part-0.parquet") as f:
        parquet = pq.ParquetFile(f)
        assert parquet.metadata.num_row_groups == 4
        assert parquet.read_row_group(2).column("frame").to_pylist() == list(range(500, 750))
    # pyarrow reaches the same objects through arrow_fs / arrow_path.
    direct = pq.read_table(storage.arrow_path("shards/s1/part-1.parquet"), filesystem=storage.arrow_fs)
    assert direct.equals(part1)


def test_from_uri_forms_and_errors(tmp_path):
    local = Storage.from_uri(tmp_path / "root")
    assert isinstance(local, LocalStorage) and local.uri == str(tmp_path / "root")
    assert Storage.from_uri(f"file://{tmp_path}/root") == local
    assert local.uri_of("") == local.uri and local.uri_of("a/b") == str(tmp_path / "root" / "a" / "b")
    s3 = Storage.from_uri("s3://bucket/some/prefix/")
    assert isinstance(s3, S3Storage) and s3.uri == "s3://bucket/some/prefix"
    assert s3.uri_of("k/v.json") == "s3://bucket/some/prefix/k/v.json"
    assert s3.arrow_path("k") == "bucket/some/prefix/k" and s3.arrow_path() == "bucket/some/prefix"
    assert s3.child("run1").uri == "s3://bucket/some/prefix/run1"
    assert Storage.from_uri("s3://bucket").uri_of("k") == "s3://bucket/k"
    assert repr(s3) == "Storage('s3://bucket/some/prefix')"
    for bad, message in [("gs://bucket/x", "unsupported scheme"), ("s3:///nobucket", "expected s3://bucket"),
                         ("s3://AKIA:secret@bucket/x", "environment variables"),
                         ("s3://bucket/x?endpoint_override=h", "environment variables")]:
        with pytest.raises(ValueError, match=message):
            Storage.from_uri(bad)


_SUBPROCESS_USER = """
import base64, pickle, sys
storage = pickle.loads(base64.b64decode(sys.argv[1]))
text = storage.read_bytes("from-parent.txt").decode()
storage.write_bytes("from-child.txt", ("child saw: " + text).encode())
print(repr(storage))
"""


def test_pickled_storage_works_in_a_subprocess_and_carries_no_secret(storage, request):
    storage.write_bytes("from-parent.txt", b"hello")
    blob = pickle.dumps(storage)
    secrets = []
    if isinstance(storage, S3Storage):
        server = request.getfixturevalue("s3_server")
        secrets = [server.secret_key, server.access_key]
        storage.read_bytes("from-parent.txt")  # clients now exist in this process; still not pickled
        blob = pickle.dumps(storage)
        assert not any(s.encode() in pickle.dumps(storage.arrow_fs) for s in secrets)
    assert not any(s.encode() in blob for s in secrets) and not any(s in repr(storage) for s in secrets)
    out = subprocess.run([sys.executable, "-c", _SUBPROCESS_USER, base64.b64encode(blob).decode()],
                         capture_output=True, text=True, timeout=60, cwd=REPO_ROOT)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == repr(storage)
    assert storage.read_bytes("from-child.txt") == b"child saw: hello"


def test_large_objects_round_trip_exactly(storage):
    # Above the multipart threshold on S3 (several parts), a plain staged write locally.
    data = os.urandom(40 * 2**20 + 123)
    storage.write_bytes("big.bin", data)
    assert storage.size("big.bin") == len(data)
    assert storage.read_bytes("big.bin") == data


@pytest.fixture
def s3_env(monkeypatch, tmp_path):
    """An S3 client environment with no credentials anywhere (no profile files, no instance metadata) and
    an endpoint on a closed loopback port; a test adds what it needs."""
    for name in ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY", "AWS_SESSION_TOKEN", "AWS_PROFILE",
                 "AWS_ENDPOINT_URL_S3"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("AWS_SHARED_CREDENTIALS_FILE", str(tmp_path / "no-credentials"))
    monkeypatch.setenv("AWS_CONFIG_FILE", str(tmp_path / "no-config"))
    monkeypatch.setenv("AWS_EC2_METADATA_DISABLED", "true")
    monkeypatch.setenv("AWS_ENDPOINT_URL", f"http://127.0.0.1:{free_ports(1)[0]}")  # nothing listens there
    return monkeypatch


@pytest.mark.parametrize("credentials, names", [
    (False, ["AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY"]),
    (True, ["AWS_ENDPOINT_URL is http://127.0.0.1:", "set AWS_ENDPOINT_URL"]),
])
def test_s3_errors_name_the_variables_to_set(s3_env, tmp_path, capsys, credentials, names):
    """No credentials, or an endpoint nobody listens on: the CLI says which AWS_* variable to set (exit 2,
    no traceback), and so does preflight's problem line; nothing is written locally."""
    if credentials:
        s3_env.setenv("AWS_ACCESS_KEY_ID", "marepo-test")
        s3_env.setenv("AWS_SECRET_ACCESS_KEY", "marepo-test-secret")
    assert cli_main(["status", "demo", "--storage", "s3://bucket/runs"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and all(name in err for name in names) and "Traceback" not in err
    cfg = load_config("demo", ["run.storage=s3://bucket/runs", f"run.dataset={tmp_path}"])
    report = InputReport()
    check_storage(cfg.run, report)
    assert len(report.problems) == 1 and all(name in report.problems[0] for name in names), report.problems
    assert not any(tmp_path.iterdir())
