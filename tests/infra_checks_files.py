"""Checks across the files of infra/: the torch build against the GPUs named, images pinned or set in
one place, MLflow's allowed hosts against the names it is reached by, the launcher's and compose's
object store and instance fit, and the constraints file the image and the bootstrap share."""

from __future__ import annotations

import json
import re
from pathlib import Path
from urllib.parse import urlparse

import jsonschema
import ray
from mlflow.cli import server
from mlflow.server.security_utils import is_allowed_host_header
from ray._private import ray_constants

from infra_checks_k8s import SHM_USABLE
from infra_model import Manifests, docker_size, pods

DIGEST = re.compile(r"@sha256:[0-9a-f]{64}$")


def dockerfile_args(text: str) -> dict[str, str]:
    """``ARG NAME=VALUE`` lines; within a named stage (``FROM ... AS stage``) keyed ``stage:NAME``."""
    args, stage = {}, ""
    for line in text.splitlines():
        if m := re.match(r"^FROM \S+(?: AS (\S+))?$", line):
            stage = m.group(1) or ""
        elif m := re.match(r"^ARG (\w+)=(\S+)$", line):
            args[f"{stage}:{m.group(1)}" if stage else m.group(1)] = m.group(2)
    return args


def gpu_instance_types(m: Manifests) -> dict[str, str]:
    """instance type -> where it is named, for every node the manifests and the launcher can start."""
    named = {}
    for where, docs in m.sets().items():
        for pod in pods(docs):
            instance = (pod.spec.get("nodeSelector") or {}).get("node.kubernetes.io/instance-type")
            if instance:
                named.setdefault(instance, f"{where}: {pod.where}")
    for name, node_type in m.launcher["available_node_types"].items():
        named.setdefault(node_type["node_config"]["InstanceType"], f"infra/aws/ray-cluster.yaml: {name}")
    return named


def _covers(archs: list[str], capability: str) -> bool:
    major, minor = (int(x) for x in capability.split("."))
    for arch in archs:
        digits = re.fullmatch(r"sm_(\d+)(\d)[af]?", arch)
        if digits and int(digits.group(1)) == major and int(digits.group(2)) <= minor:
            return True
    return False


def check_gpu_build(m: Manifests) -> list[str]:
    index = dockerfile_args(m.text["Dockerfile"]).get("base-cuda:TORCH_INDEX")
    build = m.support["torch_builds"].get(index)
    if build is None:
        return [f"infra/docker/Dockerfile: torch index {index!r} is not in infra/gpu-support.yaml"]
    out = []
    if build["verified"] is not True:
        out.append(f"infra/docker/Dockerfile: the torch build of {index} is not verified in infra/gpu-support.yaml")
    if str(build["torch"]) != dockerfile_args(m.text["Dockerfile"]).get("TORCH_VERSION"):
        out.append(f"infra/gpu-support.yaml: the build of {index} is torch {build['torch']}, the Dockerfile's is not")
    for instance, where in gpu_instance_types(m).items():
        node = m.support["instance_types"].get(instance)
        if node is None:
            out.append(f"{where}: instance type {instance!r} is not in infra/gpu-support.yaml")
            continue
        if node.get("gpus"):
            capability = m.support["gpus"][node["gpu"]]["compute_capability"]
            if not _covers(build["archs"], capability):
                out.append(f"{where}: {instance} has {node['gpu']} (sm_{capability.replace('.', '')}); the image's "
                           f"torch build ({index}, CUDA {build['cuda']}) has kernels for {build['archs']} only")
    return out


def image_references(m: Manifests) -> list[tuple[str, str]]:
    """(where, image) for every image infra/ pulls."""
    refs = [(f"{where}: {pod.where}", c["image"]) for where, docs in m.sets().items()
            for pod in pods(docs) for c in pod.spec.get("initContainers", []) + pod.spec.get("containers", [])]
    refs += [(f"infra/compose: {name}", svc["image"]) for name, svc in m.compose["services"].items()]
    refs.append(("infra/aws/ray-cluster.yaml: docker.image", m.launcher["docker"]["image"]))
    stages = set(re.findall(r"^FROM \S+ AS (\S+)$", m.text["Dockerfile"], flags=re.MULTILINE))
    for image in re.findall(r"^FROM (\S+)", m.text["Dockerfile"], flags=re.MULTILINE):
        if image not in stages and not image.startswith("base-$"):
            refs.append(("infra/docker/Dockerfile: FROM", image))
    return refs


