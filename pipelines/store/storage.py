"""The storage seam: one small interface over a local folder and an S3-compatible bucket.

``Storage.from_uri(uri)`` accepts a plain path, ``file://...`` or ``s3://bucket/prefix``. Keys are
``/``-separated paths relative to the storage root. Both backends give the same guarantees:

* whole-object writes are atomic: a reader (or a writer killed half way) sees the old object, the new
  one or none, never a partial one;
* ``create_only`` is atomic and exclusive: of concurrent writers exactly one gets ``True``;
* ``list`` is recursive, sorted, relative to the root and never shows in-flight temporary files.

S3 settings come from the environment only (``AWS_ACCESS_KEY_ID``, ``AWS_SECRET_ACCESS_KEY``,
``AWS_SESSION_TOKEN``, ``AWS_DEFAULT_REGION``/``AWS_REGION``, and the endpoint override
``AWS_ENDPOINT_URL_S3`` or ``AWS_ENDPOINT_URL``), read lazily in each process. A pickled ``Storage``
carries only its URI, so it can be sent to Ray tasks without carrying secrets; the receiving process
needs the same variables: credentials from its own environment (never a Ray ``runtime_env``), the
endpoint and region forwarded by the driver (``orchestration.runtime.forward_s3_env``).
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import os
import random
import threading
import time
import uuid
from abc import ABC, abstractmethod
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import pyarrow as pa
import pyarrow.dataset as pads
import pyarrow.fs as pafs
import pyarrow.parquet as pq

log = logging.getLogger(__name__)

# In-flight local writes are staged under this name prefix next to their destination; list() hides them.
TMP_PREFIX = ".marepo-tmp-"
# S3 objects above this size are uploaded in parts of this size: a multipart upload becomes visible only
# when it is completed, so a writer killed half way leaves nothing behind that a reader could see.
MULTIPART_PART_BYTES = 16 * 2**20
READ_BLOCK = 2**20  # bytes per block of Storage.read_blocks
# A conditional write that meets another one in flight (409) is retried with exponential backoff and
# jitter: 0.05 s doubling, ~6 s over all tries.
CONFLICT_RETRIES = 8
CONFLICT_BACKOFF_S = 0.05


class StorageError(RuntimeError):
    """The storage backend cannot give a guarantee this interface promises (e.g. conditional writes)."""


def _check_key(key: str) -> str:
    if not isinstance(key, str) or not key or key.startswith("/") or key.endswith("/"):
        raise ValueError(f"storage key must be a non-empty relative path without a trailing '/', got {key!r}")
    parts = key.split("/")
    if any(p in ("", ".", "..") for p in parts):
        raise ValueError(f"storage key must not contain empty, '.' or '..' components, got {key!r}")
    if any(p.startswith(TMP_PREFIX) for p in parts):
        raise ValueError(f"storage key must not use the reserved prefix {TMP_PREFIX!r}, got {key!r}")
    return key


def _check_prefix(prefix: str) -> str:
    if prefix.startswith("/") or any(p in (".", "..") for p in prefix.split("/")):
        raise ValueError(f"list prefix must be relative without '.' or '..' components, got {prefix!r}")
    return prefix


def file_blocks(path: Path) -> Iterator[bytes]:
    """A file's bytes in blocks of at most :data:`READ_BLOCK`."""
    with open(path, "rb") as f:
        while block := f.read(READ_BLOCK):
            yield block


def sha256_of(blocks: Iterable[bytes]) -> str:
    """The hex sha256 of the bytes of ``blocks`` (e.g. :func:`file_blocks`), one block in memory at a time."""
    digest = hashlib.sha256()
    for block in blocks:
        digest.update(block)
    return digest.hexdigest()


