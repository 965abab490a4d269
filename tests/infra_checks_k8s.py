"""What the Kubernetes API server and KubeRay would reject in the rendered manifests, or what would
deploy but not run: schemas (Kubernetes' OpenAPI types, KubeRay's CRD types), selectors, references,
resources against the instance types, volumes, pod security, network policies, disruption, object store."""

from __future__ import annotations

import functools
import json
from pathlib import Path

import jsonschema

from infra_model import Pod, pods, quantity

SCHEMAS = Path(__file__).parent / "schemas"
API_VERSIONS = {
    "Namespace": "v1", "ServiceAccount": "v1", "Service": "v1", "PersistentVolume": "v1",
    "PersistentVolumeClaim": "v1", "Deployment": "apps/v1", "Job": "batch/v1",
    "NetworkPolicy": "networking.k8s.io/v1", "PodDisruptionBudget": "policy/v1",
    "StorageClass": "storage.k8s.io/v1", "RayCluster": "ray.io/v1", "RayJob": "ray.io/v1",
}
CLUSTER_SCOPED = {"Namespace", "PersistentVolume", "StorageClass"}
# Ray's plasma store falls back to /tmp unless /dev/shm holds it; Ray itself keeps 5 % of shm spare.
SHM_USABLE = 0.95
ON_DEMAND = {"karpenter.sh/capacity-type": "on-demand", "eks.amazonaws.com/capacityType": "ON_DEMAND"}
DO_NOT_DISRUPT = "karpenter.sh/do-not-disrupt"
# StorageClasses a fresh EKS cluster has (gp2: EBS, through the EBS CSI driver add-on); any other must be
# created by the manifests themselves.
CLUSTER_STORAGE_CLASSES = {"gp2"}


@functools.lru_cache(maxsize=1)
def _validators() -> dict[str, jsonschema.Draft202012Validator]:
    core, kuberay = (json.loads((SCHEMAS / f).read_text()) for f in ("k8s-core.json", "kuberay-v1.json"))
    defs = core["$defs"] | kuberay["$defs"]
    kinds = core["kinds"] | kuberay["kinds"]
    return {kind: jsonschema.Draft202012Validator({"$defs": defs, "$ref": f"#/$defs/{model}"})
            for kind, model in kinds.items()}


def _name(doc: dict) -> str:
    return f"{doc.get('kind')}/{(doc.get('metadata') or {}).get('name')}"


def check_schemas(docs: list[dict]) -> list[str]:
    out = []
    for doc in docs:
        kind = doc.get("kind")
        if kind not in _validators():
            out.append(f"{_name(doc)}: kind {kind!r} is not one this project deploys ({sorted(_validators())})")
            continue
        if doc.get("apiVersion") != API_VERSIONS[kind]:
            out.append(f"{_name(doc)}: apiVersion {doc.get('apiVersion')!r}, expected {API_VERSIONS[kind]!r}")
        for error in sorted(_validators()[kind].iter_errors(doc), key=lambda e: list(e.absolute_path)):
            path = ".".join(str(p) for p in error.absolute_path) or "(top)"
            out.append(f"{_name(doc)}: {path}: {error.message}")
    return out


def _selects(selector: dict, labels: dict) -> bool:
    return bool(selector) and all(labels.get(k) == v for k, v in selector.items())


