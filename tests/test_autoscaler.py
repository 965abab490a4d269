"""What preflight and the executor learn from the cluster's autoscaler: the node groups at 0 nodes (from the
config the autoscaler reads), the device of the stages that run in the driver, and a stage whose units
never start, which fails after ``ray.schedule_timeout_s`` instead of waiting forever (map units, and the
train stage's Ray Train worker group).

The same on Ray's own autoscaler, launching real nodes: tests/test_autoscaling_cluster.py."""

from __future__ import annotations

import json
import threading

import pytest
import yaml

from orchestration.autoscaler import AutoscalingConfigError, autoscaler_node_types
from orchestration import tracking
from orchestration.executor import StageUnschedulable, run_map
from orchestration.preflight import NodeType, driver_device_problems, placement_problems, stage_requests
from orchestration.run_status import pipeline_status
from orchestration.runtime import tracking_uri_for
from orchestration.schedule_wait import waiting_key
from orchestration.train_runner import mlflow_record_key, run_train
from pipeline_helpers import TINY, wait_for, tiny_world
from pipelines.config import REPO_ROOT, load_config
from pipelines.store import driver_lease
from pipelines.store.storage import Storage
from tests.train_helpers import write_dataset

RAYCLUSTER = REPO_ROOT / "infra" / "k8s" / "raycluster.yaml"
HEAD = NodeType("live head", {"CPU": 0.0, "memory": 1e10})


def test_the_raycluster_groups_at_zero_replicas_are_node_types():
    """The shipped RayCluster (both worker groups at replicas 0), read as KubeRay's autoscaler reads it,
    holds every request of the paper preset; the live head alone holds none."""
    groups, source = autoscaler_node_types(str(RAYCLUSTER))
    assert source == str(RAYCLUSTER)
    shapes = {g.name: (g.resources, g.count) for g in groups}
    assert shapes["autoscaler map-workers"][0]["marepo_map"] == 1000 and shapes["autoscaler map-workers"][1] == 16
    assert shapes["autoscaler train-workers"][0]["GPU"] == 8 and shapes["autoscaler train-workers"][1] == 1
    assert "autoscaler headgroup" not in shapes  # the head is live already, with no CPUs
    requests = stage_requests(load_config("mapfree-paper"), 460, 17, ("map", "generate", "train"))
    assert placement_problems(requests, [HEAD, *groups]) == []
    refused = placement_problems(requests, [HEAD])
    assert [p.split(":")[0] for p in refused] == ["map", "generate", "train"]
    assert "node types: live head: 0 CPU" in refused[0]


def test_the_launcher_bootstrap_config_on_the_head_is_found(tmp_path, monkeypatch):
    """``ray up`` leaves the autoscaler's config at ~/ray_bootstrap_config.yaml on the head."""
    monkeypatch.setenv("HOME", str(tmp_path))
    assert autoscaler_node_types()[0] == []
    (tmp_path / "ray_bootstrap_config.yaml").write_text(yaml.safe_dump({
        "head_node_type": "head", "available_node_types": {
            "head": {"resources": {"CPU": 0}, "max_workers": 0},
            "gpu": {"resources": {"CPU": 8, "GPU": 1}, "min_workers": 0, "max_workers": 4},
            "off": {"resources": {"CPU": 8}, "max_workers": 0}}}))
    groups, source = autoscaler_node_types()
    assert source.endswith("ray_bootstrap_config.yaml")
    assert groups == [NodeType("autoscaler gpu", {"CPU": 8.0, "GPU": 1.0}, 4)]


def test_a_named_autoscaling_config_that_cannot_be_read_is_named(tmp_path):
    with pytest.raises(AutoscalingConfigError, match=r"ray.autoscaling_config: .*absent.yaml: cannot read"):
        autoscaler_node_types(str(tmp_path / "absent.yaml"))
    (tmp_path / "other.json").write_text(json.dumps({"kind": "Deployment"}))
    with pytest.raises(AutoscalingConfigError, match="other.json: no available_node_types"):
        autoscaler_node_types(str(tmp_path / "other.json"))


def test_device_auto_in_the_driver_is_refused_where_only_workers_have_gpus():
    cfg = load_config("mapfree-paper")  # finetune and evaluate: device auto
    groups, _ = autoscaler_node_types(str(RAYCLUSTER))
    problems = driver_device_problems(cfg, [HEAD, *groups], driver_gpus=0)
    assert [p.split(":")[0] for p in problems] == ["finetune.device", "evaluate.device"]
    assert "--set finetune.device=cpu" in problems[0] and "autoscaler train-workers: 8 GPU" in problems[0]
    assert driver_device_problems(cfg, [HEAD, *groups], driver_gpus=1) == []  # a driver on a GPU node
    assert driver_device_problems(cfg, [HEAD], driver_gpus=0) == []  # no GPU anywhere: the CPU is the plan
    assert driver_device_problems(cfg, [HEAD, *groups], 0, stages=("map",)) == []  # neither stage runs
    cfg.finetune.device = cfg.evaluate.device = "cpu"  # accepted
    assert driver_device_problems(cfg, [HEAD, *groups], driver_gpus=0) == []


def _tiny_overrides(tmp_path) -> list[str]:
    return [*TINY, f"run.dataset={tiny_world()}", f"run.storage={tmp_path / 'runs'}",
            f"run.dataset_cache={tmp_path / 'cache'}"]