class Storage(ABC):
    """A root URI plus the operations every stage uses. Build one with :meth:`from_uri`."""

    uri: str

    @staticmethod
    def from_uri(uri: str | os.PathLike) -> Storage:
        """``/path``, ``relative/path``, ``file:///path`` -> local folder; ``s3://bucket[/prefix]`` -> S3."""
        text = os.fspath(uri)
        if text.startswith("s3://"):
            parsed = urlparse(text)
            if not parsed.netloc:
                raise ValueError(f"S3 URI {text!r}: expected s3://bucket[/prefix]")
            if parsed.query or parsed.params or parsed.fragment or "@" in parsed.netloc:
                raise ValueError(f"S3 URI {text!r}: credentials, endpoints and options come from the "
                                 "AWS_* environment variables, not the URI")
            return S3Storage(parsed.netloc, parsed.path.strip("/"))
        if text.startswith("file://"):
            return LocalStorage(Path(urlparse(text).path))
        if "://" in text:
            raise ValueError(f"storage URI {text!r}: unsupported scheme (expected a path, file:// or s3://)")
        return LocalStorage(Path(text))

    # --- backend primitives -------------------------------------------------------------------------

    @abstractmethod
    def read_bytes(self, key: str) -> bytes:
        """The object's bytes; FileNotFoundError naming the URI if it does not exist."""

    @abstractmethod
    def read_blocks(self, key: str) -> Iterator[bytes]:
        """The object's bytes in blocks of at most :data:`READ_BLOCK` (one GET on S3), for reading a large
        object without holding it whole; FileNotFoundError naming the URI if it does not exist."""

    @abstractmethod
    def write_bytes(self, key: str, data: bytes) -> None:
        """Write (or replace) the whole object atomically."""

    @abstractmethod
    def create_only(self, key: str, data: bytes) -> bool:
        """Create the object only if absent, atomically; False (and nothing written) if it exists."""

    @abstractmethod
    def exists(self, key: str) -> bool:
        """Whether an object exists at ``key`` (folders/prefixes are not objects)."""

    @abstractmethod
    def delete(self, key: str) -> None:
        """Remove the object; deleting a missing object is not an error."""

    @abstractmethod
    def list(self, prefix: str = "") -> list[str]:
        """Sorted keys of all objects whose key starts with ``prefix`` (a string prefix, as in S3:
        end it with '/' to list one folder)."""

    @abstractmethod
    def size(self, key: str) -> int:
        """The object's size in bytes; FileNotFoundError naming the URI if it does not exist."""

    @abstractmethod
    def sizes(self, prefix: str = "") -> dict[str, int]:
        """``key -> size in bytes`` of the objects :meth:`list` shows for ``prefix``, from the listing
        itself (one request per 1,000 keys on S3): how finished stages are checked cheaply."""

    @abstractmethod
    def write_parquet(self, key: str, table: pa.Table, **pq_kwargs: Any) -> None:
        """Write ``table`` as one Parquet object atomically (kwargs go to ``pq.write_table``)."""

    def remove_empty_folders(self, prefix: str) -> None:
        """Remove the folder ``prefix`` and the folders under it that hold no file (bookkeeping folders
        whose records are all gone). A folder with anything in it is kept. Object stores have no
        folders: nothing to do."""

    @abstractmethod
    def child(self, prefix: str) -> Storage:
        """A Storage rooted at ``<root>/<prefix>``."""

    @abstractmethod
    def uri_of(self, key: str) -> str:
        """Location of ``key`` for humans and tools: an absolute path (local) or ``s3://bucket/key``;
        ``uri_of("")`` is the root itself."""

    @property
    @abstractmethod
    def arrow_fs(self) -> pafs.FileSystem:
        """A pyarrow filesystem for this backend (use with :meth:`arrow_path`)."""

    @abstractmethod
    def arrow_path(self, key: str = "") -> str:
        """The path of ``key`` (or of the root, for ``""``) inside :attr:`arrow_fs`."""

    # --- shared operations --------------------------------------------------------------------------

    def read_json(self, key: str) -> Any:
        data = self.read_bytes(key)
        try:
            return json.loads(data)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{self.uri_of(key)}: not valid JSON: {exc}") from None

    def write_json(self, key: str, obj: Any) -> None:
        self.write_bytes(key, _json_bytes(obj))

    def create_json(self, key: str, obj: Any) -> bool:
        """:meth:`create_only` for a JSON document (markers)."""
        return self.create_only(key, _json_bytes(obj))

    def read_parquet(self, key_or_keys: str | list[str], columns: list[str] | None = None) -> pa.Table:
        """Read Parquet objects into one table. A key that is not an object but a folder reads every
        ``*.parquet`` object under it, in key order."""
        keys = [key_or_keys] if isinstance(key_or_keys, str) else list(key_or_keys)
        if not keys:
            raise ValueError("read_parquet: no keys given")
        files: list[str] = []
        for key in keys:
            _check_key(key)
            if self.exists(key):
                files.append(key)
                continue
            inside = [k for k in self.list(key + "/") if k.endswith(".parquet")]
            if not inside:
                raise FileNotFoundError(f"{self.uri_of(key)}: no such Parquet object or folder of *.parquet")
            files.extend(inside)
        dataset = pads.dataset([self.arrow_path(k) for k in files], format="parquet", filesystem=self.arrow_fs)
        return dataset.to_table(columns=columns)

    def sha256(self, key: str) -> str:
        """The hex sha256 of the object's bytes, read in blocks (:meth:`read_blocks`)."""
        return sha256_of(self.read_blocks(key))

    def open_input_file(self, key: str) -> pa.NativeFile:
        """A random-access file (e.g. for ``pq.ParquetFile`` to stream row groups). Close it after use."""
        _check_key(key)
        if not self.exists(key):
            raise FileNotFoundError(f"{self.uri_of(key)}: no such object")
        return self.arrow_fs.open_input_file(self.arrow_path(key))

    def __repr__(self) -> str:
        return f"Storage({self.uri!r})"

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Storage) and type(other) is type(self) and other.uri == self.uri

    def __hash__(self) -> int:
        return hash((type(self).__name__, self.uri))