def check_references(docs: list[dict]) -> list[str]:
    """Namespaces, selectors, service accounts, claims and volumes refer to something that exists."""
    out = []
    names = {(d["kind"], d["metadata"]["name"]) for d in docs}
    namespaces = {n for k, n in names if k == "Namespace"}
    for doc in docs:
        if doc["kind"] not in CLUSTER_SCOPED and doc["metadata"].get("namespace") not in namespaces:
            out.append(f"{_name(doc)}: namespace {doc['metadata'].get('namespace')!r} is not defined")
        if doc["kind"] == "Deployment":
            selector = doc["spec"]["selector"].get("matchLabels", {})
            labels = (doc["spec"]["template"].get("metadata") or {}).get("labels", {})
            if not _selects(selector, labels):
                out.append(f"{_name(doc)}: spec.selector {selector} does not match the template's labels {labels}")
    all_pods = pods(docs)
    for doc in docs:
        if doc["kind"] == "Service" and not any(_selects(doc["spec"].get("selector", {}), p.labels) for p in all_pods):
            out.append(f"{_name(doc)}: selector {doc['spec'].get('selector')} matches no pod")
        if doc["kind"] == "RayJob":
            cluster = doc["spec"].get("clusterSelector", {}).get("ray.io/cluster")
            if ("RayCluster", cluster) not in names:
                out.append(f"{_name(doc)}: clusterSelector names RayCluster {cluster!r}, which is not defined")
            if "clusterSelector" in doc["spec"] and "backoffLimit" in doc["spec"]:
                out.append(f"{_name(doc)}: backoffLimit with clusterSelector (KubeRay >= 1.6 rejects it)")
    for pod in all_pods:
        account = pod.spec.get("serviceAccountName")
        if ("ServiceAccount", account) not in names:
            out.append(f"{pod.where}: serviceAccountName {account!r} is not defined")
        volumes = {v["name"]: v for v in pod.spec.get("volumes", [])}
        for container in pod.spec.get("containers", []):
            for mount in container.get("volumeMounts", []):
                if mount["name"] not in volumes:
                    out.append(f"{pod.where}: volumeMount {mount['name']!r} has no volume")
        for volume in volumes.values():
            claim = (volume.get("persistentVolumeClaim") or {}).get("claimName")
            if claim and ("PersistentVolumeClaim", claim) not in names:
                out.append(f"{pod.where}: volume {volume['name']!r} claims {claim!r}, which is not defined")
    return out


def check_service_accounts(docs: list[dict]) -> list[str]:
    """One service account per role: the Ray pods, the submitter and MLflow each have their own."""
    roles: dict[str, set] = {}
    for pod in pods(docs):
        role = "ray" if pod.role.startswith("ray-") else pod.where.split(".")[0]
        roles.setdefault(role, set()).add(pod.spec.get("serviceAccountName"))
    out = [f"{role}: pods use several service accounts {sorted(map(str, a))}" for role, a in roles.items() if len(a) > 1]
    owners: dict[str, list[str]] = {}
    for role, accounts in roles.items():
        for account in accounts:
            owners.setdefault(account, []).append(role)
    out += [f"service account {a!r} is shared by {sorted(r)}: one per role" for a, r in owners.items() if len(r) > 1]
    return out


def _container_security_problems(where: str, pod_ctx: dict, ctx: dict) -> list[str]:
    out = []
    if not (ctx.get("runAsNonRoot") or pod_ctx.get("runAsNonRoot")):
        out.append(f"{where}: runAsNonRoot is not true")
    if ctx.get("allowPrivilegeEscalation") is not False:
        out.append(f"{where}: allowPrivilegeEscalation is not false")
    if "ALL" not in ((ctx.get("capabilities") or {}).get("drop") or []) or (ctx.get("capabilities") or {}).get("add"):
        out.append(f"{where}: capabilities must drop ALL and add none")
    seccomp = ((ctx.get("seccompProfile") or pod_ctx.get("seccompProfile")) or {}).get("type")
    if seccomp not in ("RuntimeDefault", "Localhost"):
        out.append(f"{where}: seccompProfile is {seccomp!r}, not RuntimeDefault")
    if ctx.get("privileged"):
        out.append(f"{where}: privileged")
    return out


def check_pod_security(docs: list[dict]) -> list[str]:
    """Pod Security Standards `restricted`, on every container (KubeRay's autoscaler sidecar included)."""
    out = []
    for pod in pods(docs):
        pod_ctx = pod.spec.get("securityContext") or {}
        for container in pod.spec.get("initContainers", []) + pod.spec.get("containers", []):
            out += _container_security_problems(f"{pod.where}: container {container.get('name')}", pod_ctx,
                                                container.get("securityContext") or {})
        if pod.spec.get("hostNetwork") or pod.spec.get("hostPID") or pod.spec.get("hostIPC"):
            out.append(f"{pod.where}: shares a host namespace")
    for doc in docs:
        if doc["kind"] == "RayCluster" and doc["spec"].get("enableInTreeAutoscaling"):
            ctx = (doc["spec"].get("autoscalerOptions") or {}).get("securityContext") or {}
            out += _container_security_problems(f"{_name(doc)}: autoscaler sidecar", {}, ctx)
    return out


def _limits(container: dict) -> dict:
    return (container.get("resources") or {}).get("limits") or {}


