"""The deployment manifests in infra/: they parse, their commands are real, names agree, nothing is public."""

from __future__ import annotations

import json
import re
import shlex
from importlib.metadata import version
from pathlib import Path

import pytest
import yaml

from orchestration.cli import build_parser
from pipelines.config import REPO_ROOT, load_config

INFRA = REPO_ROOT / "infra"
DOCKERFILE = INFRA / "docker" / "Dockerfile"


def _docs(path: Path) -> list[dict]:
    return [d for d in yaml.safe_load_all(path.read_text()) if d is not None]


def _k8s() -> dict[tuple[str, str], dict]:
    out = {}
    for path in sorted((INFRA / "k8s").glob("*.yaml")):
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
            "PersistentVolumeClaim"} <= kinds


def test_rayjob_entrypoint_is_a_real_marepo_command():
    entrypoint = _k8s()[("RayJob", "marepo-mapfree-paper")]["spec"]["entrypoint"]
    cd_part, run_part = [part.strip() for part in entrypoint.split("&&")]
    workdir = re.search(r"^WORKDIR (\S+)$", DOCKERFILE.read_text(), flags=re.MULTILINE).group(1)
    assert shlex.split(cd_part) == ["cd", workdir]  # the image's source tree, where configs/ resolves
    argv = shlex.split(run_part)
    assert argv[0] == "marepo"
    args = build_parser().parse_args(argv[1:])
    assert args.command == "run" and args.func.__module__ == "orchestration.commands.run_cmd"
    cfg = load_config(str(REPO_ROOT / args.config), args.overrides)
    assert cfg.run.name == "mapfree-paper"
    assert args.storage.startswith("s3://")
    service = _k8s()[("Service", "marepo-mlflow")]
    port = service["spec"]["ports"][0]["port"]
    assert args.mlflow_uri == f"http://marepo-mlflow.{service['metadata']['namespace']}.svc.cluster.local:{port}"


def test_mlflow_server_commands_parse_with_the_installed_mlflow(monkeypatch):
    from mlflow.cli import server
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
    assert header_tags == {f"ghcr.io/marepo-scale/marepo:{pkg_version}-cuda",
                           f"ghcr.io/marepo-scale/marepo:{pkg_version}-cpu"}
    images = _images()
    assert images and set(images) <= header_tags, set(images) - header_tags
    # GPU workloads get the CUDA build; the MLflow server needs none.
    k8s = _k8s()
    gpu_group = k8s[("RayCluster", "marepo-ray")]["spec"]["workerGroupSpecs"][0]["template"]["spec"]
    assert gpu_group["containers"][0]["image"].endswith("-cuda")
    assert _launcher()["docker"]["image"].endswith("-cuda")


def test_dockerfile_pins_match_the_clusters_and_the_bootstrap():
    args = _dockerfile_args()
    assert args["VARIANT"] == "cuda"
    stages = set(re.findall(r"^FROM \S+ AS (\S+)$", DOCKERFILE.read_text(), flags=re.MULTILINE))
    assert {"base-cuda", "base-cpu"} <= stages
    bootstrap = (REPO_ROOT / "scripts" / "bootstrap.sh").read_text()
    assert f"torch=={args['TORCH_VERSION']}" in bootstrap
    assert args["RAY_VERSION"] == version("ray")
    assert _k8s()[("RayCluster", "marepo-ray")]["spec"]["rayVersion"] == args["RAY_VERSION"]


def test_image_holds_what_the_pipeline_reads_from_the_source_tree():
    from marepo.ace.encoder import EncoderConfig
    copied = set(re.findall(r"^COPY (\S+) /app/\1$", DOCKERFILE.read_text(), flags=re.MULTILINE))
    encoder_dir = Path(EncoderConfig().path).parts[0]
    assert {"marepo", "pipelines", "orchestration", "configs", encoder_dir} <= copied, copied
    ignored = {line.strip() for line in (INFRA / "docker" / "Dockerfile.dockerignore").read_text().splitlines()}
    assert not copied & ignored


def test_kubernetes_names_agree():
    k8s = _k8s()
    namespaces = {name for kind, name in k8s if kind == "Namespace"}
    for (kind, name), doc in k8s.items():
        if kind != "Namespace":
            assert doc["metadata"]["namespace"] in namespaces, f"{kind}/{name}"
    job = k8s[("RayJob", "marepo-mapfree-paper")]["spec"]
    assert ("RayCluster", job["clusterSelector"]["ray.io/cluster"]) in k8s
    accounts = {name for kind, name in k8s if kind == "ServiceAccount"}
    claims = {name for kind, name in k8s if kind == "PersistentVolumeClaim"}
    for role, spec in _pod_specs(k8s):
        assert spec["serviceAccountName"] in accounts, role
        volumes = {v["name"]: v for v in spec.get("volumes", [])}
        for container in spec["containers"]:
            for mount in container.get("volumeMounts", []):
                assert mount["name"] in volumes, f"{role}: mount {mount['name']} has no volume"
        for volume in volumes.values():
            if "persistentVolumeClaim" in volume:
                assert volume["persistentVolumeClaim"]["claimName"] in claims, role
    # The dataset path the paper preset reads is where the pods mount the dataset volume.
    dataset = load_config("mapfree-paper").run.dataset
    for role, spec in _pod_specs(k8s)[:2]:
        mounts = [m["mountPath"] for c in spec["containers"] for m in c.get("volumeMounts", [])]
        assert any(dataset.startswith(m.rstrip("/") + "/") for m in mounts), (role, dataset, mounts)
    assert any(dataset.startswith(v.split(":")[1].rstrip("/") + "/")
               for v in _launcher()["docker"]["run_options"] if v.startswith("-v "))
    # The MLflow URI the Ray pods get points at the MLflow Service.
    service = k8s[("Service", "marepo-mlflow")]
    expected = f"http://marepo-mlflow.marepo.svc.cluster.local:{service['spec']['ports'][0]['port']}"
    head_env = {e["name"]: e.get("value") for e in _pod_specs(k8s)[0][1]["containers"][0]["env"]}
    assert head_env["MLFLOW_TRACKING_URI"] == expected
    assert service["spec"]["selector"] == k8s[("Deployment", "marepo-mlflow")]["spec"]["template"]["metadata"]["labels"]


def test_gpu_worker_group_autoscales_and_head_is_cpu_only():
    spec = _k8s()[("RayCluster", "marepo-ray")]["spec"]
    assert spec["enableInTreeAutoscaling"] is True
    head = spec["headGroupSpec"]["template"]["spec"]["containers"][0]
    assert "nvidia.com/gpu" not in head["resources"]["limits"]
    group = spec["workerGroupSpecs"][0]
    assert group["minReplicas"] < group["maxReplicas"]
    assert group["template"]["spec"]["containers"][0]["resources"]["limits"]["nvidia.com/gpu"] == "1"
    launcher = _launcher()
    worker = launcher["available_node_types"]["ray.worker.gpu-spot"]
    assert worker["node_config"]["InstanceMarketOptions"]["MarketType"] == "spot"
    assert worker["min_workers"] < worker["max_workers"]


def test_launcher_matches_rays_cluster_schema():
    import jsonschema
    import ray
    schema = json.loads((Path(ray.__file__).parent / "autoscaler" / "ray-schema.json").read_text())
    jsonschema.validate(_launcher(), schema)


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
    assert "IamInstanceProfile" in launcher["available_node_types"]["ray.worker.gpu-spot"]["node_config"]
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
