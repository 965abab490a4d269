"""The cluster path, proven on a real multi-node Ray cluster on this machine.

A head (``ray start --head``, no CPUs or GPUs for tasks, as in infra/k8s/raycluster.yaml) and worker
nodes (``ray start --address=...``) started from the worker groups of that manifest: two of the map group
and one of the train group, each with its group's GPUs and custom resources (``rayStartParams``), CPUs
scaled down to this machine, on their own loopback addresses. The pipeline is submitted through Ray Jobs
with the RayJob manifest's own entrypoint, on the tiny world with the ``mapfree-paper`` preset's requests
(map: 1 GPU and ``marepo_map``, generate: 0.5 GPU and ``marepo_map``, train: ``marepo_train``, STRICT_PACK),
so map and generate can only run on map nodes and every Ray Train worker on the train node; torch sees no
CUDA device there (Ray sets ``CUDA_VISIBLE_DEVICES``), so the units run on the CPU. Storage is the SeaweedFS S3 server, whose
credentials the nodes have in their own environment (never in a job's runtime_env); tracking is the
MLflow server.

In the middle of ``generate`` the raylet of the node running a unit is SIGKILLed (the unit is held
there by a SIGSTOP fault point so that the kill lands mid-unit); Ray retries the unit on the other
node, a replacement map node joins (as an autoscaler would start one), training runs on the train node, and the dataset equals, row for row, an uninterrupted generation of the same heads.
"""

from __future__ import annotations

import json
import os
import shlex
import signal
import time
import uuid
from pathlib import Path

import pytest
import yaml
from mlflow.tracking import MlflowClient

from conftest import SESSION_DIR
from ray.util.state import list_actors
from orchestration import jobs
from orchestration.tracking import PIPELINE_RECORD_KEY
from pipelines.store.run_config import STAGES
from orchestration.services import RayHead, RayWorkerNode, venv_bin
from pipeline_helpers import TINY, assert_pipeline_outputs, tiny_world
from pipelines.config import REPO_ROOT, load_config
from pipelines.store.faults import FAULT_ENV
from pipelines.store.storage import Storage
from test_generate_pipeline import assert_same_rows, copy_map_outputs, dataset_rows

pytestmark = pytest.mark.slow

RAYJOB = REPO_ROOT / "infra" / "k8s" / "rayjob.yaml"
RAYCLUSTER = REPO_ROOT / "infra" / "k8s" / "raycluster.yaml"
HEAD_IP, MAP_IPS, TRAIN_IP = "127.0.0.2", ("127.0.0.3", "127.0.0.4"), "127.0.0.5"
LABEL = "marepo/group"
JOB_DEADLINE_S = 900
# The paper preset shrunk to the tiny world: sizes and CPU counts only. Its GPU requests stay (map and
# generate units need a GPU node), and so do its custom resources; training runs on the CPU (NCCL needs
# real GPUs), both workers on the train node.
CLUSTER_OVERRIDES = [
    *TINY, "map.num_cpus=1", "generate.num_cpus=1", "head.num_blocks=1",
    "regressor.d_model=64", "regressor.nhead=4", "regressor.nlayers=6", "regressor.optim.batch_size=8",
    "train.num_workers=2", "train.use_gpu=false", "train.cpus_per_worker=1", "train.shuffle_window=512",
    "train.val_every_epochs=1", "generate.rows_per_shard=4",
    # The tiny world in place of Map-free: its scenes (not the paper's 460 and its 7-Scenes/Wayspots
    # evaluation datasets), its frames as stored (what the demo encoder was pretrained on).
    "run.train_scenes=[]", "run.eval_datasets=[]", "train.val_scenes=[]", "preprocess.orientation=native",
    # The driver (on the head, no GPU) runs finetune and evaluate: on its CPU, said so (preflight refuses
    # `auto` there while the workers have GPUs).
    "finetune.device=cpu", "evaluate.device=cpu",
]
# The generate unit held (SIGSTOP after its first shard) until its node's raylet is killed.
HELD_UNIT = "generate/s00000.orig"


def _nested(dotted: list[str]) -> dict:
    out: dict = {}
    for item in dotted:
        key, _, value = item.partition("=")
        *parents, leaf = key.split(".")
        node = out
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = yaml.safe_load(value)
    return out


def _write_config(folder: Path, name: str, experiment: str, encoder: Path | None = None) -> Path:
    overrides = [*CLUSTER_OVERRIDES, f"run.name={name}", f"run.dataset={tiny_world()}",
                 f"encoder.path={encoder or load_config('demo').encoder.resolved_path()}",
                 f"mlflow.experiment={experiment}"]
    path = folder / f"{name}.yaml"
    path.write_text(yaml.safe_dump({"base": "mapfree-paper", **_nested(overrides)}))
    load_config(str(path))  # a typo here should fail now, not inside the job
    return path