def _in_thread(call) -> tuple[threading.Thread, dict]:
    """``call()`` started in a daemon thread (a stage that never ends must not hold pytest); the dict gets
    its exception as ``"error"``."""
    outcome = {}

    def run() -> None:
        try:
            call()
        except Exception as exc:  # noqa: BLE001 - the test asserts which
            outcome["error"] = exc

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread, outcome


def _map_that_never_starts(tmp_path) -> tuple[Exception | None, str, Storage]:
    """``run_map`` whose units ask for a resource no node has, under a driver lease, with a 4 s
    ``ray.schedule_timeout_s`` (a unit has started once its worker runs it, and a cold worker on this
    loaded machine needs seconds): ``(its error, what status said meanwhile, the run folder)``."""
    cfg = load_config("demo", [*_tiny_overrides(tmp_path), "map.resources={marepo_nowhere: 1}",
                               "ray.schedule_timeout_s=4"])
    run_storage = Storage.from_uri(cfg.run.storage).child(cfg.run.name)
    with driver_lease.acquire(run_storage):
        worker, outcome = _in_thread(lambda: run_map(cfg))
        detail = wait_for(lambda: next(st["detail"] for st in pipeline_status(cfg, run_storage)["stages"]
                                       if st["stage"] == "map"), 60, "status to show the wait")
        worker.join(120)
    return outcome.get("error"), detail, run_storage


@pytest.mark.slow  # ~14 s with its Ray cluster: out of the fast tier
def test_a_stage_whose_units_never_start_fails_after_the_timeout(tmp_path, ray_cluster):
    """On a real local Ray, map units that ask for a resource no node has wait; ``marepo status`` shows the
    wait while it lasts, then the stage fails naming the request, the node types and the autoscaler's word."""
    error, detail, run_storage = _map_that_never_starts(tmp_path)
    assert "waiting" in detail and "1 CPU, 1 marepo_nowhere" in detail and "ray.schedule_timeout_s" in detail
    assert isinstance(error, StageUnschedulable), error
    text = str(error)
    assert text.startswith("stage map: 3 unit(s) of 1 CPU, 1 marepo_nowhere waited ")
    assert "none started (ray.schedule_timeout_s = 4)" in text and "node types: live " in text
    assert "autoscaler v1: launching: nothing" in text  # the local Ray's own (read-only) monitor
    assert not run_storage.exists(waiting_key("map")) and not run_storage.list("_markers/")


@pytest.mark.slow
def test_after_a_stage_that_never_started_the_fixed_config_continues_the_run(tmp_path, ray_cluster):
    error, _, run_storage = _map_that_never_starts(tmp_path)
    assert isinstance(error, StageUnschedulable), error
    assert run_map(load_config("demo", _tiny_overrides(tmp_path))).endswith("heads")
    assert len(run_storage.list("_markers/map/")) == 3 and not run_storage.list("_failures/")


def _train_that_never_starts(tmp_path) -> tuple[Exception | None, Storage]:
    """``run_train`` on two generated scenes whose workers ask for a resource no node has, with a 3 s
    ``ray.schedule_timeout_s``, in a thread given 180 s (Ray Train's start-up takes seconds here): ``(its
    error, the run folder)``."""
    cfg = load_config("demo", [*_tiny_overrides(tmp_path), "train.resources={marepo_nowhere: 1}",
                               "ray.schedule_timeout_s=3"])
    run_storage = Storage.from_uri(cfg.run.storage).child(cfg.run.name)
    write_dataset(run_storage, ["s00000", "s00001"], 8, 1)
    worker, outcome = _in_thread(lambda: run_train(cfg))
    worker.join(180)
    assert not worker.is_alive(), "the train stage still waits for its workers after 180 s"
    return outcome.get("error"), run_storage


@pytest.mark.slow  # ~10 s or more: out of the fast tier
def test_a_train_stage_whose_workers_never_start_fails_after_the_timeout(tmp_path, ray_cluster):
    """On a real local Ray, a Ray Train worker group that asks for a resource no node has fails the stage
    after ``ray.schedule_timeout_s`` (Ray Train alone retries its start forever), naming the request, the
    node types and the autoscaler's word; the stage's MLflow run is kept, marked failed, for the rerun."""
    error, run_storage = _train_that_never_starts(tmp_path)
    assert isinstance(error, StageUnschedulable), error
    text = str(error)
    assert text.startswith("stage train: 2 worker(s) of 1 CPU, 1 marepo_nowhere waited 3 s and none started "
                           "(ray.schedule_timeout_s = 3); node types: live "), text
    assert "autoscaler v1: launching: nothing" in text and "Checkpoints are kept" in text
    cfg = load_config("demo", _tiny_overrides(tmp_path))
    run_id = run_storage.read_json(mlflow_record_key(cfg.train))["mlflow_run_id"]
    assert tracking.client(tracking_uri_for(cfg, run_storage)).get_run(run_id).info.status == "FAILED"


@pytest.mark.slow
def test_after_a_train_stage_that_never_started_the_fixed_config_continues_its_run(tmp_path, ray_cluster):
    """The rerun with the request fixed trains to the end in the MLflow run the failed stage recorded."""
    _, run_storage = _train_that_never_starts(tmp_path)
    cfg = load_config("demo", _tiny_overrides(tmp_path))
    run_id = run_storage.read_json(mlflow_record_key(cfg.train))["mlflow_run_id"]
    run_train(cfg)
    assert run_storage.read_json("train/_SUCCESS")["mlflow_run_id"] == run_id  # the same MLflow run, finished
