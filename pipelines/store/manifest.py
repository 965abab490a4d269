"""Stage manifests: the list of a finished stage's objects that consumers read instead of a listing.

``<stage folder>/manifest.parquet`` has one row per data object of every done unit — unit, scene,
direction, key, rows, bytes, sha256, the unit's fingerprint — and, for shard objects, the frames
they hold (``frames``: frame ids in row order, ``frame_row_start``: first row of each frame,
``variants_per_frame``: rows per frame = the original + the stored variants). For the unit stages
(``map``, ``generate``) it is built from the markers only, so it lists exactly what the markers vouch
for; the stages that are one piece of work (``train``, ``finetune``, ``evaluate``) list the outputs they
wrote (:func:`write_outputs_manifest`: a train's final model and checkpoint and its registry entry, each
scene's fine-tuned regressor, the evaluation report and pose files). ``<stage folder>/_SUCCESS`` (JSON) is
written after it, Hadoop style, with the totals and the quarantined units.
"""

from __future__ import annotations

import hashlib
import re
import time

import pyarrow as pa

from pipelines.store import markers
from pipelines.store.run_config import STAGE_FOLDER
from pipelines.store.units import Unit, digest

MANIFEST_SCHEMA = pa.schema([
    ("unit", pa.string()),
    ("scene", pa.string()),
    ("direction", pa.string()),
    ("key", pa.string()),
    ("rows", pa.int64()),
    ("bytes", pa.int64()),
    ("sha256", pa.string()),
    ("fingerprint", pa.string()),
    ("frames", pa.list_(pa.string())),
    ("frame_row_start", pa.list_(pa.int32())),
    ("variants_per_frame", pa.int16()),
])


def manifest_key(stage: str) -> str:
    return f"{STAGE_FOLDER.get(stage, stage)}/manifest.parquet"


def success_key(stage: str) -> str:
    return f"{STAGE_FOLDER.get(stage, stage)}/_SUCCESS"


def build_manifest(storage, stage: str, units: list[Unit], found: dict[str, dict] | None = None) -> pa.Table:
    """Manifest rows of the units of ``stage`` that have a valid marker (others are left out). ``found``:
    unit key -> marker, already read (by the executor); without it the markers are read."""
    rows: dict[str, list] = {name: [] for name in MANIFEST_SCHEMA.names}
    if found is None:
        read = markers.read_markers(storage, stage, [unit.name for unit in units])
        found = {f"{stage}/{name}": marker for name, marker in read.items()}
    for unit in sorted(units, key=lambda u: u.key):
        marker = found.get(unit.key)
        if marker is None or "corrupt" in marker or marker["fingerprint"] != unit.fingerprint.value:
            continue
        add_object_rows(rows, unit, marker["fingerprint"], marker["objects"])
    return pa.Table.from_pydict(rows, schema=MANIFEST_SCHEMA)


def add_object_rows(rows: dict[str, list], unit: Unit, fingerprint: str, objects: list[dict]) -> None:
    """Append one manifest row per shard object of ``unit`` (records as returned by its unit function)."""
    _append_rows(rows, unit.key, unit.scene, unit.direction, fingerprint, objects)


def _append_rows(rows: dict[str, list], unit_key: str, scene: str, direction: str, fingerprint: str,
                 objects: list[dict]) -> None:
    for obj in objects:
        frames = obj.get("frames", [])
        rows["unit"].append(unit_key)
        rows["scene"].append(scene)
        rows["direction"].append(direction)
        rows["key"].append(obj["key"])
        rows["rows"].append(int(obj.get("rows", 0)))
        rows["bytes"].append(int(obj["bytes"]))
        rows["sha256"].append(obj["sha256"])
        rows["fingerprint"].append(fingerprint)
        rows["frames"].append([f[0] for f in frames])
        rows["frame_row_start"].append([int(f[1]) for f in frames])
        rows["variants_per_frame"].append(int(obj.get("variants_per_frame", 0)))


def write_manifest(storage, stage: str, units: list[Unit], quarantined: dict[str, str],
                   retried: dict[str, int] | None = None, found: dict[str, dict] | None = None) -> dict:
    """Write ``<stage>/manifest.parquet`` then ``<stage>/_SUCCESS``; returns the summary written.
    ``retried``: unit key -> retries Ray needed in the invocation that completed the stage; ``found``
    as for :func:`build_manifest`."""
    table = build_manifest(storage, stage, units, found)
    storage.write_parquet(manifest_key(stage), table, compression="zstd")
    summary = {
        "stage": stage,
        "units": len(set(table.column("unit").to_pylist())),
        "objects": table.num_rows,
        "rows": int(sum(table.column("rows").to_pylist())),
        "bytes": int(sum(table.column("bytes").to_pylist())),
        "quarantined": dict(sorted(quarantined.items())),
        "retried": dict(sorted((retried or {}).items())),
        "manifest": manifest_key(stage),
        # Hash of the unit fingerprints: identical for identical datasets, whatever the run history.
        "dataset_fingerprint": digest(sorted(set(zip(table.column("unit").to_pylist(),
                                                     table.column("fingerprint").to_pylist())))),
        "created": time.time(),
    }
    storage.write_json(success_key(stage), summary)
    return summary


