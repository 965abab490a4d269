"""The checks of infra/ (tests/infra_checks.py) pass on the files as they are and catch each defect a
copy of them is seeded with: the defects Kubernetes or KubeRay would reject, and each deployment
problem fixed in the manifests (an unprovisionable volume, a torch build without the GPU's kernels,
MLflow refusing its own names, the object store on /tmp, spot or disruptible long-lived pods, pods
without a security context, open services, unpinned images and packages). A real `mlflow server`
answers every Host header the manifests reach it by."""

from __future__ import annotations

import http.client

import pytest
import torch

from infra_checks import problems
from infra_checks_files import mlflow_allowed_hosts, mlflow_commands, mlflow_hosts_used
from infra_model import Manifests, load
from orchestration.services import MlflowServer
from pipelines.config import load_config


def test_every_check_passes_on_the_manifests():
    assert problems(load()) == []


def _doc(m: Manifests, kind: str, name: str, overlay: str | None = None) -> dict:
    return m.doc(kind, name, m.overlays[overlay] if overlay else None)


def _cluster(m: Manifests, overlay: str | None = None) -> dict:
    return _doc(m, "RayCluster", "marepo-ray", overlay)["spec"]


def _group(m: Manifests, name: str, overlay: str | None = None) -> dict:
    return next(g for g in _cluster(m, overlay)["workerGroupSpecs"] if g["groupName"] == name)


def _ray_container(group: dict) -> dict:
    return group["template"]["spec"]["containers"][0]


def _job(m: Manifests) -> dict:
    return _doc(m, "RayJob", "marepo-mapfree-paper")["spec"]


def _mlflow_pod(m: Manifests) -> dict:
    return _doc(m, "Deployment", "marepo-mlflow")["spec"]["template"]["spec"]


def _set(mapping: dict, key, value):
    mapping[key] = value


def _remove_doc(m: Manifests, kind: str, name: str):
    m.k8s[:] = [d for d in m.k8s if not (d["kind"] == kind and d["metadata"]["name"] == name)]


def _replace_text(m: Manifests, file: str, old: str, new: str):
    assert old in m.text[file], (file, old)
    m.text[file] = m.text[file].replace(old, new)


def _old_dataset_claim(m: Manifests):
    """The claim infra/k8s used to have: ReadOnlyMany, no class, no volume, mounted by every Ray pod."""
    m.k8s.append({"apiVersion": "v1", "kind": "PersistentVolumeClaim",
                  "metadata": {"name": "marepo-dataset", "namespace": "marepo"},
                  "spec": {"accessModes": ["ReadOnlyMany"], "resources": {"requests": {"storage": "250Gi"}}}})
    for group in [_cluster(m)["headGroupSpec"], *_cluster(m)["workerGroupSpecs"]]:
        spec = group["template"]["spec"]
        spec["volumes"].append({"name": "dataset", "persistentVolumeClaim": {"claimName": "marepo-dataset", "readOnly": True}})
        spec["containers"][0]["volumeMounts"].append({"name": "dataset", "mountPath": "/data", "readOnly": True})


def _dataset_mount(m: Manifests, group: int) -> dict:
    spec = _cluster(m, "dataset-volume")["workerGroupSpecs"][group]["template"]["spec"]
    return next(v for v in spec["containers"][0]["volumeMounts"] if v["name"] == "dataset")


def _volume(group: dict, name: str) -> dict:
    return next(v for v in group["template"]["spec"]["volumes"] if v["name"] == name)


def _unmount(group: dict, name: str):
    container = _ray_container(group)
    container["volumeMounts"] = [v for v in container["volumeMounts"] if v["name"] != name]


def _allowed_hosts(m: Manifests, drop: str):
    args = _mlflow_pod(m)["containers"][0]["args"]
    i = next(i for i, a in enumerate(args) if a.startswith("--allowed-hosts="))
    args[i] = args[i].replace(f"{drop},", "")