def _json_bytes(obj: Any) -> bytes:
    return (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode()


# ------------------------------------------------------------------------------------------------------
# Local folder
# ------------------------------------------------------------------------------------------------------


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class LocalStorage(Storage):
    """A folder. Writes go to a temp file in the destination folder, fsync, then ``os.replace``
    (atomic on POSIX); ``create_only`` hard-links the finished temp file, which fails if the name exists."""

    def __init__(self, root: Path):
        self.root = Path(os.path.abspath(Path(root).expanduser()))
        self.uri = str(self.root)

    def _path(self, key: str) -> Path:
        return self.root / _check_key(key)

    def uri_of(self, key: str) -> str:
        return str(self._path(key)) if key else self.uri

    def _stage(self, path: Path) -> Path:
        path.parent.mkdir(parents=True, exist_ok=True)
        return path.parent / f"{TMP_PREFIX}{path.name}.{uuid.uuid4().hex}"

    @staticmethod
    def _open_new(tmp: Path):
        try:
            return open(tmp, "xb")
        except FileNotFoundError:
            # remove_empty_folders (another process) took the folder away after _stage made it.
            tmp.parent.mkdir(parents=True, exist_ok=True)
            return open(tmp, "xb")

    @classmethod
    def _write_synced(cls, tmp: Path, data: bytes) -> None:
        with cls._open_new(tmp) as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())

    def read_bytes(self, key: str) -> bytes:
        path = self._path(key)
        try:
            return path.read_bytes()
        except (FileNotFoundError, IsADirectoryError):
            raise FileNotFoundError(f"{path}: no such object") from None

    def read_blocks(self, key: str) -> Iterator[bytes]:
        path = self._path(key)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such object")
        return file_blocks(path)

    def write_bytes(self, key: str, data: bytes) -> None:
        path = self._path(key)
        tmp = self._stage(path)
        try:
            self._write_synced(tmp, data)
            os.replace(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)
        _fsync_dir(path.parent)

    def create_only(self, key: str, data: bytes) -> bool:
        path = self._path(key)
        tmp = self._stage(path)
        try:
            self._write_synced(tmp, data)
            try:
                os.link(tmp, path)
            except FileExistsError:
                return False
        finally:
            tmp.unlink(missing_ok=True)
        _fsync_dir(path.parent)
        return True

    def exists(self, key: str) -> bool:
        return self._path(key).is_file()

    def delete(self, key: str) -> None:
        self._path(key).unlink(missing_ok=True)

    def list(self, prefix: str = "") -> list[str]:
        _check_prefix(prefix)
        # Walk only the deepest folder that can contain matches, then filter by the string prefix.
        folder = self.root / prefix.rsplit("/", 1)[0] if "/" in prefix else self.root
        if not folder.is_dir():
            return []
        keys = []
        for dirpath, dirnames, filenames in os.walk(folder):
            dirnames[:] = [d for d in dirnames if not d.startswith(TMP_PREFIX)]
            rel_dir = Path(dirpath).relative_to(self.root).as_posix()
            for name in filenames:
                if name.startswith(TMP_PREFIX):
                    continue
                key = name if rel_dir == "." else f"{rel_dir}/{name}"
                if key.startswith(prefix):
                    keys.append(key)
        return sorted(keys)

    def size(self, key: str) -> int:
        path = self._path(key)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such object")
        return path.stat().st_size

    def sizes(self, prefix: str = "") -> dict[str, int]:
        out = {}
        for key in self.list(prefix):
            try:
                out[key] = (self.root / key).stat().st_size
            except FileNotFoundError:  # deleted since the listing: absent, as on S3
                continue
        return out

    def write_parquet(self, key: str, table: pa.Table, **pq_kwargs: Any) -> None:
        path = self._path(key)
        tmp = self._stage(path)
        try:
            with self._open_new(tmp) as f:
                pq.write_table(table, f, **pq_kwargs)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)
        _fsync_dir(path.parent)

    def remove_empty_folders(self, prefix: str) -> None:
        folder = self._path(prefix.strip("/"))
        if not folder.is_dir():
            return
        for dirpath, _, _ in os.walk(folder, topdown=False):  # children first
            try:
                os.rmdir(dirpath)
            except OSError:
                continue  # not empty (e.g. another driver's unit is running) or already gone

    def child(self, prefix: str) -> LocalStorage:
        return LocalStorage(self._path(prefix.strip("/")))

    @property
    def arrow_fs(self) -> pafs.FileSystem:
        return pafs.LocalFileSystem()

    def arrow_path(self, key: str = "") -> str:
        return str(self._path(key)) if key else str(self.root)


