"""Units of work: deterministic keys, directions, fingerprints, and the stage definition record.

A unit is one (stage, scene, direction). Its key ``<stage>/<scene>.<direction>`` names its marker,
failure and heartbeat records; its outputs have deterministic names too (no random ids), so a rerun
writes exactly the same objects.

Directions (the marepo paper's training data, two scans per Map-free scene): ``orig`` maps with scan 0
and serves scan 1; ``flip`` maps with scan 1 and serves scan 0 — every frame is used once as an unseen
query of a head trained on the other scan.

A fingerprint is the hash of everything that determines a unit's output. It is kept as named parts
(config sections, code, encoder, head, seed, inputs) so that a mismatch can say *which* changed.
"""

from __future__ import annotations

import ast
import functools
import hashlib
import json
from collections.abc import Callable
from dataclasses import dataclass, field
import importlib.util
from importlib import metadata
from pathlib import Path
from typing import Any

from marepo.config import to_dict

DIRECTIONS = ("orig", "flip")


def map_scan_index(direction: str) -> int:
    """Index of the scan the head of ``direction`` is trained on."""
    if direction not in DIRECTIONS:
        raise ValueError(f"direction: expected one of {DIRECTIONS}, got {direction!r}")
    return 0 if direction == "orig" else 1


def query_scan_index(direction: str) -> int:
    """Index of the scan the head of ``direction`` serves (its unseen frames)."""
    return 1 - map_scan_index(direction)


def unit_name(scene: str, direction: str) -> str:
    if "/" in scene or not scene:
        raise ValueError(f"scene id must be a non-empty name without '/', got {scene!r}")
    map_scan_index(direction)
    return f"{scene}.{direction}"


def parse_unit_name(name: str) -> tuple[str, str]:
    scene, _, direction = name.rpartition(".")
    map_scan_index(direction)
    return scene, direction