def _image_name(image: str) -> str:
    name = image.split("@")[0]
    return name.rsplit(":", 1)[0] if ":" in name.split("/")[-1] else name


def check_images(m: Manifests) -> list[str]:
    """Each image is pinned by digest, or is the project's own set in one place, or is listed in
    infra/images.yaml as still waiting for its digest (and no listed one is stale)."""
    own, unpinned = set(m.images["own"]), dict(m.images["unpinned"])
    kustomized = {e["name"] for e in m.kustomization.get("images", [])}
    out, used = [], set()
    for where, image in image_references(m):
        name = _image_name(image)
        if name in own:
            if where.startswith("infra/k8s") and name not in kustomized:
                out.append(f"{where}: {image} is not set by infra/k8s/kustomization.yaml images")
            if where.startswith("infra/compose") and "build" not in m.compose["services"][where.split(": ")[1]]:
                out.append(f"{where}: {image} has no build section")
            continue
        if DIGEST.search(image):
            continue
        if image in unpinned:
            used.add(image)
            continue
        out.append(f"{where}: {image} is neither pinned by digest nor listed in infra/images.yaml")
    out += [f"infra/images.yaml: {image} is listed but no longer used" for image in set(unpinned) - used]
    return out


def mlflow_allowed_hosts(argv: list[str]) -> list[str] | None:
    """The hosts an `mlflow server` command line allows, as the installed MLflow parses them."""
    params = server.make_context("server", list(argv[2:]), resilient_parsing=True).params
    return [h.strip() for h in params["allowed_hosts"].split(",")] if params.get("allowed_hosts") else None


def mlflow_hosts_used(m: Manifests) -> dict[str, set[str]]:
    """Host headers each MLflow server receives: its service names (as clients send them, with the
    port), every MLflow URI in the manifests, and the port-forward / published port on this host."""
    service = m.doc("Service", "marepo-mlflow")
    name, namespace, port = service["metadata"]["name"], service["metadata"]["namespace"], service["spec"]["ports"][0]["port"]
    k8s = {f"{name}:{port}", f"{name}.{namespace}:{port}", f"{name}.{namespace}.svc:{port}",
           f"{name}.{namespace}.svc.cluster.local:{port}", f"localhost:{port}", f"127.0.0.1:{port}"}
    for docs in m.sets().values():
        for doc in docs:
            text = str(doc)
            k8s |= {urlparse(u).netloc for u in re.findall(rf"http://{name}[\w.\-]*:\d+", text)}
    compose_port = m.compose["services"]["mlflow"]["ports"][0].split(":")[-1]
    compose = {f"mlflow:{compose_port}", f"localhost:{compose_port}", f"127.0.0.1:{compose_port}"}
    compose |= {urlparse(u).netloc for u in re.findall(r"http://mlflow:\d+", str(m.compose))}
    return {"infra/k8s/mlflow.yaml": k8s, "infra/compose/docker-compose.yaml": compose}


def mlflow_commands(m: Manifests) -> dict[str, list[str]]:
    deployment = next(d for d in m.k8s if d["kind"] == "Deployment" and d["metadata"]["name"] == "marepo-mlflow")
    return {"infra/k8s/mlflow.yaml": deployment["spec"]["template"]["spec"]["containers"][0]["args"],
            "infra/compose/docker-compose.yaml": m.compose["services"]["mlflow"]["command"]}


def check_mlflow_hosts(m: Manifests) -> list[str]:
    out = []
    used = mlflow_hosts_used(m)
    for where, argv in mlflow_commands(m).items():
        allowed = mlflow_allowed_hosts(argv)
        if allowed is None:
            out.append(f"{where}: no --allowed-hosts: MLflow's default (localhost, private IPs) refuses {sorted(used[where])}")
            continue
        out += [f"{where}: --allowed-hosts refuses Host {host}" for host in sorted(used[where])
                if not is_allowed_host_header(allowed, host)]
    return out