# ------------------------------------------------------------------------------------------------------
# S3
# ------------------------------------------------------------------------------------------------------


def s3_endpoint_url() -> str | None:
    """The endpoint override from the environment (service-specific variable first, as the AWS SDKs do)."""
    return os.environ.get("AWS_ENDPOINT_URL_S3") or os.environ.get("AWS_ENDPOINT_URL") or None


def s3_region() -> str:
    return os.environ.get("AWS_DEFAULT_REGION") or os.environ.get("AWS_REGION") or "us-east-1"


def _error_code(exc: Exception) -> tuple[str, int]:
    response = getattr(exc, "response", {}) or {}
    code = str(response.get("Error", {}).get("Code", ""))
    status = int(response.get("ResponseMetadata", {}).get("HTTPStatusCode", 0) or 0)
    return code, status


# Error codes of a store that refused the request's credentials (AWS, MinIO and SeaweedFS spell them so).
_REFUSED_CREDENTIALS = ("InvalidAccessKeyId", "SignatureDoesNotMatch", "InvalidToken", "ExpiredToken")


def s3_hint(exc: BaseException) -> str:
    """What to set when ``exc`` says the S3 client has no usable credentials or cannot reach its
    endpoint ('' for any other error): the ``AWS_*`` variables this module reads."""
    from botocore.exceptions import (ClientError, ConnectTimeoutError, CredentialRetrievalError,
                                     EndpointConnectionError, NoCredentialsError, PartialCredentialsError)
    if isinstance(exc, (NoCredentialsError, PartialCredentialsError, CredentialRetrievalError)):
        return ("no S3 credentials: set AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY (AWS_SESSION_TOKEN too for "
                "temporary ones), or AWS_PROFILE")
    if isinstance(exc, (EndpointConnectionError, ConnectTimeoutError)):
        endpoint = s3_endpoint_url()
        now = f"AWS_ENDPOINT_URL is {endpoint}" if endpoint else "no AWS_ENDPOINT_URL is set (AWS's own endpoint)"
        return f"cannot reach the S3 endpoint ({now}): set AWS_ENDPOINT_URL to the store's http(s)://host:port"
    if isinstance(exc, ClientError) and _error_code(exc)[0] in _REFUSED_CREDENTIALS:
        return "the store refused the credentials: check AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY"
    return ""