_URI = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*:/")


def is_external(key: str) -> bool:
    """Whether a manifest key is a URI (``scheme:/...``, e.g. ``models:/<name>/<version>``), not a storage key."""
    return bool(_URI.match(key))


def object_record(storage, key: str) -> dict:
    """The manifest record (key, bytes, sha256) of an object already on storage (reads it)."""
    data = storage.read_bytes(key)
    return {"key": key, "bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}


def write_outputs_manifest(storage, stage: str, outputs: list[tuple[str, dict]], summary: dict) -> dict:
    """``manifest.parquet`` then ``_SUCCESS`` of a stage that is one piece of work: ``outputs`` are
    ``(unit name, record)`` pairs, the record as :func:`object_record` or :func:`markers.put` returns it
    (a ``key`` that is a URI, :func:`is_external`, names something outside storage, e.g. ``models:/<name>/<version>``, checked
    by its owner); ``summary`` goes into ``_SUCCESS`` with the totals. Returns what ``_SUCCESS`` holds."""
    rows: dict[str, list] = {name: [] for name in MANIFEST_SCHEMA.names}
    for name, record in sorted(outputs, key=lambda o: (o[0], o[1]["key"])):
        _append_rows(rows, f"{stage}/{name}", name, "", "", [record])
    table = pa.Table.from_pydict(rows, schema=MANIFEST_SCHEMA)
    storage.write_parquet(manifest_key(stage), table, compression="zstd")
    summary = {**summary, "manifest": manifest_key(stage), "objects": table.num_rows,
               "bytes": int(sum(table.column("bytes").to_pylist()))}
    storage.write_json(success_key(stage), summary)
    return summary


def read_manifest(storage, stage: str) -> pa.Table:
    return storage.read_parquet(manifest_key(stage))


def settled_units(storage, stage: str, units: list[Unit]) -> dict[str, dict]:
    """Unit name -> its completion record (fingerprint, parts, objects with key, bytes and sha256: what
    a marker holds of them) for the ``units`` of a finished unit stage that its manifest settles
    without reading their markers: the stage's ``_SUCCESS`` exists, the unit's rows carry its planned fingerprint, its marker is
    listed and each of its objects has the manifest's size in a listing. A few requests (the HEAD, the
    manifest, a listing of the markers and one per objects' folder), none per unit; the units left
    out are for the caller to read (an unfinished stage settles none)."""
    if not storage.exists(success_key(stage)):
        return {}
    try:
        table = read_manifest(storage, stage).select(["unit", "key", "bytes", "sha256", "fingerprint"])
    except Exception:  # noqa: BLE001 - an unreadable manifest settles nothing: the markers decide
        return {}
    rows: dict[str, list[dict]] = {}
    for row in table.to_pylist():
        rows.setdefault(row["unit"], []).append(row)
    listed = set(storage.list(f"{markers.MARKERS}/{stage}/"))
    sizes = markers.listed_sizes(storage, [row["key"] for unit in units for row in rows.get(unit.key, [])])
    settled = {}
    for unit in units:
        own = rows.get(unit.key)
        intact = own and all(r["fingerprint"] == unit.fingerprint.value and sizes.get(r["key"]) == r["bytes"]
                             for r in own)
        if intact and markers.marker_key(stage, unit.name) in listed:
            settled[unit.name] = {"fingerprint": unit.fingerprint.value, "parts": unit.fingerprint.parts,
                                  "objects": [{k: r[k] for k in ("key", "bytes", "sha256")} for r in own]}
    return settled


def train_frames(manifest: pa.Table) -> pa.Table:
    """One row per frame of the shard objects: scene, direction, frame, key (shard), row_start,
    variants (rows of that frame: the original + stored variants), in manifest order."""
    out: dict[str, list] = {"scene": [], "direction": [], "frame": [], "key": [], "row_start": [], "variants": []}
    for row in manifest.to_pylist():
        for frame, start in zip(row["frames"], row["frame_row_start"]):
            out["scene"].append(row["scene"])
            out["direction"].append(row["direction"])
            out["frame"].append(frame)
            out["key"].append(row["key"])
            out["row_start"].append(start)
            out["variants"].append(row["variants_per_frame"])
    return pa.table(out, schema=pa.schema([("scene", pa.string()), ("direction", pa.string()),
                                           ("frame", pa.string()), ("key", pa.string()),
                                           ("row_start", pa.int32()), ("variants", pa.int16())]))