def _entrypoint(config: Path, mlflow_uri: str) -> str:
    """The RayJob's entrypoint with the config path and the MLflow URI replaced (the in-cluster Service
    name does not resolve here) and its released encoder dropped (the config names the test's); the
    storage URI (``s3://marepo/runs``) is used as written."""
    argv = shlex.split(yaml.safe_load(RAYJOB.read_text())["spec"]["entrypoint"])
    assert argv[:3] == ["marepo", "run", "configs/mapfree-paper.yaml"], argv
    argv[2] = str(config)
    argv[argv.index("--mlflow-uri") + 1] = mlflow_uri
    encoder = next(i for i, a in enumerate(argv) if a.startswith("encoder.path=s3://")) - 1
    assert argv[encoder] == "--set", argv
    del argv[encoder:encoder + 2]
    return shlex.join(argv)


def _wait(client, submission_id: str) -> str:
    deadline = time.monotonic() + JOB_DEADLINE_S
    while (status := str(client.get_job_status(submission_id))) not in ("SUCCEEDED", "FAILED", "STOPPED"):
        assert time.monotonic() < deadline, f"{submission_id} still {status} after {JOB_DEADLINE_S} s"
        time.sleep(0.5)
    return status


def _wait_for(predicate, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while not (value := predicate()):
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.2)
    return value