def describe_error(exc: BaseException) -> str:
    """``exc`` on one line as ``Type: message``, followed by :func:`s3_hint`'s advice when it has any."""
    text = f"{type(exc).__name__}: {' '.join(str(exc).split())}"
    hint = s3_hint(exc) if "botocore" in type(exc).__module__ else ""
    return f"{text}; {hint}" if hint else text


# boto3 and botocore are imported on first S3 use (here and in S3Storage's methods): local runs and
# ``marepo --help`` never pay their ~0.3 s import.

# Per-process S3 clients, built from the environment on first use and shared by every S3Storage of this
# process. Keyed by PID (a forked child must not reuse its parent's sockets) and by the settings, so a
# changed environment gets a new client. Module state: never pickled with a Storage.
_S3_CLIENTS: dict[tuple, Any] = {}
_S3_CONDITIONAL_OK: set[tuple] = set()
_S3_LOCK = threading.Lock()


MAX_POOL_CONNECTIONS = 32


def _s3_settings() -> tuple:
    names = ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY", "AWS_SESSION_TOKEN", "AWS_PROFILE")
    return (os.getpid(), s3_endpoint_url(), s3_region(), *(os.environ.get(n) for n in names))


def _s3_cached(kind: str, build):
    key = (kind, *_s3_settings())
    with _S3_LOCK:
        if key not in _S3_CLIENTS:
            _S3_CLIENTS[key] = build()
        return _S3_CLIENTS[key]


def boto_config():
    """botocore settings for any S3-compatible store: path-style addressing for a custom endpoint only
    (MinIO, SeaweedFS and friends rarely have wildcard DNS; AWS itself wants virtual-hosted style), and
    checksums only where the operation requires them (botocore >= 1.36 otherwise sends CRC32 trailers
    that GCS and older MinIO reject)."""
    from botocore.config import Config
    return Config(s3={"addressing_style": "path"} if s3_endpoint_url() else {},
                  request_checksum_calculation="when_required", response_checksum_validation="when_required",
                  retries={"max_attempts": 5, "mode": "standard"},
                  # One client serves the process's reading threads (16 marker/status readers, 16 range
                  # readers of the training loader): botocore's default pool of 10 would drop and reopen
                  # a connection for every request above 10 at once.
                  max_pool_connections=MAX_POOL_CONNECTIONS)


def _multipart_config():
    """boto3's transfer settings for :meth:`S3Storage.write_bytes` above ``MULTIPART_PART_BYTES``."""
    from boto3.s3.transfer import TransferConfig
    return TransferConfig(multipart_threshold=MULTIPART_PART_BYTES + 1, multipart_chunksize=MULTIPART_PART_BYTES)


