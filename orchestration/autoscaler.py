"""What the joined cluster's autoscaler may launch, and what it says about requests that wait.

Ray 2.61 publishes the autoscaler's node groups nowhere a driver can read them: the GCS cluster config
that ``ray._private.state`` reads is written by nothing, and neither the v1 monitor's status in the GCS
key-value store nor the v2 autoscaler's state in the GCS lists a group that has no node. So
:func:`autoscaler_node_types` reads the config the autoscaler itself reads, from the first of:

* ``ray.autoscaling_config``: a file on the driver's node, either an autoscaler config (the cluster
  launcher's YAML or JSON, ``available_node_types``) or a KubeRay ``RayCluster`` manifest;
* the cluster launcher's head: ``~/ray_bootstrap_config.yaml``, which ``ray up`` uploads there and the
  head's monitor reads;
* a KubeRay pod (the driver of a RayJob runs on the head pod): the live ``RayCluster`` object through the
  Kubernetes API with the pod's service account (KubeRay gives the head the autoscaler's account).

A RayCluster becomes node types through Ray's own KubeRay translation, the one both the v1 and the v2
autoscaler use, so the groups, their resources and limits are what the autoscaler sees.

:func:`autoscaler_word` says what the autoscaler reports while a stage's requests wait: the v2
autoscaler's state in the GCS (pending launches, failed launches and the requests it found infeasible),
else the v1 monitor's status in the GCS key-value store (pending launches and nodes, failed nodes).
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path

import yaml

log = logging.getLogger(__name__)

LAUNCHER_BOOTSTRAP_CONFIG = Path("~/ray_bootstrap_config.yaml")
K8S_NAMESPACE_FILE = Path("/var/run/secrets/kubernetes.io/serviceaccount/namespace")
KUBERAY_CLUSTER_LABEL = "ray.io/cluster"
# The v1 monitor's status in the GCS key-value store (ray._private.ray_constants.DEBUG_AUTOSCALING_STATUS).
V1_STATUS_KEY = b"__autoscaling_status"
GCS_TIMEOUT_S = 10


class AutoscalingConfigError(ValueError):
    """The autoscaling config named by ``ray.autoscaling_config`` cannot be read as one."""


@dataclass(frozen=True)
class NodeType:
    """A node shape Ray can place work on: ``count`` nodes (-1: unbounded) with ``resources`` each."""

    name: str
    resources: dict[str, float]
    count: int = 1


def node_types_of(config: dict, source: str) -> list[NodeType]:
    """The worker groups of an autoscaler config (``available_node_types``), or of a KubeRay
    ``RayCluster`` object, that may have at least one node; ``source`` names where it came from."""
    if config.get("kind") == "RayCluster":
        from ray.autoscaler._private.kuberay.autoscaling_config import _derive_autoscaling_config_from_ray_cr
        config = _derive_autoscaling_config_from_ray_cr(
            {**config, "metadata": {"namespace": "default", **config.get("metadata", {})}})
    groups = config.get("available_node_types")
    if not isinstance(groups, dict):
        raise AutoscalingConfigError(f"{source}: no available_node_types (an autoscaler config or a "
                                     "KubeRay RayCluster is expected)")
    head = config.get("head_node_type")
    return [NodeType(f"autoscaler {name}", {k: float(v) for k, v in (group.get("resources") or {}).items()},
                     int(group.get("max_workers", -1)))
            for name, group in groups.items() if name != head and group.get("max_workers", 1) != 0]


def _read_config_file(path: Path) -> dict:
    try:
        loaded = yaml.safe_load(path.read_text())  # JSON is YAML too
    except OSError as exc:
        raise AutoscalingConfigError(f"ray.autoscaling_config: {path}: cannot read ({exc.strerror})") from None
    except yaml.YAMLError as exc:
        raise AutoscalingConfigError(f"ray.autoscaling_config: {path}: not YAML ({exc})") from None
    if not isinstance(loaded, dict):
        raise AutoscalingConfigError(f"ray.autoscaling_config: {path}: not a mapping")
    return loaded


def _kuberay_cluster() -> dict | None:
    """The RayCluster object of the pod this driver runs in, or None outside a KubeRay pod (or where
    the pod's account may not read it: then the live nodes are all preflight knows)."""
    if not (os.environ.get("KUBERNETES_SERVICE_HOST") and K8S_NAMESPACE_FILE.exists()):
        return None
    from ray.autoscaler._private.kuberay.node_provider import KubernetesHttpApiClient
    namespace = K8S_NAMESPACE_FILE.read_text().strip()
    client = KubernetesHttpApiClient(namespace)
    try:
        pod = client.get(f"pods/{os.environ.get('HOSTNAME', '')}")
        name = pod["metadata"]["labels"][KUBERAY_CLUSTER_LABEL]
        return client.get(f"rayclusters/{name}")
    except Exception as exc:  # noqa: BLE001 - no RBAC, not a KubeRay pod: say so, use the live nodes
        log.warning("cannot read this pod's RayCluster from the Kubernetes API (%s); preflight sees only the "
                    "live nodes (set ray.autoscaling_config to the RayCluster manifest)", exc)
        return None


def autoscaler_node_types(autoscaling_config: str = "") -> tuple[list[NodeType], str]:
    """``(node types, where they were read)`` of the autoscaler (module docstring); ``([], why not)``
    when none of the sources is there. Raises :class:`AutoscalingConfigError` for a named file that
    cannot be read."""
    if autoscaling_config:
        path = Path(autoscaling_config).expanduser()
        return node_types_of(_read_config_file(path), str(path)), str(path)
    bootstrap = LAUNCHER_BOOTSTRAP_CONFIG.expanduser()
    if bootstrap.exists():
        return node_types_of(_read_config_file(bootstrap), str(bootstrap)), str(bootstrap)
    cluster = _kuberay_cluster()
    if cluster is not None:
        where = f"RayCluster {cluster['metadata']['name']}"
        return node_types_of(cluster, where), where
    return [], "no autoscaler config found (ray.autoscaling_config unset, no launcher bootstrap config, not a KubeRay pod)"


def _bundle(resources) -> str:
    return "{" + ", ".join(f"{k}: {v:g}" for k, v in sorted(dict(resources).items())) + "}"


def _v2_word(gcs_address: str) -> str | None:
    """What the v2 autoscaler last reported to the GCS, or None where no v2 autoscaler reports."""
    from ray._raylet import GcsClient
    from ray.core.generated.autoscaler_pb2 import GetClusterStatusReply
    reply = GetClusterStatusReply()
    reply.ParseFromString(GcsClient(gcs_address).get_cluster_status(timeout_s=GCS_TIMEOUT_S))
    state = reply.autoscaling_state
    if not state.autoscaler_state_version:
        return None
    infeasible = [_bundle(r.resources_bundle) for r in state.infeasible_resource_requests]
    infeasible += [" + ".join(_bundle(r.resources_bundle) for r in g.requests)
                   for g in state.infeasible_gang_resource_requests]
    pending = [f"{p.count} {p.ray_node_type_name}" for p in state.pending_instance_requests]
    pending += [f"{p.ray_node_type_name} ({p.details or 'starting'})" for p in state.pending_instances]
    failed = [f"{f.ray_node_type_name}: {f.reason}" for f in state.failed_instance_requests]
    return (f"autoscaler v2: infeasible: {'; '.join(infeasible) or 'none'}; "
            f"launching: {', '.join(pending) or 'nothing'}; failed launches: {'; '.join(failed) or 'none'}")


def _v1_word(gcs_address: str) -> str | None:
    """What the v1 monitor last wrote to the GCS key-value store, or None where none writes it. The v1
    autoscaler reports an infeasible request only as an event in its log (``No available node types
    can fulfill resource request``), so its status here says what it launches, not what it cannot."""
    from ray._raylet import GcsClient
    raw = GcsClient(gcs_address).internal_kv_get(V1_STATUS_KEY, None, timeout=GCS_TIMEOUT_S)
    if not raw:
        return None
    status = json.loads(raw)
    report = status.get("autoscaler_report") or {}
    launching = [f"{n} {t}" for t, n in (report.get("pending_launches") or {}).items()]
    launching += [f"{t} ({s})" for _, t, s in report.get("pending_nodes") or []]
    failed = [f"{t} at {ip}" for ip, t in report.get("failed_nodes") or []]
    demand = [f"{n} x {_bundle(b)}" for b, n in (status.get("load_metrics_report") or {}).get("resource_demand") or []]
    return (f"autoscaler v1: launching: {', '.join(launching) or 'nothing'}; failed nodes: "
            f"{', '.join(failed) or 'none'}; demand it sees: {', '.join(demand) or 'none'}")


def autoscaler_word(gcs_address: str) -> str:
    """One line: what the cluster's autoscaler reports now (module docstring)."""
    for read in (_v2_word, _v1_word):
        try:
            word = read(gcs_address)
        except Exception as exc:  # noqa: BLE001 - an older GCS or none answering: try the next source
            log.debug("%s: %s", read.__name__, exc)
            continue
        if word:
            return word
    return "no autoscaler reports to this cluster's GCS"