def digest(obj: Any) -> str:
    """sha256 of a JSON-serialisable object (sorted keys), hex."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


def config_digest(*sections: Any) -> str:
    """Hash of dataclass config sections (their full resolved values)."""
    return digest([to_dict(s) for s in sections])


_DOCSTRING_OWNERS = (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)


def source_digest(path: Path | str) -> str:
    """sha256 of a Python file's code: its syntax tree without docstrings, written back as source
    (``ast.unparse``), so without comments or layout either.

    What a unit computes is in the code, not in its prose: a rewrapped docstring, a comment or a
    reformat must not mark 900 finished heads as made by other code, while every executable change
    still changes the digest. (A new Python minor version may unparse differently: that counts as a
    code change, as Ray requires one Python version across a cluster anyway.)"""
    path = Path(path)
    tree = ast.parse(path.read_bytes(), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, _DOCSTRING_OWNERS) and node.body and _is_docstring(node.body[0]):
            node.body = node.body[1:] or [ast.Pass()]
    return hashlib.sha256(ast.unparse(tree).encode()).hexdigest()


def _is_docstring(statement: ast.stmt) -> bool:
    return (isinstance(statement, ast.Expr) and isinstance(statement.value, ast.Constant)
            and isinstance(statement.value.value, str))


def code_version(modules: list[str]) -> str:
    """Package version + the :func:`source_digest` of the files of ``modules`` (dotted names, e.g.
    ``marepo.ace.mapping``); any edit to code that shapes a unit's output changes it. Computed once
    per process: it describes the code this process runs, even if the files are edited meanwhile."""
    return _code_version(tuple(modules))


@functools.lru_cache(maxsize=None)
def _code_version(modules: tuple[str, ...]) -> str:
    try:
        version = metadata.version("marepo-scale")
    except metadata.PackageNotFoundError:
        version = "unknown"
    hashes = {}
    for module in modules:
        spec = importlib.util.find_spec(module)
        if spec is None or spec.origin is None or not Path(spec.origin).is_file():
            raise FileNotFoundError(f"code_version: no source file for module {module!r}")
        hashes[module] = source_digest(spec.origin)
    return f"{version}+{digest(hashes)[:16]}"


@dataclass(frozen=True)
class Fingerprint:
    """Named parts and their combined hash. ``changed(other)`` lists the parts that differ."""

    parts: dict[str, str]

    @property
    def value(self) -> str:
        return digest(self.parts)

    def changed(self, recorded_parts: dict[str, str]) -> list[str]:
        keys = sorted(set(self.parts) | set(recorded_parts))
        return [k for k in keys if self.parts.get(k) != recorded_parts.get(k)]


@dataclass(frozen=True)
class Unit:
    """One unit of work of a stage; ``payload`` carries what the stage function needs (picklable)."""

    stage: str
    scene: str
    direction: str
    fingerprint: Fingerprint
    payload: dict = field(default_factory=dict, compare=False, hash=False)

    @property
    def name(self) -> str:
        return unit_name(self.scene, self.direction)

    @property
    def key(self) -> str:
        return f"{self.stage}/{self.name}"


@dataclass
class UnitResult:
    """What a stage function wrote: object records from :func:`pipelines.store.markers.put` (key, bytes,
    sha256), the number of rows, and extra facts for the marker."""

    objects: list[dict]
    rows: int
    info: dict = field(default_factory=dict)


@dataclass(frozen=True)
class StageDef:
    """A stage as the executor sees it. ``run(unit, storage, attempt) -> UnitResult`` runs anywhere (no Ray);
    ``outputs(unit)`` lists the key prefixes a unit owns (deleted before a redo); ``resources`` the
    per-task resources and retry budget; ``finalize(storage, units)`` writes the manifest."""

    name: str
    run: Callable[..., UnitResult]
    outputs: Callable[[Unit], list[str]]
    num_cpus: float
    num_gpus: float
    max_retries: int
    resources: dict[str, float] = field(default_factory=dict)  # custom Ray resources per task
    finalize: Callable[..., Any] | None = None
    # Exceptions that mean "this scene's input is bad": quarantined at once, not retried.
    quarantine_on: tuple[type[BaseException], ...] = ()


RESERVED_RESOURCES = ("CPU", "GPU", "memory", "object_store_memory")


def check_custom_resources(resources: dict[str, float]) -> None:
    """A stage's ``resources``: custom Ray resource names (not CPU/GPU/memory, set by their own keys)
    with positive amounts."""
    for name, amount in resources.items():
        if name in RESERVED_RESOURCES or not name:
            raise ValueError(f"resources: {name!r} is not a custom resource (use num_cpus/num_gpus)")
        if amount <= 0:
            raise ValueError(f"resources.{name}: expected > 0, got {amount}")


def resolve_scenes(run_cfg, source=None) -> tuple[list[str], list[str]]:
    """``(train scenes, eval scenes)`` of a RunConfig: an empty train list means every scene of the
    dataset that is not an eval scene; eval scenes are ``run.eval_scenes`` then those of
    ``run.eval_datasets`` (read from their own roots). Unknown scene ids are an error naming them and
    their dataset. ``source``: the run's :class:`pipelines.store.dataset_source.RunDatasets` (listed once per
    planner; default: a new one)."""
    # Imported here: pipelines.store.dataset_source imports this module (digest).
    from pipelines.store.dataset_source import RunDatasets
    source = source or RunDatasets(run_cfg)
    available = source.main.scene_ids()
    missing = sorted(set(run_cfg.train_scenes + run_cfg.eval_scenes) - set(available))
    if missing:
        raise ValueError(f"run.train_scenes/run.eval_scenes: {missing} not found in {run_cfg.dataset}")
    for extra in run_cfg.eval_datasets:
        absent = sorted(set(extra.scenes) - set(source.extra[extra.name].scene_ids()))
        if absent:
            raise ValueError(f"run.eval_datasets {extra.name}: {absent} not found in {extra.path}")
    evals = run_cfg.all_eval_scenes()
    train = list(run_cfg.train_scenes) or [s for s in available if s not in set(evals)]
    return train, evals
