"""The deployment manifests in infra/: they parse, their commands are real, names agree, nothing is public."""

from __future__ import annotations

import re
import shlex
import tomllib
from dataclasses import dataclass
from importlib.metadata import version
from pathlib import Path

import pytest
import torch
import yaml
from mlflow.cli import server

from marepo.ace.encoder import EncoderConfig
from marepo.device import autocast_dtype
from orchestration.cli import build_parser
from pipelines.config import REPO_ROOT, load_config

INFRA = REPO_ROOT / "infra"
DOCKERFILE = INFRA / "docker" / "Dockerfile"


def _docs(path: Path) -> list[dict]:
    return [d for d in yaml.safe_load_all(path.read_text()) if d is not None]


def _k8s() -> dict[tuple[str, str], dict]:
    out = {}
    for path in sorted((INFRA / "k8s").glob("*.yaml")):
        if path.name.startswith("kustomiz"):  # kustomize's own files, not objects
            continue
        for doc in _docs(path):
            out[(doc["kind"], doc["metadata"]["name"])] = doc
    return out


def _compose() -> dict:
    return yaml.safe_load((INFRA / "compose" / "docker-compose.yaml").read_text())


def _launcher() -> dict:
    return yaml.safe_load((INFRA / "aws" / "ray-cluster.yaml").read_text())


def _dockerfile_args() -> dict[str, str]:
    return dict(re.findall(r"^ARG (\w+)=(\S+)$", DOCKERFILE.read_text(), flags=re.MULTILINE))


def _pod_specs(k8s) -> list[tuple[str, dict]]:
    cluster = k8s[("RayCluster", "marepo-ray")]["spec"]
    specs = [("head", cluster["headGroupSpec"]["template"]["spec"])]
    specs += [(g["groupName"], g["template"]["spec"]) for g in cluster["workerGroupSpecs"]]
    specs.append(("submitter", k8s[("RayJob", "marepo-mapfree-paper")]["spec"]["submitterPodTemplate"]["spec"]))
    specs.append(("mlflow", k8s[("Deployment", "marepo-mlflow")]["spec"]["template"]["spec"]))
    return specs


def _images() -> list[str]:
    images = [c["image"] for _, spec in _pod_specs(_k8s()) for c in spec["containers"]]
    images += [svc["image"] for name, svc in _compose()["services"].items() if "marepo" in svc["image"]]
    images.append(_launcher()["docker"]["image"])
    return images


def test_every_manifest_parses():
    files = sorted(p for p in INFRA.rglob("*") if p.suffix in (".yaml", ".yml"))
    assert len(files) >= 6, files
    for path in files:
        assert _docs(path), f"{path} is empty"
    kinds = {kind for kind, _ in _k8s()}
    assert {"RayCluster", "RayJob", "Namespace", "ServiceAccount", "Deployment", "Service",
            "NetworkPolicy", "PodDisruptionBudget"} <= kinds


SHELL_OPERATORS = {"&&", "||", ";", "|", "&", ">", ">>", "<", "cd", "export"}


def test_rayjob_entrypoint_is_one_plain_marepo_command(tmp_path, monkeypatch):
    """KubeRay pastes the entrypoint unquoted after ``ray job submit --``: a shell operator would split
    it there (only its first command would reach the cluster). The config must resolve from any
    directory, as in the image (an installed wheel, no source tree)."""
    job = _k8s()[("RayJob", "marepo-mapfree-paper")]["spec"]
    argv = shlex.split(job["entrypoint"])
    assert not SHELL_OPERATORS & set(argv) and not any(c in job["entrypoint"] for c in ";&|<>`$"), argv
    assert argv[0] == "marepo"
    args = build_parser().parse_args(argv[1:])
    assert args.command == "run" and args.func.__module__ == "orchestration.commands.run_cmd"
    monkeypatch.chdir(tmp_path)
    cfg = load_config(args.config, args.overrides)
    assert cfg.run.name == "mapfree-paper"
    assert args.storage.startswith("s3://")
    service = _k8s()[("Service", "marepo-mlflow")]
    port = service["spec"]["ports"][0]["port"]
    assert args.mlflow_uri == f"http://marepo-mlflow.{service['metadata']['namespace']}.svc.cluster.local:{port}"
    # On a shared cluster (clusterSelector) KubeRay >= 1.6 rejects backoffLimit; 1.5 deletes the cluster.
    assert "clusterSelector" in job and "backoffLimit" not in job


