"""Copy a local dataset folder to ``s3://bucket/prefix``: parallel, resumable, one object per file.

An object already there with the same size and content is skipped: content is compared by MD5 with
the ETag of a single-part upload, and by the ``sha256`` metadata this module stores on every object
(multipart uploads have no MD5 ETag). Uploads go through boto3's transfer manager (multipart above
``MULTIPART_BYTES``); a new object appears only when its upload completes, so an interrupted upload
is simply sent again by the next run.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

from boto3.s3.transfer import TransferConfig

from pipelines.store.listing import ObjectInfo
from pipelines.store.dataset_source import list_objects
from pipelines.store.input_files import SHA_METADATA, file_digests
from pipelines.store.storage import LocalStorage, S3Storage, Storage

MULTIPART_BYTES = 64 * 2**20


@dataclass
class UploadReport:
    sent: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    bytes_sent: int = 0
    bytes_skipped: int = 0
    seconds: float = 0.0

    def summary(self, uri: str) -> str:
        return (f"{uri}: sent {len(self.sent)} objects ({self.bytes_sent / 1e6:.1f} MB), skipped "
                f"{len(self.skipped)} already there with the same size and checksum "
                f"({self.bytes_skipped / 1e6:.1f} MB) in {self.seconds:.1f}s")


def _object_key(storage: S3Storage, key: str) -> str:
    return f"{storage.prefix}/{key}" if storage.prefix else key


def _same(storage: S3Storage, key: str, remote: ObjectInfo | None, size: int, md5: str, sha: str) -> bool:
    if remote is None or remote.size != size:
        return False
    if "-" not in remote.version:  # single-part upload: the ETag is the MD5 of the content
        return remote.version == md5
    head = storage.client.head_object(Bucket=storage.bucket, Key=_object_key(storage, key))
    return head.get("Metadata", {}).get(SHA_METADATA) == sha


def upload_dataset(local_dir: str | Path, uri: str, workers: int = 16,
                   on_object: Callable[[str, str, int], None] | None = None) -> UploadReport:
    """Upload every file under ``local_dir`` to ``uri`` (keys relative to the folder); ``on_object(action,
    key, bytes)`` is called per object with ``action`` ``"sent"`` or ``"skipped"``."""
    root = Path(local_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: no such dataset folder")
    storage = Storage.from_uri(uri)
    if not isinstance(storage, S3Storage):
        raise ValueError(f"{uri}: expected an s3://bucket/prefix destination (a local dataset is read in place)")
    local = list_objects(LocalStorage(root))
    remote = list_objects(storage)
    transfer = TransferConfig(multipart_threshold=MULTIPART_BYTES, multipart_chunksize=MULTIPART_BYTES)
    report = UploadReport()
    t0 = time.perf_counter()

    def one(key: str) -> tuple[str, str, int]:
        path, size = root / key, local[key].size
        md5, sha = file_digests(path)
        if _same(storage, key, remote.get(key), size, md5, sha):
            return "skipped", key, size
        storage.client.upload_file(str(path), storage.bucket, _object_key(storage, key),
                                   ExtraArgs={"Metadata": {SHA_METADATA: sha}}, Config=transfer)
        return "sent", key, size

    with ThreadPoolExecutor(max(1, workers)) as pool:
        for action, key, size in pool.map(one, sorted(local)):
            if action == "sent":
                report.sent.append(key)
                report.bytes_sent += size
            else:
                report.skipped.append(key)
                report.bytes_skipped += size
            if on_object is not None:
                on_object(action, key, size)
    report.seconds = time.perf_counter() - t0
    return report