# (id, mutation, a phrase the problem it must raise contains)
MUTATIONS = [
    # The seeded defects Kubernetes or KubeRay would reject.
    ("int in rayStartParams", lambda m: _set(_group(m, "map-workers")["rayStartParams"], "num-gpus", 1),
     "is not of type 'string'"),
    ("unknown field in a pod spec", lambda m: _set(_group(m, "train-workers")["template"]["spec"], "nodeSelectr", {}),
     "Additional properties are not allowed ('nodeSelectr'"),
    ("unknown field in a group", lambda m: _set(_group(m, "map-workers"), "maxReplica", 4), "'maxReplica' was unexpected"),
    ('replicas: "0"', lambda m: _set(_group(m, "map-workers"), "replicas", "0"), "'0' is not of type 'integer'"),
    ("bad upscalingMode", lambda m: _set(_cluster(m)["autoscalerOptions"], "upscalingMode", "Fast"),
     "'Fast' is not one of"),
    ("bad submissionMode", lambda m: _set(_job(m), "submissionMode", "K8sJob"), "'K8sJob' is not one of"),
    ('shutdownAfterJobFinishes: "false"', lambda m: _set(_job(m), "shutdownAfterJobFinishes", "false"),
     "'false' is not of type 'boolean'"),
    ("Deployment selector not matching its labels",
     lambda m: _set(_doc(m, "Deployment", "marepo-mlflow")["spec"]["selector"], "matchLabels", {"app": "mlflow"}),
     "does not match the template's labels"),
    ("120 CPUs on a 96-vCPU instance",
     lambda m: _set(_ray_container(_group(m, "train-workers")), "resources",
                    {"requests": {"cpu": "120"}, "limits": {"cpu": "120", "nvidia.com/gpu": "8"}}),
     "cpu 120 > 96 on one p4d.24xlarge"),
    ("more memory than the instance", lambda m: _set(_ray_container(_group(m, "map-workers"))["resources"]["limits"],
                                                     "memory", "40Gi"), "memory"),
    ("9 GPUs on an 8-GPU instance",
     lambda m: _set(_ray_container(_group(m, "train-workers"))["resources"]["limits"], "nvidia.com/gpu", "9"),
     "nvidia.com/gpu 9 > 8"),
    ("request above limit", lambda m: _set(_ray_container(_group(m, "map-workers"))["resources"]["requests"], "cpu", "8"),
     "request cpu 8 > limit"),
    ("replicas above maxReplicas", lambda m: _set(_group(m, "train-workers"), "replicas", 2), "outside"),
    ("duplicate groupName", lambda m: _set(_group(m, "train-workers"), "groupName", "map-workers"), "used twice"),
    ("Service port as a string",
     lambda m: _set(_doc(m, "Service", "marepo-mlflow")["spec"]["ports"][0], "port", "5000"), "is not of type 'integer'"),
    ("Service selecting no pod", lambda m: _set(_doc(m, "Service", "marepo-mlflow")["spec"], "selector", {"app": "x"}),
     "matches no pod"),
    ("int env value", lambda m: _set(_ray_container(_group(m, "map-workers"))["env"][2], "value", 0),
     "is not of type 'string'"),
    ("int label value", lambda m: _set(_doc(m, "RayCluster", "marepo-ray")["metadata"]["labels"], "tier", 1),
     "is not of type 'string'"),
    ("wrong apiVersion", lambda m: _set(_doc(m, "Deployment", "marepo-mlflow"), "apiVersion", "apps/v1beta1"),
     "apiVersion 'apps/v1beta1'"),
    ("RayJob on a cluster that is not defined", lambda m: _set(_job(m)["clusterSelector"], "ray.io/cluster", "ray"),
     "is not defined"),
    ("backoffLimit on a shared cluster", lambda m: _set(_job(m), "backoffLimit", 2), "backoffLimit with clusterSelector"),
    ("entrypoint behind cd &&", lambda m: _set(_job(m), "entrypoint", "cd /app && " + _job(m)["entrypoint"]),
     "the submitter's shell runs"),
    ("entrypoint with a variable", lambda m: _set(_job(m), "entrypoint", _job(m)["entrypoint"] + " --set x=$HOME"),
     "shell syntax"),
    ("entrypoint flag the CLI rejects", lambda m: _set(_job(m), "entrypoint", _job(m)["entrypoint"] + " --no-such-flag x"),
     "rejects the arguments"),
    ("entrypoint not on the object store",
     lambda m: _set(_job(m), "entrypoint", _job(m)["entrypoint"].replace("s3://marepo/runs", "/tmp/runs")),
     "is not on the object store"),
    ("token auth off", lambda m: _set(_cluster(m)["authOptions"], "mode", "disabled"), "authOptions.mode is not token"),
    ("launcher field Ray does not know", lambda m: _set(m.launcher, "max_worker", 3), "Additional properties"),
    ("launcher 120 CPUs on a 96-vCPU instance",
     lambda m: _set(m.launcher["available_node_types"]["ray.worker.train"]["resources"], "CPU", 120), "exceed one"),
    # 3. A dataset volume that can exist.
    ("the old ReadOnlyMany claim", _old_dataset_claim, "ReadOnlyMany cannot be provisioned"),
    ("a claim nothing provisions", _old_dataset_claim, "neither volumeName nor storageClassName"),
    ("Ray pods mounting the dataset read-write", lambda m: _set(_dataset_mount(m, 0), "readOnly", False),
     "read-write; Ray pods read it only"),
    ("the dataset claim ReadWriteOnce",
     lambda m: _set(_doc(m, "PersistentVolumeClaim", "marepo-dataset", "dataset-volume")["spec"], "accessModes",
                    ["ReadWriteOnce"]), "not ReadWriteMany"),
    ("the dataset claim not binding its volume",
     lambda m: _set(_doc(m, "PersistentVolumeClaim", "marepo-dataset", "dataset-volume")["spec"], "storageClassName",
                    "gp3"), "does not bind"),
    # 4. CUDA build and GPU types.
    ("V100 train group with the CUDA 13 build",
     lambda m: _set(_group(m, "train-workers")["template"]["spec"]["nodeSelector"], "node.kubernetes.io/instance-type",
                    "p3dn.24xlarge"), "has V100 (sm_70)"),
    ("V100 in the launcher", lambda m: _set(m.launcher["available_node_types"]["ray.worker.train"]["node_config"],
                                            "InstanceType", "p3dn.24xlarge"), "has V100 (sm_70)"),
    ("an unverified torch build", lambda m: _replace_text(m, "Dockerfile", "ARG TORCH_INDEX=https://pypi.org/simple",
                                                          "ARG TORCH_INDEX=https://download.pytorch.org/whl/cu128"),
     "is not verified"),
    ("an instance type not in the table",
     lambda m: _set(_group(m, "map-workers")["template"]["spec"]["nodeSelector"], "node.kubernetes.io/instance-type",
                    "g6.2xlarge"), "'g6.2xlarge' is not in infra/gpu-support.yaml"),
    # 7. MLflow answers every name it is reached by.
    ("MLflow refusing marepo-mlflow:5000", lambda m: _allowed_hosts(m, "marepo-mlflow:5000"),
     "refuses Host marepo-mlflow:5000"),
    ("MLflow refusing the short namespace name", lambda m: _allowed_hosts(m, "marepo-mlflow.marepo:5000"),
     "refuses Host marepo-mlflow.marepo:5000"),
    ("compose MLflow without --allowed-hosts",
     lambda m: m.compose["services"]["mlflow"]["command"].pop(), "no --allowed-hosts"),
    # 8. Object store in shared memory.
    ("map group object store beyond /dev/shm",
     lambda m: _set(_group(m, "map-workers")["rayStartParams"], "object-store-memory", "9500000000"), "fall back to /tmp"),
    ("head without object-store-memory",
     lambda m: _cluster(m)["headGroupSpec"]["rayStartParams"].pop("object-store-memory"), "no object-store-memory"),
    ("/dev/shm not in memory", lambda m: _group(m, "train-workers")["template"]["spec"]["volumes"][0]["emptyDir"].pop("medium"),
     "not a memory emptyDir"),
    ("launcher /dev/shm below Ray's default",
     lambda m: _set(m.launcher["available_node_types"]["ray.worker.map-spot"]["docker"], "worker_run_options",
                    ["--shm-size=8g"]), "holds less than Ray's default"),
    ("compose object store beyond shm_size", lambda m: _set(m.compose["services"]["ray-head"], "shm_size", "2gb"),
     "> 0.95 x shm_size"),
    # 9. Long runs.
    ("train group free to land on spot", lambda m: _group(m, "train-workers")["template"]["spec"].pop("affinity"),
     "not required on on-demand"),
    ("head free to land on spot", lambda m: _cluster(m)["headGroupSpec"]["template"]["spec"].pop("affinity"),
     "not required on on-demand"),
    ("train pods disruptible",
     lambda m: (_group(m, "train-workers")["template"]["metadata"].pop("annotations"),
                _remove_doc(m, "PodDisruptionBudget", "marepo-train-workers")), "neither karpenter.sh/do-not-disrupt"),
    ("launcher train node on spot",
     lambda m: _set(m.launcher["available_node_types"]["ray.worker.train"]["node_config"], "InstanceMarketOptions",
                    {"MarketType": "spot"}), "on spot"),
    ("no GCS fault tolerance address",
     lambda m: _cluster(m, "gcs-ft")["gcsFaultToleranceOptions"].pop("redisAddress"), "'redisAddress' is a required"),
    # 10. Security.
    ("container without a security context", lambda m: _ray_container(_group(m, "map-workers")).pop("securityContext"),
     "allowPrivilegeEscalation is not false"),
    ("a capability added back",
     lambda m: _set(_mlflow_pod(m)["containers"][0]["securityContext"], "capabilities", {"drop": ["ALL"], "add": ["NET_ADMIN"]}),
     "capabilities must drop ALL"),
    ("seccomp unconfined",
     lambda m: (_set(_job(m)["submitterPodTemplate"]["spec"]["securityContext"], "seccompProfile", {"type": "Unconfined"}),
                _set(_job(m)["submitterPodTemplate"]["spec"]["containers"][0]["securityContext"], "seccompProfile",
                     {"type": "Unconfined"})), "not RuntimeDefault"),
    ("root allowed", lambda m: (_mlflow_pod(m)["securityContext"].pop("runAsNonRoot"),
                                _mlflow_pod(m)["containers"][0]["securityContext"].pop("runAsNonRoot")),
     "runAsNonRoot is not true"),
    ("autoscaler sidecar without a security context", lambda m: _cluster(m)["autoscalerOptions"].pop("securityContext"),
     "autoscaler sidecar"),
    ("MLflow open to every pod", lambda m: _remove_doc(m, "NetworkPolicy", "marepo-mlflow"), "no NetworkPolicy selects it"),
    ("dashboard open to every pod", lambda m: _set(_doc(m, "NetworkPolicy", "marepo-ray")["spec"]["ingress"][1], "from", []),
     "admits {'everyone': True}"),
    ("dashboard open to another namespace",
     lambda m: _doc(m, "NetworkPolicy", "marepo-ray")["spec"]["ingress"][1]["from"].append(
         {"namespaceSelector": {"matchLabels": {"kubernetes.io/metadata.name": "default"}}}), "admits"),
    ("MLflow on the Ray pods' account", lambda m: _set(_mlflow_pod(m), "serviceAccountName", "marepo-ray"), "is shared by"),
    ("submitter on an undefined account",
     lambda m: _set(_job(m)["submitterPodTemplate"]["spec"], "serviceAccountName", "default"), "is not defined"),
    ("a third-party image by tag", lambda m: _set(m.compose["services"]["postgres"], "image", "postgres:18"),
     "neither pinned by digest nor listed"),
    ("the project's image outside the kustomization", lambda m: m.kustomization["images"].pop(0),
     "is not set by infra/k8s/kustomization.yaml"),
    ("a stale entry in images.yaml", lambda m: _set(m.images["unpinned"], "busybox:1.36", "nowhere"), "no longer used"),
    ("Dockerfile pip install without constraints",
     lambda m: _replace_text(m, "Dockerfile", "RUN pip install -c /tmp/constraints.txt /tmp/dist", "RUN pip install /tmp/dist"),
     "without -c constraints"),
    ("bootstrap stamp without the constraints",
     lambda m: _replace_text(m, "bootstrap.sh", "pyproject.toml constraints.txt scripts", "pyproject.toml scripts"),
     "the stamp does not hash constraints.txt"),
    ("bootstrap install without constraints",
     lambda m: _replace_text(m, "bootstrap.sh", "-c constraints.txt -e", "-e"), "installs without -c constraints.txt"),
    ("a range in the constraints", lambda m: _replace_text(m, "constraints.txt", "\nnumpy==", "\nnumpy>="), "not pinned with =="),
    ("torch pinned to the CPU build", lambda m: _replace_text(m, "constraints.txt", "torch==2.13.0\n", "torch==2.13.0+cpu\n"),
     "is not the image's torch"),
    # 11. First contact on a fresh cluster: local disk, Redis cleanup, storage class, fill before run, pulls.
    ("head without an ephemeral-storage request",
     lambda m: _ray_container(_cluster(m)["headGroupSpec"])["resources"]["requests"].pop("ephemeral-storage"),
     "headGroupSpec: requests ephemeral-storage 0 <"),
    ("the dataset cache in the container's layer",
     lambda m: _ray_container(_group(m, "map-workers"))["env"].pop(), "is not on a disk emptyDir"),
    ("a dataset cache volume below run.dataset_cache_gb",
     lambda m: _set(_volume(_group(m, "train-workers"), "dataset-cache")["emptyDir"], "sizeLimit", "10Gi"),
     "< run.dataset_cache_gb"),
    ("Ray's spill on the container's layer", lambda m: _unmount(_group(m, "map-workers"), "ray-logs"), "/tmp/ray"),
    ("an emptyDir without a sizeLimit",
     lambda m: _volume(_cluster(m)["headGroupSpec"], "ray-logs")["emptyDir"].pop("sizeLimit"), "has no sizeLimit"),
    ("Redis refusing KubeRay's cleanup Job",
     lambda m: _doc(m, "NetworkPolicy", "marepo-redis", "gcs-ft")["spec"]["ingress"][0]["from"].pop(),
     "does not admit the Redis cleanup Job"),
    ("Redis open to the workers",
     lambda m: _doc(m, "NetworkPolicy", "marepo-redis", "gcs-ft")["spec"]["ingress"][0]["from"].append(
         {"podSelector": {"matchLabels": {"ray.io/cluster": "marepo-ray"}}}), "admits {'podSelector'"),
    ("the Redis claim on a class EKS does not have",
     lambda m: _set(_doc(m, "PersistentVolumeClaim", "marepo-redis", "gcs-ft")["spec"], "storageClassName", "gp3"),
     "'gp3' is neither created here nor one EKS creates"),
    ("the run not waiting for the fill",
     lambda m: _doc(m, "RayJob", "marepo-mapfree-paper", "dataset-volume")["spec"]["submitterPodTemplate"]["spec"].pop(
         "initContainers"), "starts without waiting for Job/marepo-dataset-fill"),
    ("a fill without its marker",
     lambda m: _set(_doc(m, "Job", "marepo-dataset-fill", "dataset-volume")["spec"]["template"]["spec"]["containers"][0],
                    "args", ["aws s3 sync s3://marepo/datasets/ /data/"]), "does not remove a marker first"),
    ("no pull secret for the Ray pods",
     lambda m: _set(m.text, "namespace.yaml",  # the first one is marepo-ray's
                    m.text["namespace.yaml"].replace("# imagePullSecrets: [{name: marepo-registry}]\n", "", 1)),
     "ServiceAccount/marepo-ray: no commented `imagePullSecrets"),
    ("no registry login for the launcher",
     lambda m: _replace_text(m, "ray-cluster.yaml", "| docker login", "| true"), "no (commented) registry login"),
    ("an image built for the laptop's platform",
     lambda m: _replace_text(m, "docs/cluster.md", "docker build --platform linux/amd64 -f", "docker build -f"),
     "docs/cluster.md: `docker build -f"),
]


