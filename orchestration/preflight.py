"""``marepo preflight``: everything a run needs, checked before the first task, with the plan printed.

:func:`check_inputs` (:mod:`pipelines.store.input_checks`) needs neither Ray nor MLflow and runs first, so
that input that cannot work fails in seconds with nothing written. Then MLflow must answer, and the
cluster the driver joins (or, for a local Ray, this machine) must be able to place every stage's request
on some node type: a live node, or one the autoscaler may launch. ``marepo run`` and ``marepo submit``
call :func:`preflight` before anything else; docs/cluster.md lists what is checked.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field

from orchestration.autoscaler import AutoscalingConfigError, NodeType, autoscaler_node_types
from orchestration.mlflow_check import check_mlflow
from orchestration.runtime import RayTokenMissing, init_ray, release_free_memory
from pipelines.config import PipelineConfig
from pipelines.store import markers
from pipelines.store.input_checks import InputReport, check_inputs
from pipelines.store.storage import Storage

log = logging.getLogger(__name__)

# Where the driver runs the stage itself (no Ray request to place).
DRIVER_STAGES = ("finetune", "evaluate")


@dataclass(frozen=True)
class StageRequest:
    """What one stage asks Ray for: ``units`` tasks (or one Ray Train run) of ``bundles`` bundles each,
    ``per_bundle`` resources per bundle, all bundles of a unit on one node when ``one_node``."""

    stage: str
    units: int
    per_bundle: dict[str, float]
    bundles: int = 1
    one_node: bool = False

    def shown(self) -> str:
        res = ", ".join(f"{v:g} {k}" for k, v in self.per_bundle.items() if v)
        many = f"{self.bundles} workers x " if self.bundles > 1 else ""
        where = " on one node" if self.one_node else ""
        return f"{many}{res}{where}"


@dataclass
class PreflightReport:
    inputs: InputReport
    problems: list[str] = field(default_factory=list)
    plan: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    def text(self) -> str:
        lines = ["preflight:", *(f"  {line}" for line in self.inputs.lines + self.plan)]
        if self.problems:
            lines.append(f"{len(self.problems)} problem(s):")
            lines += [f"  - {p}" for p in self.problems]
        else:
            lines.append("preflight: OK")
        return "\n".join(lines) + "\n"


def stage_requests(cfg: PipelineConfig, train_scenes: int, eval_scenes: int, stages) -> list[StageRequest]:
    """The Ray request of every Ray-placed stage in ``stages``, with its unit count for these scenes."""
    out = []
    if "map" in stages:
        out.append(StageRequest("map", 2 * train_scenes + eval_scenes,
                                {"CPU": cfg.map.num_cpus, "GPU": cfg.map.num_gpus, **cfg.map.resources}))
    if "generate" in stages:
        out.append(StageRequest("generate", 2 * train_scenes, {"CPU": cfg.generate.num_cpus,
                                                               "GPU": cfg.generate.num_gpus,
                                                               **cfg.generate.resources}))
    if "train" in stages:
        t = cfg.train
        out.append(StageRequest("train", 1, {"CPU": t.cpus_per_worker, "GPU": 1.0 if t.use_gpu else 0.0,
                                             **t.resources},
                                bundles=t.num_workers, one_node=t.placement_strategy == "STRICT_PACK"))
    return out


def slots(req: StageRequest, node: NodeType) -> int:
    """How many bundles of ``req`` one node of this type holds at once."""
    counts = [int(node.resources.get(k, 0.0) // v + 1e-9) for k, v in req.per_bundle.items() if v > 0]
    return min(counts) if counts else 0


def shape(node: NodeType) -> str:
    shown = {k: v for k, v in sorted(node.resources.items())
             if not k.startswith("node:") and k not in ("memory", "object_store_memory")}
    return f"{node.name}: " + (", ".join(f"{v:g} {k}" for k, v in shown.items()) or "nothing")


def placement_problems(requests_: list[StageRequest], nodes: list[NodeType]) -> list[str]:
    """Each request that the node types cannot hold: a unit's bundles on one node where ``one_node``,
    else enough bundles over all nodes (a node group the autoscaler may launch counts ``count`` times)."""
    problems = []
    shapes = "; ".join(shape(n) for n in nodes) or "none"
    for req in requests_:
        if req.one_node:
            ok = any(slots(req, n) >= req.bundles for n in nodes)
        else:
            ok = sum(slots(req, n) * (n.count if n.count > 0 else req.bundles) for n in nodes) >= req.bundles
        if req.units and not ok:
            problems.append(f"{req.stage}: no node type can hold {req.shown()} (node types: {shapes})")
    return problems


def local_node_types(cfg: PipelineConfig) -> list[NodeType]:
    """The one node of a local Ray that ``marepo run`` would start here."""
    return [NodeType("this machine (local Ray)", {"CPU": float(cfg.ray.num_cpus or os.cpu_count() or 1),
                                                  "GPU": float(_driver_gpus())})]


def cluster_node_types(autoscaling_config: str = "") -> tuple[list[NodeType], str]:
    """``(node types, where the autoscaler's came from)``: the live nodes of the joined cluster and the
    node groups its autoscaler may launch, those at 0 nodes included (:mod:`orchestration.autoscaler`)."""
    import ray
    types = []
    for node in ray.nodes():
        if node.get("Alive"):
            labels = node.get("Labels") or {}
            name = labels.get("ray.io/node-group") or node.get("NodeManagerAddress", "node")
            types.append(NodeType(f"live {name}", dict(node.get("Resources") or {})))
    groups, source = autoscaler_node_types(autoscaling_config)
    return types + groups, source


def driver_device_problems(cfg: PipelineConfig, nodes: list[NodeType], driver_gpus: int,
                           stages=DRIVER_STAGES) -> list[str]:
    """``device: auto`` of a stage in ``stages`` that runs in the driver picks the driver's node's GPU, else
    its CPU: on a driver without one while the cluster's node types have GPUs, a silent CPU run of a GPU
    stage."""
    with_gpus = [f"{n.name}: {n.resources['GPU']:g} GPU" for n in nodes if n.resources.get("GPU", 0) > 0]
    if driver_gpus or not with_gpus:
        return []
    return [f"{stage}.device: auto would run {stage} on the CPU: the driver's node has no GPU while the "
            f"cluster's node types have GPUs ({'; '.join(with_gpus)}); run the driver on a GPU node, or accept "
            f"the CPU with --set {stage}.device=cpu"
            for stage in DRIVER_STAGES if stage in stages and getattr(cfg, stage).device == "auto"]


def _driver_gpus() -> int:
    import torch  # loaded already by the config's sections
    return torch.cuda.device_count() if torch.cuda.is_available() else 0


def measured_unit_seconds(run_storage, stage: str) -> float | None:
    """Mean measured seconds per finished unit of ``stage`` in this run, from a sample of its markers
    (:func:`pipelines.store.markers.sampled_unit_seconds`: one listing and at most
    :data:`~pipelines.store.markers.MEASURED_SAMPLE` reads, whatever the stage's size); None without
    any, or when the run folder cannot be read."""
    try:
        spans = markers.sampled_unit_seconds(run_storage, stage)
    except Exception as exc:  # noqa: BLE001 - an unreadable run folder has no measurement, not a problem
        log.debug("no measured cost for %s: %s", stage, exc)
        return None
    return sum(spans) / len(spans) if spans else None


def plan_lines(cfg: PipelineConfig, requests_: list[StageRequest], nodes: list[NodeType]) -> list[str]:
    """Units, resources and, where this run has finished units of a stage, the wall clock their measured
    mean implies over the node types' parallel slots."""
    try:
        run_storage = Storage.from_uri(cfg.run.storage).child(cfg.run.name)
    except ValueError:
        run_storage = None
    lines = []
    for req in requests_:
        line = f"{req.stage}: {req.units} unit(s) of {req.shown()}"
        if req.bundles == 1 and run_storage is not None:
            parallel = sum(slots(req, n) * (n.count if n.count > 0 else 1) for n in nodes)
            per_unit = measured_unit_seconds(run_storage, req.stage)
            if per_unit is not None and parallel > 0:
                hours = req.units * per_unit / parallel / 3600
                line += f"; measured {per_unit:.1f} s per unit -> about {hours:.2f} h on {parallel} slots"
            elif parallel > 0:
                line += f"; up to {parallel} at once; no measured per-unit cost in this run yet"
        lines.append(line)
    for stage in DRIVER_STAGES:
        lines.append(f"{stage}: in the driver ({getattr(cfg, stage).device})")
    return lines


def preflight(cfg: PipelineConfig, stages, *, local_paths: bool = True, cluster: bool = True,
              datasets=None) -> PreflightReport:
    """Every check (module docstring). The inputs go first and, failing, stop it there: neither MLflow nor
    Ray is contacted. ``cluster=False`` skips MLflow and the placement check (``marepo submit``, whose
    job's driver does them on the cluster). A joined cluster stays connected for the run that follows.
    ``datasets``: the run's :class:`pipelines.store.dataset_source.RunDatasets`, whose listings the run
    that follows reuses (``marepo run`` lists each dataset once)."""
    report = PreflightReport(check_inputs(cfg, local_paths=local_paths, datasets=datasets))
    release_free_memory()  # what the scene checks' threads read and decoded
    report.problems += report.inputs.problems
    if report.problems or not cluster:
        return report
    problems, line = check_mlflow(cfg)
    report.problems += problems
    report.plan += [line] if line else []
    if cfg.ray.address:
        try:
            init_ray(cfg.ray)
        except RayTokenMissing as exc:
            report.problems.append(str(exc))
            return report
        try:
            nodes, source = cluster_node_types(cfg.ray.autoscaling_config)
        except AutoscalingConfigError as exc:
            report.problems.append(str(exc))
            return report
        report.plan.append(f"autoscaler node groups: {source}")
        report.problems += driver_device_problems(cfg, nodes, _driver_gpus(), stages)
    else:
        nodes = local_node_types(cfg)
    requests_ = stage_requests(cfg, len(report.inputs.train_scenes), len(report.inputs.eval_scenes), stages)
    report.problems += placement_problems(requests_, nodes)
    report.plan += plan_lines(cfg, requests_, nodes)
    return report
