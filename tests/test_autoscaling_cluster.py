"""The pipeline on Ray's own autoscaler, as a fresh KubeRay or ``ray up`` cluster starts it: a head with no
CPUs and the worker groups of infra/k8s/raycluster.yaml at 0 nodes (:mod:`autoscaling_cluster`: the fake
multi-node provider, each launched node a real raylet on its own loopback address).

Preflight sees the groups through the autoscaler's own config (``ray.autoscaling_config``, as for a
``ray start --autoscaling-config`` head) and refuses, before any node is launched, a request no group can
hold and ``device: auto`` for the driver's stages (the head has no GPU, the groups declare GPUs). The
tiny pipeline then runs through Ray Jobs: map and generate units launch and run on map-group nodes only,
training launches the train group's node (its GPUs stood in by the group's ``marepo_train`` resource:
training runs on the CPU here), and the autoscaler removes every idle node afterwards.
"""

from __future__ import annotations

import ipaddress
import os
import shlex
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest
import yaml
from ray._raylet import GcsClient
from ray.exceptions import RpcError
from ray.core.generated.gcs_pb2 import GcsNodeInfo
from ray.util.state import list_actors

from autoscaling_cluster import GROUP_LABEL, manifest_groups, start_autoscaling_head
from orchestration import jobs
from orchestration.services import venv_bin
from pipeline_helpers import assert_pipeline_outputs, tiny_world, wait_for
from pipelines.config import load_config
from pipelines.store.run_config import STAGES
from pipelines.store.storage import Storage
from test_cluster import CLUSTER_OVERRIDES, _nested, _wait

pytestmark = pytest.mark.slow

# Scaled to this machine: a map node holds one map unit (its one declared GPU) and the train node both
# Ray Train workers (1 CPU each).
SCALE = {"map-workers": {"CPU": 1, "max_workers": 2}, "train-workers": {"CPU": 2, "max_workers": 1}}
IDLE_TIMEOUT_S = 6.0


def _config(folder: Path, name: str, *more: str) -> Path:
    overrides = [*CLUSTER_OVERRIDES, f"run.name={name}", f"run.dataset={tiny_world()}",
                 f"run.storage={folder / 'runs'}", f"run.dataset_cache={folder / 'cache'}",
                 f"encoder.path={load_config('demo').encoder.resolved_path()}", *more]
    path = folder / f"{name}.yaml"
    path.write_text(yaml.safe_dump({"base": "mapfree-paper", **_nested(overrides)}))
    load_config(str(path))  # a typo here should fail now, not inside the job
    return path


@dataclass(frozen=True)
class Node:
    node_id: str
    node_ip: str
    alive: bool
    is_head_node: bool
    group: str
    start_s: float


def _nodes(head) -> list[Node]:
    """Every node the cluster has had, from the GCS node table that ``ray.nodes()`` reads (read here
    without joining the cluster: this test process may hold the session's local Ray)."""
    try:
        infos = GcsClient(head.address).get_all_node_info(timeout=30).values()
    except RpcError:  # a GCS slow to answer on this loaded machine: the caller's wait polls again
        return []
    return [Node(info.node_id.hex(), info.node_manager_address, info.state == GcsNodeInfo.ALIVE,
                 info.is_head_node, dict(info.labels).get(GROUP_LABEL, "head" if info.is_head_node else "?"),
                 info.start_time_ms / 1000) for info in infos]


def _run_job(client, argv: list[str], submission_id: str) -> tuple[str, str, float]:
    t0 = time.monotonic()
    client.submit_job(entrypoint=shlex.join(argv), submission_id=submission_id)
    status = _wait(client, submission_id)
    return status, client.get_job_logs(submission_id), time.monotonic() - t0


@pytest.fixture
def autoscaling_head():
    env = {"PATH": f"{Path(venv_bin('marepo')).parent}{os.pathsep}{os.environ['PATH']}",
           "RAY_TRAIN_HEALTH_CHECK_INTERVAL_S": "0.2"}
    head, config = start_autoscaling_head(manifest_groups(SCALE), IDLE_TIMEOUT_S, extra_env=env)
    try:
        yield head, config
    finally:
        head.stop()