@pytest.mark.parametrize("mutate, expected", [pytest.param(f, e, id=i) for i, f, e in MUTATIONS])
def test_each_seeded_defect_is_caught(mutate, expected):
    manifests = load()
    mutate(manifests)
    found = problems(manifests)
    assert any(expected in p for p in found), f"no problem contains {expected!r}; got:\n" + "\n".join(found)


def test_the_cpu_build_entry_is_what_the_installed_torch_says():
    """The one table entry this machine can check itself: the CPU wheel has no CUDA and no GPU arch."""
    build = load().support["torch_builds"]["https://download.pytorch.org/whl/cpu"]
    assert torch.version.cuda is None and torch.cuda.get_arch_list() == build["archs"] == []
    assert torch.__version__.split("+")[0] == str(build["torch"])


def test_overlays_build_on_the_base():
    m = load()
    base_job, volume_job = _job(m), _doc(m, "RayJob", "marepo-mapfree-paper", "dataset-volume")["spec"]
    mount = _dataset_mount(m, 0)["mountPath"]
    # The volume's copies in place of the bucket's (fill-job.yaml copies s3://marepo/datasets/ to the
    # mount): the dataset and every evaluation dataset of the preset.
    eval_paths = [f"--set run.eval_datasets.{i}.path={mount}/ace"
                  for i in range(len(load_config("mapfree-paper").run.eval_datasets))]
    assert volume_job["entrypoint"] == " ".join([base_job["entrypoint"], f"--set run.dataset={mount}/mapfree/train",
                                                 *eval_paths])
    redis = _doc(m, "Service", "marepo-redis", "gcs-ft")
    address = _cluster(m, "gcs-ft")["gcsFaultToleranceOptions"]["redisAddress"]
    assert address == f"redis://{redis['metadata']['name']}.marepo.svc.cluster.local:{redis['spec']['ports'][0]['port']}"
    fill = _doc(m, "Job", "marepo-dataset-fill", "dataset-volume")["spec"]["template"]["spec"]
    assert not fill["containers"][0]["volumeMounts"][0].get("readOnly")  # the one writer