def test_mlflow_server_commands_parse_with_the_installed_mlflow(monkeypatch):
    monkeypatch.setenv("MLFLOW_BACKEND_STORE_URI", "postgresql://u@db:5432/mlflow")
    deployment = _k8s()[("Deployment", "marepo-mlflow")]["spec"]["template"]["spec"]["containers"][0]
    compose = _compose()["services"]["mlflow"]
    for argv in (deployment["args"], compose["command"]):
        assert argv[:2] == ["mlflow", "server"]
        ctx = server.make_context("server", list(argv[2:]))
        assert ctx.params["serve_artifacts"] is True
        assert ctx.params["artifacts_destination"].startswith("s3://")
    buckets = re.search(r"-bucket=(\S+)", _compose()["services"]["seaweedfs"]["command"]).group(1).split(",")
    compose_dest = server.make_context("server", list(compose["command"][2:])).params["artifacts_destination"]
    assert compose_dest.removeprefix("s3://").split("/")[0] in buckets


def test_images_agree_with_the_dockerfile_and_package_version():
    pkg_version = version("marepo-scale")
    header_tags = set(re.findall(r"-t (\S+) \.", DOCKERFILE.read_text()))
    assert header_tags == {f"ghcr.io/marepo-scale/marepo-cuda:{pkg_version}",
                           f"ghcr.io/marepo-scale/marepo-cpu:{pkg_version}"}
    kustomized = {f"{e['name']}:{e['newTag']}" for e in yaml.safe_load((INFRA / "k8s" / "kustomization.yaml").read_text())["images"]}
    assert kustomized == header_tags
    images = _images()
    assert images and set(images) <= header_tags, set(images) - header_tags
    # GPU workloads get the CUDA build; the MLflow server needs none.
    for group in _k8s()[("RayCluster", "marepo-ray")]["spec"]["workerGroupSpecs"]:
        assert "marepo-cuda:" in group["template"]["spec"]["containers"][0]["image"], group["groupName"]
    assert "marepo-cuda:" in _launcher()["docker"]["image"]


def test_dockerfile_pins_match_the_clusters_and_the_bootstrap():
    args = _dockerfile_args()
    assert args["VARIANT"] == "cuda"
    text = DOCKERFILE.read_text()
    stages = dict((stage, image) for image, stage in re.findall(r"^FROM (\S+) AS (\S+)$", text, flags=re.MULTILINE))
    assert {"base-cuda", "base-cpu", "wheel"} <= set(stages)
    # Ray's launcher drives the container as user `ray` with sudo: the rayproject/ray images.
    assert all(image.startswith("rayproject/ray:${RAY_VERSION}-") for image in stages.values()), stages
    assert stages["base-cuda"].endswith("-gpu") and stages["base-cpu"].endswith("-cpu")
    bootstrap = (REPO_ROOT / "scripts" / "bootstrap.sh").read_text()
    assert f"torch=={args['TORCH_VERSION']}" in bootstrap
    assert args["RAY_VERSION"] == version("ray")
    assert _k8s()[("RayCluster", "marepo-ray")]["spec"]["rayVersion"] == args["RAY_VERSION"]
    # The package's own lower bound is the Ray it is run and tested with (clusters need the same version).
    ray_req = next(r for r in _pyproject()["project"]["dependencies"] if r.startswith("ray["))
    assert ray_req.endswith(f">={args['RAY_VERSION']}"), ray_req


def _pyproject() -> dict:
    return tomllib.loads((REPO_ROOT / "pyproject.toml").read_text())


def test_image_installs_the_wheel_with_everything_it_needs():
    """The image installs the package from its wheel (presets and weights are package data), so the
    wheel stage copies exactly the packages pyproject ships plus the weights' folder."""
    text = DOCKERFILE.read_text()
    copied = set(re.findall(r"^COPY --chown=\S+ (\S+) /home/ray/src/\1$", text, flags=re.MULTILINE))
    packages = {p.rstrip("*") for p in _pyproject()["tool"]["setuptools"]["packages"]["find"]["include"]}
    encoder_dir = Path(EncoderConfig().path).parts[0]
    assert packages | {encoder_dir} <= copied, copied
    shipped = {f for files in _pyproject()["tool"]["setuptools"]["data-files"].values() for f in files}
    # The default encoder and every committed encoder or regressor a preset names (the released encoder
    # is not committed).
    presets = [load_config(p.stem) for p in sorted((REPO_ROOT / "pipelines" / "presets").glob("*.yaml"))]
    named = {cfg.encoder.path for cfg in presets} | {cfg.regressor.init for cfg in presets} | {EncoderConfig().path}
    committed = {path for path in named if path and (REPO_ROOT / path).is_file()}
    assert EncoderConfig().path in committed and load_config("demo").regressor.init in committed, committed
    assert committed <= shipped, (committed, shipped)
    assert re.search(r"^RUN pip install -c /tmp/constraints.txt /tmp/dist/\*\.whl ", text, flags=re.MULTILINE)
    assert "marepo config show mapfree-paper" in text  # the installed wheel resolves the preset
    ignored = {line.strip() for line in (INFRA / "docker" / "Dockerfile.dockerignore").read_text().splitlines()}
    assert not copied & ignored


