"""Every check of infra/ in one call: ``problems(manifests)`` lists what Kubernetes, KubeRay, Ray's
launcher, MLflow or the image would reject or get wrong, each naming the file or object and field."""

from __future__ import annotations

import infra_checks_files as files
import infra_checks_k8s as k8s
import infra_checks_ray as ray_checks
from infra_model import Manifests

PER_SET = (k8s.check_schemas, k8s.check_references, k8s.check_service_accounts, k8s.check_pod_security,
           k8s.check_volumes, ray_checks.check_groups, ray_checks.check_object_store, ray_checks.check_local_disk,
           ray_checks.check_long_lived, ray_checks.check_network_policies, ray_checks.check_redis_policy,
           ray_checks.check_entrypoint, ray_checks.check_fill_before_run)
GLOBAL = (files.check_launcher_schema, files.check_gpu_build, files.check_images, files.check_mlflow_hosts,
          files.check_launcher, files.check_compose, files.check_constraints, files.check_pull_secrets,
          files.check_launcher_login, files.check_build_platform)


def problems(m: Manifests) -> list[str]:
    out = []
    for where, docs in m.sets().items():
        for check in PER_SET:
            out += [f"[{where}] {p}" for p in check(docs)]
        out += [f"[{where}] {p}" for p in k8s.check_instance_fit(docs, m.support["instance_types"])]
    for check in GLOBAL:
        out += check(m)
    return list(dict.fromkeys(out))