def check_instance_fit(docs: list[dict], instance_types: dict) -> list[str]:
    """A pod pinned to an instance type asks for no more CPUs, memory and GPUs than one node has."""
    out = []
    for pod in pods(docs):
        instance = (pod.spec.get("nodeSelector") or {}).get("node.kubernetes.io/instance-type")
        if instance is None:
            continue
        if instance not in instance_types:
            out.append(f"{pod.where}: instance type {instance!r} is not in infra/gpu-support.yaml")
            continue
        node = instance_types[instance]
        for resources_key in ("requests", "limits"):
            total = {"cpu": 0.0, "memory": 0.0, "nvidia.com/gpu": 0.0}
            for container in pod.spec.get("containers", []):
                for key, value in ((container.get("resources") or {}).get(resources_key) or {}).items():
                    if key in total:
                        total[key] += quantity(value)
            for key, offered in (("cpu", node["vcpus"]), ("memory", node["memory_gib"] * 2**30),
                                 ("nvidia.com/gpu", node["gpus"])):
                if total[key] > offered:
                    out.append(f"{pod.where}: {resources_key} {key} {total[key]:g} > {offered:g} on one {instance}")
        for container in pod.spec.get("containers", []):
            requests = (container.get("resources") or {}).get("requests") or {}
            for key, value in requests.items():
                if key in _limits(container) and quantity(value) > quantity(_limits(container)[key]):
                    out.append(f"{pod.where}: container {container['name']}: request {key} {value} > limit")
    return out


def check_volumes(docs: list[dict]) -> list[str]:
    """Claims that can be provisioned: a volume or a storage class to come from, an access mode the
    storage offers (no CSI driver on AWS provisions ReadOnlyMany), ReadWriteMany where pods on several
    nodes mount it, one writer, the Ray pods read-only."""
    out = []
    claims = {d["metadata"]["name"]: d for d in docs if d["kind"] == "PersistentVolumeClaim"}
    volumes = {d["metadata"]["name"]: d for d in docs if d["kind"] == "PersistentVolume"}
    classes = {d["metadata"]["name"] for d in docs if d["kind"] == "StorageClass"}
    for name, claim in claims.items():
        spec, where = claim["spec"], f"PersistentVolumeClaim/{name}"
        modes = set(spec.get("accessModes", []))
        if "ReadOnlyMany" in modes:
            out.append(f"{where}: ReadOnlyMany cannot be provisioned (EBS offers ReadWriteOnce, EFS/FSx reject it)")
        if not spec.get("volumeName") and not spec.get("storageClassName"):
            out.append(f"{where}: neither volumeName nor storageClassName: nothing can provision it")
        elif not spec.get("volumeName") and spec["storageClassName"] not in classes | CLUSTER_STORAGE_CLASSES:
            out.append(f"{where}: storageClassName {spec['storageClassName']!r} is neither created here nor one "
                       f"EKS creates ({sorted(CLUSTER_STORAGE_CLASSES)}): the claim would stay Pending")
        if spec.get("volumeName"):
            volume = volumes.get(spec["volumeName"])
            if volume is None:
                out.append(f"{where}: volumeName {spec['volumeName']!r} is not defined")
            elif not modes <= set(volume["spec"].get("accessModes", [])) or \
                    volume["spec"].get("storageClassName") != spec.get("storageClassName"):
                out.append(f"{where}: does not bind PersistentVolume/{spec['volumeName']} (access modes or class differ)")
            elif volume["spec"].get("storageClassName") not in classes:
                out.append(f"PersistentVolume/{spec['volumeName']}: storage class "
                           f"{volume['spec'].get('storageClassName')!r} is not defined")
    for name, claim in claims.items():
        users = [(pod, v) for pod in pods(docs) for v in pod.spec.get("volumes", [])
                 if (v.get("persistentVolumeClaim") or {}).get("claimName") == name]
        writers = [pod.where for pod, v in users if not _read_only(pod, v)]
        multi_node = len(users) > 1 or any(p.role == "ray-worker" for p, _ in users)
        if multi_node and "ReadWriteMany" not in claim["spec"].get("accessModes", []):
            out.append(f"PersistentVolumeClaim/{name}: mounted by pods on several nodes but not ReadWriteMany")
        if len(writers) > 1:
            out.append(f"PersistentVolumeClaim/{name}: several writers {writers}")
        out += [f"{pod.where}: mounts {name!r} read-write; Ray pods read it only"
                for pod, v in users if pod.role.startswith("ray-") and not _read_only(pod, v)]
    return out


def _read_only(pod: Pod, volume: dict) -> bool:
    mounts = [m for c in pod.spec.get("containers", []) for m in c.get("volumeMounts", []) if m["name"] == volume["name"]]
    return bool((volume.get("persistentVolumeClaim") or {}).get("readOnly")) and all(m.get("readOnly") for m in mounts)
