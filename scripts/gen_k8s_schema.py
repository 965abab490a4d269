"""Writes tests/schemas/k8s-core.json: the JSON Schema of the Kubernetes objects the manifests in
infra/k8s use, generated from the Kubernetes Python client's models (pydantic, OpenAPI of the release
named in the client). Needs the ``kubernetes`` package on PYTHONPATH (only to regenerate):

    pip install --no-deps --target /some/dir kubernetes==37.0.2
    PYTHONPATH=/some/dir python scripts/gen_k8s_schema.py

The client's ``kubernetes/__init__`` imports its API machinery (oauthlib, ...); only the models are
needed, so the two package modules are made bare before the models are imported.
"""

from __future__ import annotations

import importlib
import importlib.util
from importlib import metadata
import json
import sys
import types
from pathlib import Path

OUT = Path(__file__).resolve().parent.parent / "tests" / "schemas" / "k8s-core.json"
# kind -> model class of the client (module name is the class name in snake case).
KINDS = {
    "Namespace": "V1Namespace", "ServiceAccount": "V1ServiceAccount", "Service": "V1Service",
    "Deployment": "V1Deployment", "Job": "V1Job", "PersistentVolume": "V1PersistentVolume",
    "PersistentVolumeClaim": "V1PersistentVolumeClaim", "NetworkPolicy": "V1NetworkPolicy",
    "PodDisruptionBudget": "V1PodDisruptionBudget", "StorageClass": "V1StorageClass",
}
# Referenced by the KubeRay schema (tests/schemas/kuberay-v1.json).
EXTRA = ["V1PodTemplateSpec", "V1ObjectMeta", "V1ResourceRequirements", "V1SecurityContext",
         "V1EnvVar", "V1EnvFromSource", "V1VolumeMount", "V1EnvVarSource"]
# resource.Quantity: the client types it as a string; the API server also takes a JSON number.
QUANTITY = {("V1ResourceRequirements", "limits"), ("V1ResourceRequirements", "requests"),
            ("V1VolumeResourceRequirements", "limits"), ("V1VolumeResourceRequirements", "requests"),
            ("V1EmptyDirVolumeSource", "sizeLimit"), ("V1PersistentVolumeSpec", "capacity")}


def _bare_packages():
    spec = importlib.util.find_spec("kubernetes")
    if spec is None:
        sys.exit("kubernetes is not importable: see this script's docstring")
    root = Path(spec.submodule_search_locations[0])
    for name, path in (("kubernetes", root), ("kubernetes.client", root / "client")):
        module = types.ModuleType(name)
        module.__path__ = [str(path)]
        sys.modules[name] = module


def _model(class_name: str):
    module = importlib.import_module(f"kubernetes.client.models.{_module_name(class_name)}")
    return getattr(module, class_name)


def _module_name(class_name: str) -> str:
    models = Path(sys.modules["kubernetes.client"].__path__[0]) / "models"
    wanted = class_name.lower()
    for path in models.glob("*.py"):
        if path.stem.replace("_", "") == wanted:
            return path.stem
    raise KeyError(class_name)


def _compact(node):
    """Drops prose and defaults; ``X or null`` becomes ``X`` (an absent field is the null)."""
    if isinstance(node, dict):
        node = {k: _compact(v) for k, v in node.items() if k not in ("description", "title", "default")}
        options = node.get("anyOf")
        if options and {"type": "null"} in options:
            rest = [o for o in options if o != {"type": "null"}]
            node.pop("anyOf")
            node.update(rest[0] if len(rest) == 1 else {"anyOf": rest})
        return node
    if isinstance(node, list):
        return [_compact(v) for v in node]
    return node


def main():
    _bare_packages()
    defs: dict = {}
    for class_name in [*KINDS.values(), *EXTRA]:
        schema = _model(class_name).model_json_schema(by_alias=True, ref_template="#/$defs/{model}")
        defs.update(schema.pop("$defs", {}))
        defs[class_name] = schema
    defs = _compact(defs)
    quantity = {"anyOf": [{"type": "string"}, {"type": "number"}]}
    for name, prop in QUANTITY:
        node = defs[name]["properties"][prop]
        if node.get("type") == "object":
            node["additionalProperties"] = quantity
        else:
            defs[name]["properties"][prop] = quantity
    out = {"source": f"kubernetes Python client {metadata.version('kubernetes')} models (pydantic JSON Schema)",
           "kinds": KINDS, "$defs": dict(sorted(defs.items()))}
    OUT.write_text(json.dumps(out, indent=0, sort_keys=True) + "\n")
    print(f"{OUT}: {len(defs)} definitions")


if __name__ == "__main__":
    main()
