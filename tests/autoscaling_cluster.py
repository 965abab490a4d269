"""A cluster on Ray's own autoscaler on this machine, as a fresh KubeRay or ``ray up`` cluster starts: a
head with no CPUs, worker groups at 0 nodes, and the real autoscaler (the v1 monitor of ``ray start
--head --autoscaling-config``) launching nodes through Ray's fake multi-node provider, each a real raylet
on its own loopback address (:mod:`fake_loopback_provider`).

The worker groups are infra/k8s/raycluster.yaml's, read by Ray's own KubeRay translation (what KubeRay's
autoscaler sees: resources, labels and max replicas), with CPUs, the object store and group sizes scaled
to this machine. The head and every node it launched are stopped through the head's own process group
(never ``ray stop``).
"""

from __future__ import annotations

import json
import os
import uuid
from pathlib import Path

import yaml
from ray.autoscaler._private.kuberay.autoscaling_config import _derive_autoscaling_config_from_ray_cr

from conftest import SESSION_DIR
from orchestration.services import RayHead, free_ports
from pipelines.config import REPO_ROOT

RAYCLUSTER = REPO_ROOT / "infra" / "k8s" / "raycluster.yaml"
HEAD_IP = "127.0.0.2"
GROUP_LABEL = "ray.io/node-group"
OBJECT_STORE_BYTES = 200_000_000
# Every key a launcher config has; the fake provider's monitor reads them (empty where unused).
LAUNCHER_KEYS = {"docker": {}, "auth": {}, "file_mounts": {}, "cluster_synced_files": [], "rsync_exclude": [],
                 "rsync_filter": [], "initialization_commands": [], "setup_commands": [], "head_setup_commands": [],
                 "worker_setup_commands": [], "head_start_ray_commands": [], "worker_start_ray_commands": [],
                 "file_mounts_sync_continuously": False}


def manifest_groups(scale: dict[str, dict]) -> dict[str, dict]:
    """The manifest's worker groups as autoscaler node types, each scaled by ``scale[group]``
    (``{"CPU": n, "max_workers": m}``): custom resources, GPUs (declared, as Ray allows on a CPU
    machine) and labels as the manifest gives them, plus the group's name as ``ray.io/node-group``."""
    derived = _derive_autoscaling_config_from_ray_cr(yaml.safe_load(RAYCLUSTER.read_text()))
    groups = {}
    for name, group in derived["available_node_types"].items():
        if name == derived["head_node_type"]:
            continue
        resources = {k: v for k, v in group["resources"].items() if k != "memory"}
        resources.update(CPU=scale[name]["CPU"], object_store_memory=OBJECT_STORE_BYTES)
        groups[name] = {"resources": resources, "labels": {**group.get("labels", {}), GROUP_LABEL: name},
                        "node_config": {}, "min_workers": 0, "max_workers": scale[name]["max_workers"]}
    return groups


def autoscaling_config(groups: dict[str, dict], gcs_address: str, idle_timeout_s: float) -> dict:
    """A launcher config for the fake provider on loopback with these worker groups."""
    return {"cluster_name": "fake-autoscaling", "max_workers": sum(g["max_workers"] for g in groups.values()),
            "upscaling_speed": 1000, "idle_timeout_minutes": idle_timeout_s / 60, "head_node_type": "ray.head.default",
            "provider": {"type": "external", "module": "fake_loopback_provider.LoopbackFakeProvider",
                         "use_node_id_as_ip": True, "disable_launch_config_check": True,
                         "disable_node_updaters": True, "gcs_address": gcs_address},
            "available_node_types": {"ray.head.default": {"resources": {"CPU": 0}, "node_config": {}, "max_workers": 0},
                                     **groups},
            **LAUNCHER_KEYS}


def start_autoscaling_head(groups: dict[str, dict], idle_timeout_s: float = 6.0,
                           extra_env: dict[str, str] | None = None) -> tuple[RayHead, Path]:
    """A started head (0 CPUs, dashboard for Ray Jobs) whose autoscaler launches ``groups``; returns it
    and its autoscaling config file (what ``ray.autoscaling_config`` names for the driver)."""
    (port,) = free_ports(1)
    temp_dir = SESSION_DIR / f"as-{uuid.uuid4().hex[:6]}"
    temp_dir.mkdir(parents=True)
    config = temp_dir / "autoscaling.json"
    config.write_text(json.dumps(autoscaling_config(groups, f"{HEAD_IP}:{port}", idle_timeout_s)))
    tests = str(Path(__file__).parent)
    env = {"RAY_FAKE_CLUSTER": "1", "AUTOSCALER_UPDATE_INTERVAL_S": "1",
           "PYTHONPATH": os.pathsep.join(p for p in (tests, os.environ.get("PYTHONPATH", "")) if p),
           **(extra_env or {})}
    head = RayHead(temp_dir, num_cpus=0, node_ip=HEAD_IP, auth_token_path=os.environ["RAY_AUTH_TOKEN_PATH"],
                   gcs_port=port, extra_args=["--num-gpus=0", f"--autoscaling-config={config}"],
                   extra_env=env)
    return head.start(), config
