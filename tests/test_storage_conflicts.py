"""S3 create-only writes that meet a concurrent conditional write (409): retried with exponential backoff,
then a clear error; large writes go through boto3's managed multipart transfer. A fake client stands in
for the server (the real-server guarantees are tests/test_storage.py's)."""

import pytest
from botocore.exceptions import ClientError

from pipelines.store import storage as storage_mod
from pipelines.store.storage import S3Storage, StorageError


def _error(code: str, status: int) -> ClientError:
    return ClientError({"Error": {"Code": code}, "ResponseMetadata": {"HTTPStatusCode": status}}, "PutObject")


class FakeClient:
    def __init__(self, outcomes):
        self.outcomes = list(outcomes)  # per put_object call: None (stored) or an exception
        self.puts, self.uploads = 0, []

    def put_object(self, **kwargs):
        self.puts += 1
        outcome = self.outcomes.pop(0) if self.outcomes else None
        if outcome is not None:
            raise outcome

    def upload_fileobj(self, fileobj, bucket, key, Config=None):
        self.uploads.append((bucket, key, len(fileobj.read()), Config))


@pytest.fixture
def fake(monkeypatch):
    delays = []
    monkeypatch.setattr(storage_mod.time, "sleep", delays.append)

    def install(outcomes):
        client = FakeClient(outcomes)
        monkeypatch.setattr(S3Storage, "client", property(lambda self: client))
        return client, delays
    return install


def test_conflicts_are_retried_with_growing_delays_until_the_write_lands(fake):
    client, delays = fake([_error("ConditionalRequestConflict", 409)] * 3)
    assert S3Storage("bucket", "run")._put_if_absent("run/_markers/x.json", b"{}") is True
    assert client.puts == 4
    assert len(delays) == 3 and delays[0] < delays[1] < delays[2]  # doubling (jitter within [0.5, 1])


def test_a_precondition_failure_after_a_conflict_means_another_writer_won(fake):
    client, delays = fake([_error("ConditionalRequestConflict", 409), _error("PreconditionFailed", 412)])
    assert S3Storage("bucket")._put_if_absent("_markers/x.json", b"{}") is False
    assert client.puts == 2 and len(delays) == 1


def test_endless_conflicts_end_in_an_error_naming_the_object(fake):
    client, _ = fake([_error("ConditionalRequestConflict", 409)] * 100)
    with pytest.raises(StorageError, match=r"s3://bucket/run/_markers/x.json: conditional write kept conflicting"):
        S3Storage("bucket", "run")._put_if_absent("run/_markers/x.json", b"{}")
    assert client.puts == storage_mod.CONFLICT_RETRIES


def test_writes_above_the_part_size_use_the_managed_multipart_transfer(fake):
    client, _ = fake([])
    s3 = S3Storage("bucket", "run")
    s3.write_bytes("small.bin", b"x" * storage_mod.MULTIPART_PART_BYTES)
    assert client.puts == 1 and client.uploads == []
    s3.write_bytes("big.bin", b"x" * (storage_mod.MULTIPART_PART_BYTES + 1))
    ((bucket, key, size, config),) = client.uploads
    assert (bucket, key, size) == ("bucket", "run/big.bin", storage_mod.MULTIPART_PART_BYTES + 1)
    assert config.multipart_chunksize == storage_mod.MULTIPART_PART_BYTES
    assert config.multipart_threshold == storage_mod.MULTIPART_PART_BYTES + 1