# Flags that name this deployment's addresses and stores; the test server uses its own.
LOCAL_FLAGS = ("--host", "--port", "--workers", "--artifacts-destination", "--serve-artifacts", "--backend-store-uri")


def _status(port: int, host: str) -> int:
    connection = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
    try:
        connection.request("GET", "/api/2.0/mlflow/experiments/search?max_results=1", headers={"Host": host})
        return connection.getresponse().status
    finally:
        connection.close()


@pytest.mark.slow  # ~10 s or more: out of the fast tier
@pytest.mark.parametrize("manifest", ["infra/k8s/mlflow.yaml", "infra/compose/docker-compose.yaml"])
def test_mlflow_answers_every_host_the_manifests_use(manifest, tmp_path):
    m = load()
    argv = mlflow_commands(m)[manifest]
    flags = [a for a in argv[2:] if not a.startswith(LOCAL_FLAGS)]
    assert mlflow_allowed_hosts(argv), manifest
    hosts = sorted(mlflow_hosts_used(m)[manifest])
    with MlflowServer(f"sqlite:///{tmp_path / 'mlflow.db'}", str(tmp_path / "artifacts"), extra_args=tuple(flags)) as server:
        statuses = {host: _status(server.port, host) for host in hosts}
        refused = _status(server.port, "attacker.example:5000")
    assert statuses == dict.fromkeys(hosts, 200), statuses
    assert refused == 403  # the Host check is on: the statuses above are not a server that allows all