def ray_default_object_store(memory_bytes: float, shm_bytes: float) -> float:
    """Ray's own object store size on a node (ray._private.utils.resolve_object_store_memory's rule,
    from the installed Ray's constants): 30 % of memory, at most 200 GB and what /dev/shm holds."""
    cap = min(ray_constants.DEFAULT_OBJECT_STORE_MAX_MEMORY_BYTES,
              max(ray_constants.REQUIRE_SHM_SIZE_THRESHOLD, int(shm_bytes * SHM_USABLE)))
    return min(memory_bytes * ray_constants.DEFAULT_OBJECT_STORE_MEMORY_PROPORTION, cap)


def _shm_option(options: list[str]) -> float | None:
    sizes = [docker_size(o.split("=", 1)[1]) for o in options if o.startswith("--shm-size=")]
    return sizes[-1] if sizes else None


def check_launcher(m: Manifests) -> list[str]:
    """Node types fit their instance; head and train worker on demand; /dev/shm holds Ray's whole default
    object store (Ray shrinks the store to fit a smaller one)."""
    out = []
    launcher, types = m.launcher, m.launcher["available_node_types"]
    docker = launcher.get("docker", {})
    for name, node_type in types.items():
        instance = m.support["instance_types"].get(node_type["node_config"]["InstanceType"])
        if instance is None:
            continue  # reported by check_gpu_build
        res = node_type.get("resources", {})
        if res.get("CPU", 0) > instance["vcpus"] or res.get("GPU", 0) > instance["gpus"]:
            out.append(f"infra/aws/ray-cluster.yaml: {name}: resources {res} exceed one {node_type['node_config']['InstanceType']}")
        is_head = name == launcher["head_node_type"]
        options = docker.get("run_options", []) + (docker.get("head_run_options", []) if is_head
                                                    else node_type.get("docker", {}).get("worker_run_options", []))
        shm = _shm_option(options)
        memory = instance["memory_gib"] * 2**30
        wanted = memory * ray_constants.DEFAULT_OBJECT_STORE_MEMORY_PROPORTION
        wanted = min(wanted, ray_constants.DEFAULT_OBJECT_STORE_MAX_MEMORY_BYTES)
        if shm is None or ray_default_object_store(memory, shm) < wanted:
            out.append(f"infra/aws/ray-cluster.yaml: {name}: /dev/shm ({shm}) holds less than Ray's default "
                       f"object store of {wanted:.3g} bytes")
        if shm is not None and shm >= memory:
            out.append(f"infra/aws/ray-cluster.yaml: {name}: --shm-size is not below the node's memory")
        spot = node_type["node_config"].get("InstanceMarketOptions", {}).get("MarketType") == "spot"
        if spot and (is_head or res.get("GPU", 0) >= max(t.get("resources", {}).get("GPU", 0) for t in types.values())):
            out.append(f"infra/aws/ray-cluster.yaml: {name}: on spot (the head and the train node must be on demand)")
    return out


def check_compose(m: Manifests) -> list[str]:
    head = m.compose["services"]["ray-head"]
    stores = [int(a.split("=", 1)[1]) for a in head["command"] if a.startswith("--object-store-memory=")]
    if not stores:
        return ["infra/compose: ray-head: no --object-store-memory"]
    shm = docker_size(head.get("shm_size", "64m"))
    if stores[-1] > SHM_USABLE * shm:
        return [f"infra/compose: ray-head: object store {stores[-1]} > {SHM_USABLE} x shm_size {head.get('shm_size')}"]
    return []


def constraint_pins(text: str) -> dict[str, str]:
    pins = {}
    for line in text.splitlines():
        line = line.split("#")[0].strip()
        if line:
            name, _, pinned = line.partition("==")
            pins[name.lower().replace("_", "-")] = pinned if re.fullmatch(r"[\w.!+]+", pinned) else ""
    return pins


