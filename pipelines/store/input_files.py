"""Single input files of a run (``encoder.path``) that may live on object storage.

A local path is used in place. An ``s3://bucket/key`` object is fetched once per node into the
dataset cache (:class:`pipelines.store.dataset_cache.SceneCache`, the same root and size bound as the
scenes, ``run.dataset_cache``): re-fetched only when its size or ETag changes, and checked on arrival
against the content checksum ``marepo datasets upload`` stores (the ``sha256`` metadata; for a
single-part upload without it, the MD5 ETag). A copy whose checksum differs is never put in place.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from pipelines.store.dataset_cache import SceneCache, default_root
from pipelines.store.listing import ObjectInfo
from pipelines.store.storage import S3Storage, Storage, _error_code, describe_error, file_blocks

SHA_METADATA = "sha256"  # object metadata written by `marepo datasets upload`
CACHE_FOLDER = "files"   # the cache's "scene" that holds an input file


class InputFileError(FileNotFoundError):
    """An input file is missing, unreadable or arrived with another checksum; the message names it."""


def file_digests(path: Path) -> tuple[str, str]:
    """``(md5, sha256)`` hex digests of a file's content, read once."""
    md5, sha = hashlib.md5(usedforsecurity=False), hashlib.sha256()
    for block in file_blocks(path):
        md5.update(block)
        sha.update(block)
    return md5.hexdigest(), sha.hexdigest()


def is_remote(location: str) -> bool:
    return location.startswith("s3://")


def _split(uri: str) -> tuple[S3Storage, str]:
    parent, _, name = uri.rstrip("/").rpartition("/")
    storage = Storage.from_uri(parent)
    if not isinstance(storage, S3Storage) or not name or parent in ("s3:", "s3:/"):
        raise InputFileError(f"{uri}: expected s3://bucket/path/to/file")
    return storage, name


def _head(storage: S3Storage, uri: str, key: str) -> dict:
    try:
        return storage.client.head_object(Bucket=storage.bucket, Key=key)
    except Exception as exc:  # botocore raises ClientError (404, 403) and endpoint errors
        code, status = _error_code(exc)
        if code in ("404", "NoSuchKey", "NotFound") or status == 404:
            raise InputFileError(f"{uri}: no such object (upload it with `marepo datasets upload`)") from None
        raise InputFileError(f"{uri}: cannot read ({describe_error(exc)})") from None


def remote_info(uri: str) -> ObjectInfo:
    """Size and ETag of the object at ``uri``; :class:`InputFileError` when it is missing or unreadable."""
    storage, name = _split(uri)
    head = _head(storage, uri, storage._key(name))
    return ObjectInfo(int(head["ContentLength"]), head["ETag"].strip('"'))


def _checked_download(storage: S3Storage, uri: str, key: str):
    def download(_key: str, path: Path) -> None:
        head = _head(storage, uri, key)
        storage.client.download_file(storage.bucket, key, str(path))
        md5, sha = file_digests(path)
        expected_sha = head.get("Metadata", {}).get(SHA_METADATA)
        etag = head["ETag"].strip('"')
        if expected_sha and expected_sha != sha:
            raise InputFileError(f"{uri}: downloaded copy has sha256 {sha}, the object's metadata says {expected_sha}")
        if not expected_sha and "-" not in etag and etag != md5:
            raise InputFileError(f"{uri}: downloaded copy has MD5 {md5}, the object's ETag is {etag}")
    return download


@contextmanager
def open_input_file(location: str | Path, cache_dir: str = "", cache_gb: float = 50.0) -> Iterator[Path]:
    """Yield a local path holding the input file at ``location`` (a path, or ``s3://bucket/key`` fetched
    into the node's cache, see the module docstring); the cached copy stays in place while the block runs."""
    if not is_remote(str(location)):
        path = Path(location)
        if not path.is_file():
            raise InputFileError(f"{path}: no such file")
        yield path
        return
    uri = str(location)
    storage, name = _split(uri)
    info = remote_info(uri)
    cache = SceneCache(default_root(cache_dir), int(cache_gb * 1e9))
    with cache.scene(uri, CACHE_FOLDER, {name: info}, _checked_download(storage, uri, storage._key(name))) as (
            folder, _record):
        yield folder / name