# Its head and nodes are at the fixed loopback addresses 127.0.0.2 and up, like the other loopback
# cluster test's: one xdist worker runs both, one after the other (scripts/test.sh runs -n 2).
@pytest.mark.xdist_group("loopback-cluster")
@pytest.mark.timeout(1500)
def test_the_pipeline_on_a_fresh_autoscaling_cluster(autoscaling_head, tmp_path):
    head, autoscaling_config = autoscaling_head
    client = jobs.client(head.dashboard_url)
    # The head alone, 0 CPUs (its raylet registers a while after the Jobs API answers).
    assert [n.node_ip for n in wait_for(lambda: _nodes(head), 180, "the head's node")] == [head.node_ip]
    see_groups = ["--set", f"ray.autoscaling_config={autoscaling_config}"]

    # Refused in seconds, nothing launched: a generate request no group holds, and device auto in the driver.
    refused = _config(tmp_path, "refused", "finetune.device=auto", "evaluate.device=auto",
                      "generate.resources={marepo_map: 1, marepo_nowhere: 1}")
    status, logs, seconds = _run_job(client, ["marepo", "preflight", str(refused), *see_groups], "refused")
    assert status == "FAILED", logs[-3000:]
    assert "generate: no node type can hold 1 CPU, 0.5 GPU, 1 marepo_map, 1 marepo_nowhere (node types: " in logs
    assert "autoscaler map-workers: 1 CPU, 1 GPU, 1000 marepo_map" in logs
    assert "autoscaler train-workers: 2 CPU, 8 GPU, 1000 marepo_train" in logs
    assert "map: no node type" not in logs and "train: no node type" not in logs
    assert "--set finetune.device=cpu" in logs and "--set evaluate.device=cpu" in logs
    assert [n.node_ip for n in _nodes(head)] == [head.node_ip], "a refused preflight launched a node"
    print(f"refused preflight job: {seconds:.1f} s", file=sys.stderr)

    # Without the groups (today's view of a fresh cluster: the live head alone) the same run is refused.
    config = _config(tmp_path, "run")
    status, logs, _ = _run_job(client, ["marepo", "preflight", str(config)], "head-only")
    assert status == "FAILED" and "map: no node type can hold 1 CPU, 1 GPU, 1 marepo_map" in logs, logs[-3000:]

    t0 = time.time()
    status, logs, seconds = _run_job(client, ["marepo", "run", str(config), *see_groups], "run")
    assert status == "SUCCEEDED", logs[-4000:]
    assert f"ran: {', '.join(STAGES)}" in logs
    run_storage = Storage.from_uri(str(tmp_path / "runs")).child("run")
    assert_pipeline_outputs(run_storage, logs)
    print(f"pipeline job on the autoscaler: {seconds:.1f} s", file=sys.stderr)

    nodes = {n.node_id: n for n in _nodes(head)}
    assert all(ipaddress.ip_address(n.node_ip).is_loopback for n in nodes.values()), nodes
    launched = {n.node_id: n for n in nodes.values() if not n.is_head_node}
    assert all(n.start_s > t0 for n in launched.values())  # all launched for this run
    by_group = {g: {i for i, n in launched.items() if n.group == g} for g in SCALE}
    assert by_group["map-workers"] and len(by_group["train-workers"]) == 1, {i: n.group for i, n in launched.items()}
    map_finished = 0.0
    for stage in ("map", "generate"):
        records = [run_storage.read_json(k) for k in run_storage.list(f"_markers/{stage}/")]
        assert records and {r["where"]["ray_node_id"] for r in records} <= by_group["map-workers"], stage
        map_finished = max(map_finished, *(r["timings"]["finished"] for r in records))
    # The train node came for training: launched after map and generate were done, and ran both workers.
    (train_node,) = by_group["train-workers"]
    assert launched[train_node].start_s > map_finished
    workers = list_actors(address=head.dashboard_url, filters=[("class_name", "=", "RayTrainWorker")],
                          limit=1000, raise_on_missing_output=False)
    assert workers and {a.node_id for a in workers} == {train_node}

    # Idle, every launched node is removed again: the head alone is left.
    wait_for(lambda: [n.is_head_node for n in _nodes(head) if n.alive] == [True], 120,
             "the autoscaler to remove the idle nodes")