def test_compose_has_a_ray_head_s3_and_mlflow_it_can_build():
    """What ``docker compose config`` checks (the compose plugin is not installed here): services refer
    to existing services, images it must build have a build section pointing at the Dockerfile, every
    secret comes from the shell; plus a Ray head whose jobs get the S3 and MLflow endpoints."""
    compose_file = INFRA / "compose" / "docker-compose.yaml"
    services = _compose()["services"]
    assert {"seaweedfs", "postgres", "mlflow", "ray-head"} <= set(services)
    for name, svc in services.items():
        assert set(svc.get("depends_on", {})) <= set(services), name
        for volume in svc.get("volumes", []):
            source = volume.split(":")[0]
            assert source.startswith(("$", ".", "/")) or source in _compose()["volumes"], (name, volume)
        if svc["image"].startswith("ghcr.io/marepo-scale/"):
            build = svc["build"]
            context = (compose_file.parent / build["context"]).resolve()
            assert context == REPO_ROOT.resolve() and (context / build["dockerfile"]) == DOCKERFILE, name
            assert f"marepo-{build['args']['VARIANT']}:" in svc["image"], name
    head = services["ray-head"]
    assert head["command"][:4] == ["ray", "start", "--head", "--block"]
    env = head["environment"]
    assert env["AWS_ENDPOINT_URL"] == "http://seaweedfs:8333" and env["MLFLOW_TRACKING_URI"] == "http://mlflow:5000"
    assert env["RAY_AUTH_MODE"] == "token" and "8265:8265" in head["ports"][0]


def test_kubernetes_names_agree():
    """Names across files (what tests/infra_checks.py checks per object is not repeated here)."""
    k8s = _k8s()
    # The paper preset reads its dataset from the bucket (no volume needed); the dataset-volume overlay
    # mounts an EFS copy instead (tests/test_infra_checks.py checks its entrypoint).
    assert load_config("mapfree-paper").run.dataset.startswith("s3://marepo/datasets/")
    # The MLflow URI the Ray pods get points at the MLflow Service.
    service = k8s[("Service", "marepo-mlflow")]
    expected = f"http://marepo-mlflow.marepo.svc.cluster.local:{service['spec']['ports'][0]['port']}"
    head_env = {e["name"]: e.get("value") for e in _pod_specs(k8s)[0][1]["containers"][0]["env"]}
    assert head_env["MLFLOW_TRACKING_URI"] == expected


# GPU memory per GPU of the instance types the manifests name (infra/gpu-support.yaml).
GPU_MEMORY_GB = {name: t["gpu_memory_gb"] for name, t in
                 yaml.safe_load((INFRA / "gpu-support.yaml").read_text())["instance_types"].items()}