def _process_state(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return ""


def _held_unit_node(run_storage) -> str | None:
    """The Ray node id of the held generate unit once its worker is stopped, else None."""
    key = f"_running/{HELD_UNIT}.json"
    if not run_storage.exists(key):
        return None
    record = run_storage.read_json(key)
    return record.get("ray_node_id") if _process_state(record["pid"]) == "T" else None


LOCAL_OBJECT_STORE_BYTES = 300_000_000  # four local nodes in this machine's memory


def worker_group_args(group_name: str) -> list[str]:
    """``ray start`` arguments of a node of the manifest's worker group: its GPUs (the container's
    ``nvidia.com/gpu`` limit), its ``rayStartParams`` resources and object store (at most
    LOCAL_OBJECT_STORE_BYTES) and the group's name as a node label. Its CPUs are not taken (this machine
    has two cores): the caller gives ``--num-cpus``."""
    spec = yaml.safe_load(RAYCLUSTER.read_text())["spec"]
    (group,) = [g for g in spec["workerGroupSpecs"] if g["groupName"] == group_name]
    (container,) = group["template"]["spec"]["containers"]
    params = dict(group["rayStartParams"])
    args = [f"--num-gpus={container['resources']['limits'].get('nvidia.com/gpu', '0')}",
            f"--labels={json.dumps({LABEL: group_name})}"]
    if "object-store-memory" in params:  # GBs in the manifest; scaled down to this machine's memory
        args.append(f"--object-store-memory={min(int(params.pop('object-store-memory')), LOCAL_OBJECT_STORE_BYTES)}")
    if "resources" in params:
        # KubeRay passes the value to `ray start --resources=` as written: a quoted JSON string.
        args.append(f"--resources={json.dumps(json.loads(json.loads(params.pop('resources'))))}")
    assert not params, f"{group_name}: rayStartParams this test does not apply: {params}"
    return args


@pytest.fixture
def cluster(s3_server):
    """Head, two map-group nodes and one train-group node (infra/k8s/raycluster.yaml); node death
    detected in ~2 s instead of Ray's ~30 s."""
    s3_server.client().create_bucket(Bucket="marepo")  # the RayJob's storage URI, s3://marepo/runs
    env = {"RAY_health_check_period_ms": "500", "RAY_health_check_timeout_ms": "1000",
           "RAY_health_check_failure_threshold": "3",
           # `marepo` on the PATH of the job's entrypoint, as in the image.
           "PATH": f"{Path(venv_bin('marepo')).parent}{os.pathsep}{os.environ['PATH']}"}
    head = RayHead(SESSION_DIR / f"rc-{uuid.uuid4().hex[:6]}", num_cpus=0, node_ip=HEAD_IP,
                   auth_token_path=os.environ["RAY_AUTH_TOKEN_PATH"],
                   extra_args=["--num-gpus=0"], extra_env=env).start()
    nodes = []

    def add_node(ip: str, group: str = "map-workers", num_cpus: int = 1) -> RayWorkerNode:
        node = RayWorkerNode(head, ip, num_cpus=num_cpus, extra_args=worker_group_args(group)).start()
        nodes.append(node)
        return node

    try:
        for ip in MAP_IPS:
            add_node(ip)
        # Both Ray Train workers of CLUSTER_OVERRIDES (1 CPU each) on the one train node.
        train_node = add_node(TRAIN_IP, "train-workers", num_cpus=2)
        yield head, nodes, add_node, train_node
    finally:
        for node in nodes:
            node.stop()
        head.stop()


def _train_worker_nodes(head) -> set[str]:
    actors = list_actors(address=head.dashboard_url, filters=[("class_name", "=", "RayTrainWorker")],
                         limit=1000, raise_on_missing_output=False)
    return {actor.node_id for actor in actors}


# Its head and nodes are at the fixed loopback addresses 127.0.0.2 and up, like the other loopback
# cluster test's: one xdist worker runs both, one after the other (scripts/test.sh runs -n 2).
@pytest.mark.xdist_group("loopback-cluster")
@pytest.mark.timeout(1500)
def test_pipeline_on_a_multi_node_cluster_survives_a_node_loss(cluster, mlflow_server, s3_server, tmp_path):
    head, nodes, add_node, train_node = cluster
    client = jobs.client(head.dashboard_url)
    tag = uuid.uuid4().hex[:8]
    experiment = f"cluster-{tag}"
    config = _write_config(tmp_path, f"cluster-{tag}", experiment)
    # The paper preset's missing encoder: the job's preflight names it before Ray or MLflow is used.
    absent = tmp_path / "ace_encoder_pretrained.pt"
    early = f"no-encoder-{tag}"
    client.submit_job(entrypoint=_entrypoint(_write_config(tmp_path, early, experiment, absent),
                                             mlflow_server.tracking_uri), submission_id=early)
    assert _wait(client, early) == "FAILED"
    early_logs = client.get_job_logs(early)
    assert f"encoder.path: {absent}: no such file" in early_logs and "Traceback" not in early_logs, early_logs[-3000:]
    assert Storage.from_uri("s3://marepo/runs").child(early).list("") == []  # no unit, nothing written

    submission = f"cluster-{tag}"
    client.submit_job(entrypoint=_entrypoint(config, mlflow_server.tracking_uri), submission_id=submission,
                      runtime_env={"env_vars": {FAULT_ENV: f"{HELD_UNIT}@1:after_shard_0:stop"}})
    run_storage = Storage.from_uri("s3://marepo/runs").child(f"cluster-{tag}")

    # Mid-generate: the held unit's worker is stopped after writing a shard; kill its node's raylet.
    held_node_id = _wait_for(lambda: _held_unit_node(run_storage), 600, f"{HELD_UNIT} to be held")
    (victim,) = [n for n in nodes if n.node_id == held_node_id]
    held_pid = run_storage.read_json(f"_running/{HELD_UNIT}.json")["pid"]
    # The held worker goes down with its node, and first: killed after its raylet, it finished the unit on
    # the dying node (attempt 1) in three runs in a row on 2026-12-18, likely because a stopped process does
    # not stay stopped when the death of its parent orphans its process group (the kernel sends SIGCONT).
    os.kill(held_pid, signal.SIGKILL)
    os.kill(victim.raylet_pid(), signal.SIGKILL)
    _wait_for(lambda: not victim.running(), 60, "the killed node's ray start to exit")
    replacement = add_node(victim.node_ip)  # what an autoscaler does: a new node in its place

    status = _wait(client, submission)
    logs = client.get_job_logs(submission)
    assert status == "SUCCEEDED", logs[-4000:]
    assert f"ran: {', '.join(STAGES)}" in logs
    assert_pipeline_outputs(run_storage, logs)

    # Every map and generate unit ran on a map node (the head offers no CPU or GPU to tasks, the train
    # node no marepo_map), and the held unit finished on another node than the one that died.
    map_ids = {n.node_id for n in nodes if n is not train_node}
    for stage in ("map", "generate"):
        where = {key: run_storage.read_json(key)["where"]["ray_node_id"]
                 for key in run_storage.list(f"_markers/{stage}/")}
        assert where and set(where.values()) <= map_ids, (stage, where)
    held = run_storage.read_json(f"_markers/{HELD_UNIT}.json")
    assert held["attempt"] >= 2 and held["where"]["ray_node_id"] != victim.node_id
    # Ray Train's two workers both ran on the train node (STRICT_PACK and marepo_train).
    live = {n.node_id for n in nodes if n.running() and n is not train_node}
    assert replacement.node_id in live and victim.node_id not in live and len(live) == 2
    assert _train_worker_nodes(head) == {train_node.node_id}

    # One MLflow pipeline run, finished; credentials never in the job's runtime_env.
    mlc = MlflowClient(mlflow_server.tracking_uri)
    exp = mlc.get_experiment_by_name(experiment)
    parents = [r for r in mlc.search_runs([exp.experiment_id]) if "mlflow.parentRunId" not in r.data.tags]
    assert len(parents) == 1 and parents[0].info.status == "FINISHED"
    assert parents[0].info.run_id == run_storage.read_json(PIPELINE_RECORD_KEY)["mlflow_run_id"]
    info = client.get_job_info(submission)
    shown = json.dumps(info.runtime_env or {}) + json.dumps([j.runtime_env for j in client.list_jobs()])
    assert s3_server.env()["AWS_SECRET_ACCESS_KEY"] not in shown

    # The same heads, generated without interruption on the same cluster: the same rows.
    reference_name = f"reference-{tag}"
    reference = Storage.from_uri("s3://marepo/runs").child(reference_name)
    copy_map_outputs(run_storage, reference)
    entrypoint = _entrypoint(_write_config(tmp_path, reference_name, experiment), mlflow_server.tracking_uri)
    client.submit_job(entrypoint=f"{entrypoint} --stages map,generate", submission_id=reference_name)
    assert _wait(client, reference_name) == "SUCCEEDED", client.get_job_logs(reference_name)[-4000:]
    assert_same_rows(dataset_rows(run_storage), dataset_rows(reference))