def _build_boto_client():
    import boto3
    return boto3.session.Session().client("s3", endpoint_url=s3_endpoint_url(), region_name=s3_region(),
                                          config=boto_config())


def _build_arrow_fs() -> pafs.S3FileSystem:
    kwargs: dict[str, Any] = {"region": s3_region()}
    endpoint = s3_endpoint_url()
    if endpoint:
        parsed = urlparse(endpoint)
        if parsed.scheme not in ("http", "https") or not parsed.netloc:
            raise ValueError(f"AWS_ENDPOINT_URL={endpoint!r}: expected http(s)://host[:port]")
        kwargs.update(endpoint_override=parsed.netloc, scheme=parsed.scheme, force_virtual_addressing=False)
    return pafs.S3FileSystem(**kwargs)


class S3Storage(Storage):
    """``s3://bucket/prefix`` on AWS or any S3-compatible endpoint (path-style for custom endpoints).

    Bytes, listing and conditional writes go through boto3; Parquet through ``pyarrow.fs.S3FileSystem``
    built with the endpoint and region from the environment and *without* explicit keys, so that it
    reads credentials through the AWS default chain in whichever process uses it and its pickle (e.g.
    Ray Train's ``storage_filesystem``) carries no secret.
    """

    def __init__(self, bucket: str, prefix: str = ""):
        self.bucket = bucket
        self.prefix = prefix.strip("/")
        self.uri = f"s3://{bucket}/{self.prefix}" if self.prefix else f"s3://{bucket}"

    @property
    def client(self):
        """The boto3 S3 client of this process."""
        return _s3_cached("boto3", _build_boto_client)

    @property
    def arrow_fs(self) -> pafs.FileSystem:
        return _s3_cached("arrow", _build_arrow_fs)

    def _key(self, key: str) -> str:
        _check_key(key)
        return f"{self.prefix}/{key}" if self.prefix else key

    def uri_of(self, key: str) -> str:
        return f"s3://{self.bucket}/{self._key(key)}" if key else self.uri

    def arrow_path(self, key: str = "") -> str:
        if not key:
            return f"{self.bucket}/{self.prefix}" if self.prefix else self.bucket
        return f"{self.bucket}/{self._key(key)}"

    def _body(self, key: str):
        """The object's streaming body (one GET); FileNotFoundError naming the URI if it does not exist."""
        from botocore.exceptions import ClientError
        try:
            return self.client.get_object(Bucket=self.bucket, Key=self._key(key))["Body"]
        except ClientError as exc:
            if _error_code(exc)[0] in ("NoSuchKey", "404", "NotFound"):
                raise FileNotFoundError(f"{self.uri_of(key)}: no such object") from None
            raise

    def read_bytes(self, key: str) -> bytes:
        return self._body(key).read()

    def read_blocks(self, key: str) -> Iterator[bytes]:
        body = self._body(key)  # here, so that a missing object raises before the first block is asked for

        def blocks() -> Iterator[bytes]:
            with body:
                yield from body.iter_chunks(READ_BLOCK)
        return blocks()

    def write_bytes(self, key: str, data: bytes) -> None:
        data = bytes(data)
        if len(data) <= MULTIPART_PART_BYTES:
            self.client.put_object(Bucket=self.bucket, Key=self._key(key), Body=data)
        else:
            # boto3's managed transfer: parts in parallel, the upload aborted if a part fails.
            self.client.upload_fileobj(io.BytesIO(data), self.bucket, self._key(key), Config=_multipart_config())

    def _put_if_absent(self, object_key: str, data: bytes) -> bool:
        from botocore.exceptions import ClientError
        for attempt in range(CONFLICT_RETRIES):
            try:
                self.client.put_object(Bucket=self.bucket, Key=object_key, Body=data, IfNoneMatch="*")
                return True
            except ClientError as exc:
                code, status = _error_code(exc)
                if code == "PreconditionFailed" or status == 412:
                    return False
                if code == "ConditionalRequestConflict" or status == 409:
                    # A concurrent conditional write is in flight; once it lands, ours gets its 412.
                    time.sleep(CONFLICT_BACKOFF_S * 2**attempt * random.uniform(0.5, 1.0))
                    continue
                if code in ("NotImplemented", "InvalidArgument") or status == 501:
                    raise StorageError(f"{self.uri}: the S3 endpoint rejected a conditional write "
                                       f"(If-None-Match: *): {code}; create-only markers need a server "
                                       "that supports conditional writes") from None
                raise
        raise StorageError(f"s3://{self.bucket}/{object_key}: conditional write kept conflicting "
                           f"({CONFLICT_RETRIES} tries with exponential backoff)")

    def _require_conditional_writes(self) -> None:
        """Fail loudly on servers that silently ignore If-None-Match (they would let two writers win).
        Probed once per process and bucket with a scratch object under the root."""
        checked = (s3_endpoint_url(), self.bucket)
        if checked in _S3_CONDITIONAL_OK:
            return
        probe = f"{self.prefix}/" if self.prefix else ""
        probe += f"{TMP_PREFIX}probe-{uuid.uuid4().hex}"
        try:
            first = self._put_if_absent(probe, b"1")
            second = self._put_if_absent(probe, b"2")
        finally:
            self.client.delete_object(Bucket=self.bucket, Key=probe)
        if not (first and not second):
            raise StorageError(f"{self.uri}: the S3 endpoint ignores conditional writes (If-None-Match: *); "
                               "create-only markers would race. Use a server that supports them.")
        _S3_CONDITIONAL_OK.add(checked)

    def create_only(self, key: str, data: bytes) -> bool:
        object_key = self._key(key)
        self._require_conditional_writes()
        return self._put_if_absent(object_key, bytes(data))

    def _head(self, key: str) -> dict | None:
        from botocore.exceptions import ClientError
        try:
            return self.client.head_object(Bucket=self.bucket, Key=self._key(key))
        except ClientError as exc:
            if _error_code(exc)[0] in ("NoSuchKey", "404", "NotFound"):
                return None
            raise

    def exists(self, key: str) -> bool:
        return self._head(key) is not None

    def delete(self, key: str) -> None:
        self.client.delete_object(Bucket=self.bucket, Key=self._key(key))

    def list(self, prefix: str = "") -> list[str]:
        return sorted(self.sizes(prefix))

    def sizes(self, prefix: str = "") -> dict[str, int]:
        _check_prefix(prefix)
        root = f"{self.prefix}/" if self.prefix else ""
        out = {}
        for page in self.client.get_paginator("list_objects_v2").paginate(Bucket=self.bucket,
                                                                         Prefix=root + prefix):
            for item in page.get("Contents", []):
                key = item["Key"][len(root):]
                # Folder markers (some tools create "dir/" objects) and probe objects are not data.
                if key and not key.endswith("/") and not any(p.startswith(TMP_PREFIX) for p in key.split("/")):
                    out[key] = int(item["Size"])
        return out

    def size(self, key: str) -> int:
        head = self._head(key)
        if head is None:
            raise FileNotFoundError(f"{self.uri_of(key)}: no such object")
        return int(head["ContentLength"])

    def write_parquet(self, key: str, table: pa.Table, **pq_kwargs: Any) -> None:
        # Serialise in memory, then one atomic upload (single PUT or multipart completed at the end).
        buffer = io.BytesIO()
        pq.write_table(table, buffer, **pq_kwargs)
        self.write_bytes(key, buffer.getbuffer())

    def child(self, prefix: str) -> S3Storage:
        return S3Storage(self.bucket, self._key(prefix.strip("/")))