@dataclass
class NodeShape:
    """What one node of a group offers Ray (its CPU/GPU resources) and how many nodes it may have."""

    group: str
    cpus: float
    gpus: float
    gpu_gb: float
    max_nodes: int

    def per_node(self, cpus: float, gpus: float) -> int:
        """How many tasks/actors asking for ``cpus``/``gpus`` fit on one node."""
        fits = [self.cpus // cpus] + ([self.gpus // gpus] if gpus else [])
        return int(min(fits))


def _k8s_shapes() -> tuple[NodeShape, dict, list[NodeShape]]:
    """The head's pod spec and the worker groups of the RayCluster. KubeRay sets a pod's Ray CPUs and
    GPUs from its container limits unless rayStartParams name them."""
    spec = _k8s()[("RayCluster", "marepo-ray")]["spec"]

    def shape(name, group, replicas):
        pod = group["template"]["spec"]
        limits = pod["containers"][0]["resources"]["limits"]
        params = group.get("rayStartParams", {})
        instance = pod["nodeSelector"]["node.kubernetes.io/instance-type"]
        return NodeShape(name, float(params.get("num-cpus", limits["cpu"])),
                         float(params.get("num-gpus", limits.get("nvidia.com/gpu", 0))),
                         GPU_MEMORY_GB.get(instance, 0), replicas)

    head = shape("head", spec["headGroupSpec"], 1)
    return head, spec["headGroupSpec"]["template"]["spec"], [
        shape(g["groupName"], g, g["maxReplicas"]) for g in spec["workerGroupSpecs"]]


def _launcher_shapes() -> tuple[NodeShape, str, list[NodeShape]]:
    launcher = _launcher()
    types = launcher["available_node_types"]

    def shape(name, node_type):
        return NodeShape(name, float(node_type["resources"]["CPU"]), float(node_type["resources"].get("GPU", 0)),
                         GPU_MEMORY_GB.get(node_type["node_config"]["InstanceType"], 0),
                         node_type.get("max_workers", 1))

    head_name = launcher["head_node_type"]
    workers = [shape(n, t) for n, t in types.items() if n != head_name]
    return shape(head_name, types[head_name]), types[head_name]["node_config"]["InstanceType"], workers


def _ace_buffer_peak_bytes(cfg) -> int:
    """GPU bytes of one ACE mapping buffer at its peak: 512-d features (in the autocast dtype on a GPU:
    fp16 for ``auto``), a float32 pixel pair and an int64 view index per entry, held twice while
    ``torch.cat`` assembles it."""
    feature_bytes = 4 if autocast_dtype(torch.device("cuda"), cfg.mapping.precision) is None else 2
    return 2 * cfg.mapping.buffer_size * (512 * feature_bytes + 2 * 4 + 8)


def _check_paper_requests_fit(where: str, head: NodeShape, head_has_gpu: bool, workers: list[NodeShape]):
    cfg = load_config("mapfree-paper")
    # No stage work on the head: every Ray task/actor must land on a worker group.
    assert head.cpus == 0 and head.gpus == 0, f"{where}: the head offers Ray {head.cpus} CPU, {head.gpus} GPU"
    for stage in (cfg.map, cfg.generate):
        name = type(stage).__name__
        fitting = [g for g in workers if g.per_node(stage.num_cpus, stage.num_gpus) >= 1]
        assert fitting, f"{where}: no group fits {name} ({stage.num_cpus} CPU, {stage.num_gpus} GPU)"
        assert stage.num_gpus > 0 and stage.device in ("auto", "cuda"), f"{name} is meant for GPUs"
    gpu_share = 1 / cfg.map.num_gpus  # concurrent heads per GPU
    for group in (g for g in workers if g.per_node(cfg.map.num_cpus, cfg.map.num_gpus) >= 1):
        peak_gb = gpu_share * _ace_buffer_peak_bytes(cfg) / 1e9
        assert peak_gb <= group.gpu_gb, f"{where}/{group.group}: {peak_gb:.1f} GB of ACE buffers > {group.gpu_gb} GB"
    # Ray Train: all workers on one node (DDP over the node's NVLink), each with its CPUs and one GPU.
    t = cfg.train
    assert t.use_gpu
    trainers = [g for g in workers if g.per_node(t.cpus_per_worker, 1) >= t.num_workers]
    assert trainers, f"{where}: no node fits {t.num_workers} train workers of {t.cpus_per_worker} CPU + 1 GPU"
    # finetune and evaluate run in the driver, on the head: it has a GPU for their CUDA work.
    assert cfg.finetune.device in ("auto", "cuda") and cfg.evaluate.device in ("auto", "cuda")
    assert head_has_gpu, f"{where}: the head (driver) has no GPU for finetune/evaluate"
    # The preset joins the cluster it runs on instead of starting a private local Ray.
    assert cfg.ray.address == "auto"


def test_every_paper_resource_request_fits_the_kubernetes_groups():
    head, head_pod, workers = _k8s_shapes()
    head_gpus = int(head_pod["containers"][0]["resources"]["limits"].get("nvidia.com/gpu", 0))
    _check_paper_requests_fit("raycluster.yaml", head, head_gpus >= 1, workers)
    spec = _k8s()[("RayCluster", "marepo-ray")]["spec"]
    assert spec["enableInTreeAutoscaling"] is True
    groups = {g["groupName"]: g for g in spec["workerGroupSpecs"]}
    assert {"map-workers", "train-workers"} <= set(groups)
    for group in groups.values():
        assert group["minReplicas"] == 0 < group["maxReplicas"]  # scale to zero when idle
        limits = group["template"]["spec"]["containers"][0]["resources"]
        assert limits["requests"] == limits["limits"]  # Ray's resources equal what Kubernetes reserves


def test_every_paper_resource_request_fits_the_launcher_node_types():
    head, head_instance, workers = _launcher_shapes()
    _check_paper_requests_fit("ray-cluster.yaml", head, GPU_MEMORY_GB.get(head_instance, 0) > 0, workers)
    types = _launcher()["available_node_types"]
    assert types["ray.worker.map-spot"]["node_config"]["InstanceMarketOptions"]["MarketType"] == "spot"
    for name, node_type in types.items():
        if name != _launcher()["head_node_type"]:
            assert node_type["min_workers"] == 0 < node_type["max_workers"]


def test_a_request_that_does_not_fit_is_caught():
    """The fit check itself: the old figures (8 CPUs per train worker on 7-CPU pods, two 8.3 GB
    buffers per 16 GB GPU) fail it."""
    shape = NodeShape("map", cpus=7, gpus=1, gpu_gb=16, max_nodes=16)
    assert shape.per_node(8, 1) == 0 and shape.per_node(4, 0.5) == 1 and shape.per_node(3, 0.5) == 2
    old = load_config("mapfree-paper", ["map.num_gpus=0.5"])
    assert (1 / old.map.num_gpus) * _ace_buffer_peak_bytes(old) / 1e9 > shape.gpu_gb


def _walk(node, path=""):
    if isinstance(node, dict):
        for key, value in node.items():
            yield from _walk(value, f"{path}.{key}")
    elif isinstance(node, list):
        for i, value in enumerate(node):
            yield from _walk(value, f"{path}[{i}]")
    else:
        yield path, node


def test_nothing_is_public_and_no_credentials_in_files():
    k8s = _k8s()
    for (kind, name), doc in k8s.items():
        if kind == "Service":
            assert doc["spec"].get("type", "ClusterIP") == "ClusterIP", name
    assert k8s[("RayCluster", "marepo-ray")]["spec"]["headGroupSpec"]["serviceType"] == "ClusterIP"
    assert k8s[("RayCluster", "marepo-ray")]["spec"]["authOptions"]["mode"] == "token"
    for name, svc in _compose()["services"].items():
        for port in svc.get("ports", []):
            assert str(port).startswith("127.0.0.1:"), f"compose {name} publishes {port} beyond loopback"
    launcher = _launcher()
    assert launcher["provider"]["use_internal_ips"] is True
    assert launcher.get("auth_mode", "token") == "token"
    head_start = " ".join(launcher["head_start_ray_commands"])
    assert "--dashboard-host=127.0.0.1" in head_start
    for name, node_type in launcher["available_node_types"].items():
        config = node_type["node_config"]
        assert "IamInstanceProfile" in config, name
        # Without its own group the launcher creates one that admits SSH from 0.0.0.0/0.
        assert config.get("SecurityGroupIds"), f"{name}: no SecurityGroupIds"
    # No set-up inside the container: the image has everything.
    assert not launcher["setup_commands"] and not launcher["worker_setup_commands"]
    secret_name = re.compile(r"SECRET|PASSWORD|ACCESS_KEY|TOKEN", re.IGNORECASE)
    for (kind, name), doc in k8s.items():
        for path, value in _walk(doc):
            if path.endswith(".name") and isinstance(value, str) and secret_name.search(value):
                pytest.fail(f"{kind}/{name}{path}: credential env var {value} set in a manifest")
    for name, svc in _compose()["services"].items():
        for key, value in svc.get("environment", {}).items():
            if secret_name.search(key) or "PASSWORD" in str(value):
                assert re.search(r"\$\{\w+:\?[^}]+\}", str(value)), f"compose {name}.{key} must come from the shell"
    for path in INFRA.rglob("*"):
        if path.is_file():
            text = path.read_text()
            assert not re.search(r"AKIA[0-9A-Z]{16}", text), path
            # A literal value, not a reference to the shell's variable ($VAR / ${VAR:?...}).
            assert not re.search(r"aws_secret_access_key\s*[:=]\s*[^\s$]", text, re.IGNORECASE), path


def test_every_marepo_command_named_in_infra_is_real(capsys):
    """``marepo <cmd>`` in the README and in the manifests' comments: each is a registered command
    whose ``--help`` parses."""
    used = set()
    for path in INFRA.rglob("*"):
        if path.is_file():
            # Command lines only: at the start of a (comment) line, as in code blocks and usage notes.
            used |= set(re.findall(r"(?m)^[#>\s$]*marepo ([a-z]+)", path.read_text()))
    assert {"run", "submit", "jobs", "status"} <= used, used
    for command in sorted(used):
        with pytest.raises(SystemExit) as exit_info:
            build_parser().parse_args([command, "--help"])
        assert exit_info.value.code == 0, command
        assert f"usage: marepo {command}" in capsys.readouterr().out
