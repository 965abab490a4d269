"""The deployment files of infra/ as one parsed set (Kubernetes rendered by kustomize, compose, the Ray
launcher, the Dockerfile, the GPU and image tables), so that checks and mutation tests work on a copy."""

from __future__ import annotations

import copy
import functools
import re
import shutil
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from pipelines.config import REPO_ROOT

INFRA = REPO_ROOT / "infra"
OVERLAYS = ("dataset-volume", "gcs-ft")
# Where image build commands are written down for operators.
BUILD_DOCS = (REPO_ROOT / "docs" / "cluster.md", INFRA / "README.md", *sorted((REPO_ROOT / "scripts").glob("*.sh")))
# Labels KubeRay puts on the pods it creates (besides the template's own).
RAY_CLUSTER_LABEL = "ray.io/cluster"


@dataclass
class Manifests:
    """Every deployment file, parsed. ``k8s`` is ``kubectl kustomize infra/k8s``; ``overlays`` the same
    for each of infra/overlays/; ``text`` holds the files read as text (Dockerfile, bootstrap, constraints)."""

    k8s: list[dict]
    overlays: dict[str, list[dict]]
    kustomization: dict
    compose: dict
    launcher: dict
    support: dict
    images: dict
    text: dict[str, str] = field(default_factory=dict)

    def copy(self) -> Manifests:
        return copy.deepcopy(self)

    def doc(self, kind: str, name: str, docs: list[dict] | None = None) -> dict:
        for doc in self.k8s if docs is None else docs:
            if doc["kind"] == kind and doc["metadata"]["name"] == name:
                return doc
        raise KeyError(f"{kind}/{name}")

    def sets(self) -> dict[str, list[dict]]:
        """The base and every overlay: each is checked as one deployable whole."""
        return {"infra/k8s": self.k8s} | {f"infra/overlays/{n}": docs for n, docs in self.overlays.items()}


def kustomize(directory: Path) -> list[dict]:
    """``kubectl kustomize DIR`` (kustomize built into kubectl; no cluster needed)."""
    kubectl = shutil.which("kubectl")
    if kubectl is None:
        raise RuntimeError("kubectl is needed to render infra/k8s with kustomize (kubectl kustomize); install it")
    out = subprocess.run([kubectl, "kustomize", str(directory)], capture_output=True, text=True, timeout=60)
    if out.returncode != 0:
        raise RuntimeError(f"kubectl kustomize {directory}: {out.stderr.strip()}")
    return [d for d in yaml.safe_load_all(out.stdout) if d is not None]


def _yaml(path: Path):
    return yaml.safe_load(path.read_text())


@functools.lru_cache(maxsize=1)
def _load() -> Manifests:
    return Manifests(
        k8s=kustomize(INFRA / "k8s"),
        overlays={name: kustomize(INFRA / "overlays" / name) for name in OVERLAYS},
        kustomization=_yaml(INFRA / "k8s" / "kustomization.yaml"),
        compose=_yaml(INFRA / "compose" / "docker-compose.yaml"),
        launcher=_yaml(INFRA / "aws" / "ray-cluster.yaml"),
        support=_yaml(INFRA / "gpu-support.yaml"),
        images=_yaml(INFRA / "images.yaml"),
        text={"Dockerfile": (INFRA / "docker" / "Dockerfile").read_text(),
              "bootstrap.sh": (REPO_ROOT / "scripts" / "bootstrap.sh").read_text(),
              "constraints.txt": (REPO_ROOT / "constraints.txt").read_text(),
              "namespace.yaml": (INFRA / "k8s" / "namespace.yaml").read_text(),
              "ray-cluster.yaml": (INFRA / "aws" / "ray-cluster.yaml").read_text(),
              **{str(p.relative_to(REPO_ROOT)): p.read_text() for p in BUILD_DOCS}},
    )


def load() -> Manifests:
    """A fresh copy of the parsed files (rendered once per test session)."""
    return _load().copy()


@dataclass
class Pod:
    """One pod template: where it is, its labels as running (KubeRay's included) and its spec."""

    where: str
    role: str  # ray-head, ray-worker, submitter, or the workload's kind
    labels: dict
    annotations: dict
    spec: dict
    group: dict | None = None  # the KubeRay group spec (head or worker group)


def pods(docs: list[dict]) -> list[Pod]:
    out = []
    for doc in docs:
        kind, name = doc["kind"], doc["metadata"]["name"]
        spec = doc.get("spec", {})
        if kind == "RayCluster":
            head = spec.get("headGroupSpec", {})
            out.append(_ray_pod(f"RayCluster/{name}.headGroupSpec", "ray-head", name, head, {"ray.io/node-type": "head"}))
            for i, group in enumerate(spec.get("workerGroupSpecs", [])):
                out.append(_ray_pod(f"RayCluster/{name}.workerGroupSpecs[{i}]", "ray-worker", name, group,
                                    {"ray.io/node-type": "worker", "ray.io/group": str(group.get("groupName"))}))
        elif kind == "RayJob" and "submitterPodTemplate" in spec:
            template = spec["submitterPodTemplate"]
            out.append(Pod(f"RayJob/{name}.submitterPodTemplate", "submitter", _meta(template, "labels"),
                           _meta(template, "annotations"), template.get("spec", {})))
        elif kind in ("Deployment", "Job") and "template" in spec:
            template = spec["template"]
            out.append(Pod(f"{kind}/{name}.template", kind, _meta(template, "labels"),
                           _meta(template, "annotations"), template.get("spec", {})))
    return out


def _meta(template: dict, key: str) -> dict:
    return dict((template.get("metadata") or {}).get(key) or {})


def _ray_pod(where: str, role: str, cluster: str, group: dict, extra: dict) -> Pod:
    template = group.get("template", {})
    labels = _meta(template, "labels") | {RAY_CLUSTER_LABEL: cluster} | extra
    return Pod(where, role, labels, _meta(template, "annotations"), template.get("spec", {}), group)


UNITS = {"": 1, "k": 1e3, "M": 1e6, "G": 1e9, "T": 1e12, "Ki": 2**10, "Mi": 2**20, "Gi": 2**30, "Ti": 2**40, "m": 1e-3}


def quantity(value) -> float:
    """A Kubernetes quantity (``"4"``, ``500m``, ``28Gi``) as a number; ValueError names a bad one."""
    match = re.fullmatch(r"([0-9.]+)(Ki|Mi|Gi|Ti|k|M|G|T|m)?", str(value))
    if not match:
        raise ValueError(f"not a Kubernetes quantity: {value!r}")
    return float(match.group(1)) * UNITS[match.group(2) or ""]


def docker_size(value: str) -> float:
    """A docker size (``11g``, ``4gb``, ``512m``) in bytes (powers of 1024, as docker reads them)."""
    match = re.fullmatch(r"([0-9.]+)\s*([kmgt]?)b?", str(value).lower())
    if not match:
        raise ValueError(f"not a docker size: {value!r}")
    return float(match.group(1)) * 1024 ** " kmgt".index(match.group(2) or " ")