def check_constraints(m: Manifests) -> list[str]:
    """The constraints file pins every package exactly; the image and the bootstrap install every
    package with it, and the bootstrap's stamp changes with it."""
    out = []
    pins = constraint_pins(m.text["constraints.txt"])
    out += [f"constraints.txt: {name} is not pinned with == (got {v!r})" for name, v in pins.items() if not v]
    torch = dockerfile_args(m.text["Dockerfile"]).get("TORCH_VERSION")
    if pins.get("torch") != torch:
        out.append(f"constraints.txt: torch=={pins.get('torch')} is not the image's torch {torch} (without a local version)")
    installs = re.findall(r"pip install ([^\n\\]*(?:\\\n[^\n\\]*)*)", m.text["Dockerfile"])
    out += [f"infra/docker/Dockerfile: `pip install {i.split()[0]} ...` without -c constraints" for i in installs
            if "-c /tmp/constraints.txt" not in i]
    if "COPY constraints.txt /tmp/constraints.txt" not in m.text["Dockerfile"]:
        out.append("infra/docker/Dockerfile: does not copy constraints.txt")
    bootstrap = m.text["bootstrap.sh"]
    for line in (ln for ln in bootstrap.splitlines() if "pip install" in ln and "--upgrade pip" not in ln):
        if "-c constraints.txt" not in line:
            out.append(f"scripts/bootstrap.sh: {line.strip()[:60]}... installs without -c constraints.txt")
    stamp = next((ln for ln in bootstrap.splitlines() if ln.startswith("want=")), "")
    if "constraints.txt" not in stamp:
        out.append("scripts/bootstrap.sh: the stamp does not hash constraints.txt (a changed pin would not reinstall)")
    return out


def check_launcher_schema(m: Manifests) -> list[str]:
    """Ray's own schema of the launcher config (ray-schema.json of the installed Ray)."""
    schema = json.loads((Path(ray.__file__).parent / "autoscaler" / "ray-schema.json").read_text())
    return [f"infra/aws/ray-cluster.yaml: {'.'.join(map(str, e.absolute_path)) or '(top)'}: {e.message}"
            for e in jsonschema.Draft7Validator(schema).iter_errors(m.launcher)]


PULL_SECRET_LINE = re.compile(r"^#\s*imagePullSecrets:\s*\[\{name:\s*[\w.-]+\}\]\s*$", re.MULTILINE)


def check_pull_secrets(m: Manifests) -> list[str]:
    """Each service account whose pods pull the project's image carries the (commented) imagePullSecrets
    line a private registry needs, in infra/k8s/namespace.yaml."""
    own = set(m.images["own"])
    accounts = {pod.spec.get("serviceAccountName") for pod in pods(m.k8s)
                if any(_image_name(c["image"]) in own for c in pod.spec.get("initContainers", []) + pod.spec["containers"])}
    docs = {}
    for text in m.text["namespace.yaml"].split("\n---"):
        match = re.search(r"^kind: ServiceAccount\nmetadata:\n  name: (\S+)", text.strip(), re.MULTILINE)
        if match:
            docs[match.group(1)] = text
    return [f"infra/k8s/namespace.yaml: ServiceAccount/{a}: no commented `imagePullSecrets: [{{name: ...}}]` line "
            f"for a private registry" for a in sorted(map(str, accounts)) if not PULL_SECRET_LINE.search(docs.get(a, ""))]


def check_launcher_login(m: Manifests) -> list[str]:
    """The launcher's initialization_commands (run on the host before docker pulls) show the registry
    login, commented, right below the key."""
    block = m.text["ray-cluster.yaml"].partition("\ninitialization_commands:")[2].split("\n\n")[0]
    if not re.search(r"^#\s*- .*\| docker login .*--password-stdin", block, re.MULTILINE):
        return ["infra/aws/ray-cluster.yaml: initialization_commands: no (commented) registry login "
                "(`... | docker login ... --password-stdin`)"]
    return []


def check_build_platform(m: Manifests) -> list[str]:
    """Every `docker build` written down for operators builds for the x86 nodes (an ARM laptop would
    otherwise build an image that does not start there)."""
    out = []
    for name, text in m.text.items():
        # Command lines (also as comments), not prose that names the command.
        for line in re.findall(r"^[#\s]*docker (?:buildx )?build\b.*$", text, flags=re.MULTILINE):
            if "--platform linux/amd64" not in line:
                out.append(f"{name}: `{line.strip()[:70]}` without --platform linux/amd64")
    return out
