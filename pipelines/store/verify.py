"""Is a finished stage still what its manifest says? A ``_SUCCESS`` is a claim, this is the check.

A stage with units (``map``, ``generate``) lists every object its done units wrote in
``<stage>/manifest.parquet`` (:mod:`pipelines.store.manifest`), each with its size and sha256. Objects can be
damaged after the stage finished (a truncated upload, a deleted file, a wiped marker), and a skipped
stage would hand the damage to the next one. :func:`check_stage` compares the manifest with storage:

* every unit of the manifest still has its completion marker (``_markers/<stage>/<unit>.json``);
* every object exists with the recorded size, from one listing per top-level folder (cheap on S3:
  one request per 1,000 keys, no per-object HEAD);
* with ``deep=True`` also every object's sha256 (reads every byte).

The damaged units are what a rerun redoes: the stage's own resume check
(:func:`pipelines.store.markers.inspect_unit`) finds the same objects missing or short, or the marker gone,
and runs exactly those units again. The pipeline calls this before skipping a stage; ``marepo verify``
prints it.
"""

from __future__ import annotations

import hashlib
import logging
from collections import defaultdict
from dataclasses import dataclass, field

from pipelines.store import markers
from pipelines.store.manifest import manifest_key, read_manifest, success_key

log = logging.getLogger(__name__)

# Stages whose manifest lists their objects (the other stages write one _SUCCESS for one unit of work).
MANIFEST_STAGES: tuple[str, ...] = ("map", "generate")


@dataclass(frozen=True)
class Damage:
    unit: str      # unit key, e.g. "generate/s00000.orig" ("" when the manifest itself is damaged)
    key: str       # the object (or marker, or manifest) that is wrong
    problem: str

    def __str__(self) -> str:
        return f"{self.key}: {self.problem}" + (f" (unit {self.unit})" if self.unit else "")


@dataclass
class StageCheck:
    stage: str
    claimed: bool                  # a _SUCCESS exists (without it the stage claims nothing)
    objects: int = 0               # objects of the manifest that were checked
    damage: list[Damage] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.damage

    @property
    def units(self) -> list[str]:
        """The units a rerun redoes (sorted); ``[""]``-free: manifest damage redoes the whole stage."""
        return sorted({d.unit for d in self.damage if d.unit})


def check_stage(storage, stage: str, deep: bool = False) -> StageCheck:
    """Compare ``stage``'s manifest with ``storage`` (the run's Storage); see the module docstring."""
    if not storage.exists(success_key(stage)):
        return StageCheck(stage, claimed=False)
    check = StageCheck(stage, claimed=True)
    try:
        manifest = read_manifest(storage, stage).select(["unit", "key", "bytes", "sha256"]).to_pylist()
    except Exception as exc:  # noqa: BLE001 - any unreadable manifest is damage, named with its cause
        check.damage.append(Damage("", manifest_key(stage), f"unreadable manifest ({type(exc).__name__}: {exc})"))
        return check
    check.objects = len(manifest)
    marker_prefix = f"{markers.MARKERS}/{stage}/"
    present_markers = set(storage.list(marker_prefix))
    for unit in sorted({row["unit"] for row in manifest}):
        key = markers.marker_key(stage, unit.split("/", 1)[1])
        if key not in present_markers:
            check.damage.append(Damage(unit, key, "completion marker missing"))
    sizes = _listed_sizes(storage, [row["key"] for row in manifest])
    for row in manifest:
        problem = _object_problem(storage, row, sizes, deep)
        if problem:
            check.damage.append(Damage(row["unit"], row["key"], problem))
    return check


def _listed_sizes(storage, keys: list[str]) -> dict[str, int]:
    """Sizes of ``keys`` from one listing per top-level folder they live in."""
    folders = defaultdict(list)
    for key in keys:
        folders[key.split("/", 1)[0] + "/" if "/" in key else key].append(key)
    sizes: dict[str, int] = {}
    for folder in sorted(folders):
        sizes.update(storage.sizes(folder))
    return sizes


def _object_problem(storage, row: dict, sizes: dict[str, int], deep: bool) -> str:
    size = sizes.get(row["key"])
    if size is None:
        return "missing"
    if size != row["bytes"]:
        return f"{size} bytes, the manifest says {row['bytes']}"
    if deep and hashlib.sha256(storage.read_bytes(row["key"])).hexdigest() != row["sha256"]:
        return "sha256 differs from the manifest's (same size, other bytes)"
    return ""


def check_run(storage, deep: bool = False) -> list[StageCheck]:
    """:func:`check_stage` of every manifest stage of a run folder."""
    return [check_stage(storage, stage, deep) for stage in MANIFEST_STAGES]


def format_checks(checks: list[StageCheck], run_uri: str, deep: bool) -> str:
    """The report of ``marepo verify``: per stage what was checked and the units a rerun would redo."""
    how = "sizes and sha256" if deep else "sizes (--deep: also sha256)"
    lines = [f"run {run_uri}: checking {how} of the objects each stage's manifest lists"]
    for check in checks:
        if not check.claimed:
            lines.append(f"  {check.stage:<9} not finished (no {success_key(check.stage)}): nothing to check")
            continue
        if check.ok:
            lines.append(f"  {check.stage:<9} ok: {check.objects} objects intact")
            continue
        lines.append(f"  {check.stage:<9} DAMAGED: {len(check.damage)} problem(s) among {check.objects} objects")
        lines += [f"            {d}" for d in check.damage]
        units = check.units
        lines.append("            a rerun redoes " + (", ".join(units) if units else "the whole stage"))
    return "\n".join(lines) + "\n"


def stage_intact(storage, stage: str, deep: bool = False) -> bool:
    """Whether a finished stage may be skipped: True for stages without a manifest, else whether
    :func:`check_stage` finds no damage (the damage is logged, naming the units to redo)."""
    if stage not in MANIFEST_STAGES:
        return True
    check = check_stage(storage, stage, deep)
    if check.ok:
        return True
    log.warning("stage %s: %s exists but %d object(s) are damaged; redoing %s:\n  %s", stage, success_key(stage),
                len(check.damage), ", ".join(check.units) or "the whole stage",
                "\n  ".join(str(d) for d in check.damage[:20]))
    return False
