"""Is a finished stage still what its manifest says? A ``_SUCCESS`` is a claim, this is the check.

Every stage lists the objects it wrote in ``<stage folder>/manifest.parquet`` (:mod:`pipelines.store.manifest`),
each with its size and sha256: the units' objects of ``map`` and ``generate``; the final model, final
checkpoint and registry entry of ``train``; each scene's regressor of ``finetune``; the report, table,
pose files and plots of ``evaluate``. Objects can be damaged after the stage finished (a truncated
upload, a deleted file, a wiped marker, a deleted model version), and a skipped stage would hand the
damage to the next one. :func:`check_stage` compares the manifest with storage:

* every unit of a unit stage's manifest still has its completion marker (``_markers/<stage>/<unit>.json``);
* every object exists with the recorded size, from one listing per top-level folder (cheap on S3:
  one request per 1,000 keys, no per-object HEAD);
* with ``deep=True`` also every object's sha256 (reads every byte, :data:`DEEP_READ_THREADS` objects at a
  time: on S3 one stream is far from the link's rate, and at most that many objects are in memory);
* an entry outside storage (a URI key, e.g. ``models:/<name>/<version>``) by the ``external``
  check the caller passes (the registry's, :func:`orchestration.registry.entry_problem`); without one
  it is counted as not checked.

The damaged units are what a rerun redoes. In a unit stage the stage's own resume check
(:func:`pipelines.store.markers.inspect_unit`) finds the same objects missing or short, or the marker
gone, and runs exactly those units again; a stage that is one piece of work is reopened first
(:func:`reopen`: its ``_SUCCESS`` and the damaged objects deleted), after which it redoes what is
missing (``finetune``: the scenes without a regressor; ``train``: the final model and registry entry
from its final checkpoint, or the training from its last complete one; ``evaluate``: all of it). The
pipeline calls this before skipping a stage; ``marepo verify`` prints it.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

from pipelines.store import markers
from pipelines.store.manifest import is_external, manifest_key, read_manifest, success_key
from pipelines.store.run_config import STAGES

log = logging.getLogger(__name__)

# Every stage lists its objects in a manifest; the unit stages' units also have completion markers.
MANIFEST_STAGES: tuple[str, ...] = STAGES
UNIT_STAGES: tuple[str, ...] = ("map", "generate")
# A check of a manifest row naming something outside storage: its problem, or "" when it is intact.
ExternalCheck = Callable[[dict], str]
DEEP_READ_THREADS = 8  # objects read at once by a deep check (a generate shard is ~12 MB at paper size)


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
    unchecked: list[str] = field(default_factory=list)  # entries outside storage left unchecked

    @property
    def ok(self) -> bool:
        return not self.damage

    @property
    def units(self) -> list[str]:
        """The units a rerun redoes (sorted); ``[""]``-free: manifest damage redoes the whole stage."""
        return sorted({d.unit for d in self.damage if d.unit})


def check_stage(storage, stage: str, deep: bool = False, external: ExternalCheck | None = None) -> StageCheck:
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
    if stage in UNIT_STAGES:
        marker_prefix = f"{markers.MARKERS}/{stage}/"
        present_markers = set(storage.list(marker_prefix))
        for unit in sorted({row["unit"] for row in manifest}):
            key = markers.marker_key(stage, unit.split("/", 1)[1])
            if key not in present_markers:
                check.damage.append(Damage(unit, key, "completion marker missing"))
    problems = _object_problems(storage, [row for row in manifest if not is_external(row["key"])], deep)
    for row in manifest:
        if not is_external(row["key"]):
            problem = problems[row["key"]]
        elif external is not None:
            problem = external(row)
        else:
            problem = ""
            check.unchecked.append(row["key"])
        if problem:
            check.damage.append(Damage(row["unit"], row["key"], problem))
    return check


def _object_problems(storage, rows: list[dict], deep: bool) -> dict[str, str]:
    """Each row's problem ("" when intact): its size from the listings, with ``deep`` its sha256 (the
    objects of the right size read in parallel)."""
    sizes = markers.listed_sizes(storage, [row["key"] for row in rows])
    problems = {row["key"]: _size_problem(row, sizes.get(row["key"])) for row in rows}
    if deep:
        todo = [row for row in rows if not problems[row["key"]]]
        with ThreadPoolExecutor(DEEP_READ_THREADS, thread_name_prefix="verify-deep") as pool:
            for row, problem in zip(todo, pool.map(lambda row: _sha256_problem(storage, row), todo)):
                problems[row["key"]] = problem
    return problems


def _size_problem(row: dict, size: int | None) -> str:
    if size is None:
        return "missing"
    if size != row["bytes"]:
        return f"{size} bytes, the manifest says {row['bytes']}"
    return ""


def _sha256_problem(storage, row: dict) -> str:
    if storage.sha256(row["key"]) != row["sha256"]:
        return "sha256 differs from the manifest's (same size, other bytes)"
    return ""


def check_run(storage, deep: bool = False, external: ExternalCheck | None = None) -> list[StageCheck]:
    """:func:`check_stage` of every stage of a run folder."""
    return [check_stage(storage, stage, deep, external) for stage in MANIFEST_STAGES]


def format_checks(checks: list[StageCheck], run_uri: str, deep: bool) -> str:
    """The report of ``marepo verify``: per stage what was checked and the units a rerun would redo."""
    how = "sizes and sha256" if deep else "sizes (--deep: also sha256)"
    lines = [f"run {run_uri}: checking {how} of the objects each stage's manifest lists"]
    for check in checks:
        if not check.claimed:
            lines.append(f"  {check.stage:<9} not finished (no {success_key(check.stage)}): nothing to check")
            continue
        unchecked = f"; not checked: {', '.join(check.unchecked)}" if check.unchecked else ""
        if check.ok:
            lines.append(f"  {check.stage:<9} ok: {check.objects - len(check.unchecked)} objects intact{unchecked}")
            continue
        lines.append(f"  {check.stage:<9} DAMAGED: {len(check.damage)} problem(s) among {check.objects} objects"
                     f"{unchecked}")
        lines += [f"            {d}" for d in check.damage]
        units = check.units
        lines.append("            a rerun redoes " + (", ".join(units) if units else "the whole stage"))
    return "\n".join(lines) + "\n"


def stage_intact(storage, stage: str, deep: bool = False, external: ExternalCheck | None = None) -> bool:
    """Whether a finished stage may be skipped: whether :func:`check_stage` finds no damage. Damage is
    logged, naming the units to redo, and a stage that is one piece of work is reopened (:func:`reopen`)
    so that the rerun redoes what is damaged."""
    check = check_stage(storage, stage, deep, external)
    if check.ok:
        return True
    log.warning("stage %s: %s exists but %d object(s) are damaged; redoing %s:\n  %s", stage, success_key(stage),
                len(check.damage), ", ".join(check.units) or "the whole stage",
                "\n  ".join(str(d) for d in check.damage[:20]))
    if stage not in UNIT_STAGES:
        reopen(storage, check)
    return False


def reopen(storage, check: StageCheck) -> None:
    """Withdraw a damaged stage's claim: its ``_SUCCESS`` first (so a crash here never leaves a claim
    over missing data), then the damaged objects, so that the stage redoes them when it runs."""
    storage.delete(success_key(check.stage))
    for damage in check.damage:
        if not is_external(damage.key) and damage.key != manifest_key(check.stage):
            storage.delete(damage.key)
