"""Checks of the Ray side of the rendered manifests: KubeRay groups, the object store against /dev/shm,
local disk (dataset cache, Ray's spill) against ephemeral-storage, capacity type and disruption for the
long-lived pods, who may reach MLflow, the dashboard and Redis, the RayJob entrypoint as KubeRay's
submitter runs it, and that the run waits for the volume's fill."""

from __future__ import annotations

import shlex

from infra_checks_k8s import DO_NOT_DISRUPT, ON_DEMAND, SHM_USABLE, _selects
from infra_model import Pod, pods, quantity
from orchestration.cli import build_parser
from pipelines.config import load_config
from pipelines.store.dataset_cache import CACHE_ENV

# KubeRay's submitter (K8sJobMode) runs this through `/bin/sh -c`, the entrypoint pasted unquoted.
KUBERAY_SUBMIT = ("if ! ray job status --address http://{head}:8265 {job_id} >/dev/null 2>&1 ; then "
                  "ray job submit --address http://{head}:8265 --no-wait --submission-id {job_id} -- {entrypoint} ; "
                  "fi ; ray job logs --address http://{head}:8265 --follow {job_id}")
SHELL_WORDS = {"&&", "||", ";", "|", "&", ">", ">>", "<", "(", ")", "cd", "export"}
# KubeRay's Redis cleanup Job pod: built from the head's template, its node-type label set to this.
NODE_TYPE, REDIS_CLEANUP, REDIS_PORT = "ray.io/node-type", "redis-cleanup", 6379


def _ray_pods(docs: list[dict]) -> list[Pod]:
    return [p for p in pods(docs) if p.role.startswith("ray-")]


def check_groups(docs: list[dict]) -> list[str]:
    out = []
    for doc in (d for d in docs if d["kind"] == "RayCluster"):
        spec, name = doc["spec"], doc["metadata"]["name"]
        groups = spec.get("workerGroupSpecs", [])
        names = [g.get("groupName") for g in groups]
        out += [f"RayCluster/{name}: groupName {n!r} used twice" for n in set(names) if names.count(n) > 1]
        for group in groups:
            lo, hi = group.get("minReplicas", 0), group.get("maxReplicas", 2**31 - 1)
            replicas = group.get("replicas", lo)
            if all(isinstance(v, int) for v in (lo, hi, replicas)) and not lo <= replicas <= hi:
                out.append(f"RayCluster/{name}.{group.get('groupName')}: replicas {replicas} outside "
                           f"[minReplicas {lo}, maxReplicas {hi}]")
        if (spec.get("authOptions") or {}).get("mode") != "token":
            out.append(f"RayCluster/{name}: authOptions.mode is not token")
    return out


def check_object_store(docs: list[dict]) -> list[str]:
    """object-store-memory set on every group and held by /dev/shm (a memory emptyDir counts against
    the pod's memory limit, so that must hold it too)."""
    out = []
    for pod in _ray_pods(docs):
        params = pod.group.get("rayStartParams") or {}
        container = pod.spec["containers"][0]
        store = params.get("object-store-memory")
        if store is None:
            out.append(f"{pod.where}: rayStartParams has no object-store-memory (Ray would size it from the "
                       f"pod's memory, beyond /dev/shm)")
            continue
        shm = [v for v in pod.spec.get("volumes", []) if v["name"] in
               {m["name"] for m in container.get("volumeMounts", []) if m["mountPath"] == "/dev/shm"}]
        empty_dir = (shm[0].get("emptyDir") or {}) if shm else {}
        if empty_dir.get("medium") != "Memory" or "sizeLimit" not in empty_dir:
            out.append(f"{pod.where}: /dev/shm is not a memory emptyDir with a sizeLimit")
            continue
        usable = SHM_USABLE * quantity(empty_dir["sizeLimit"])
        if float(store) > usable:
            out.append(f"{pod.where}: object-store-memory {store} > {usable:.0f} bytes usable in /dev/shm "
                       f"({empty_dir['sizeLimit']}): plasma would fall back to /tmp")
        memory = quantity(((container.get("resources") or {}).get("limits") or {}).get("memory", 0))
        if quantity(empty_dir["sizeLimit"]) >= memory:
            out.append(f"{pod.where}: /dev/shm {empty_dir['sizeLimit']} is not below the memory limit")
    return out


def _gpus(pod: Pod) -> float:
    return quantity(((pod.spec["containers"][0].get("resources") or {}).get("limits") or {}).get("nvidia.com/gpu", 0))


def _requires_on_demand(pod: Pod) -> bool:
    terms = (((pod.spec.get("affinity") or {}).get("nodeAffinity") or {})
             .get("requiredDuringSchedulingIgnoredDuringExecution") or {}).get("nodeSelectorTerms") or []
    selector = pod.spec.get("nodeSelector") or {}
    if any(selector.get(k) == v for k, v in ON_DEMAND.items()):
        return True

    def on_demand(term):
        return any(e.get("key") in ON_DEMAND and e.get("operator") == "In" and e.get("values") == [ON_DEMAND[e["key"]]]
                   for e in term.get("matchExpressions", []))
    return bool(terms) and all(on_demand(t) for t in terms)


def check_long_lived(docs: list[dict]) -> list[str]:
    """The head (the driver) and the train group (the most GPUs per node): on-demand capacity, and
    never evicted voluntarily (Karpenter's do-not-disrupt, or a budget that allows no disruption)."""
    ray = _ray_pods(docs)
    workers = [p for p in ray if p.role == "ray-worker"]
    long_lived = [p for p in ray if p.role == "ray-head"] + ([max(workers, key=_gpus)] if workers else [])
    budgets = [d["spec"] for d in docs if d["kind"] == "PodDisruptionBudget"]
    out = []
    for pod in long_lived:
        if not _requires_on_demand(pod):
            out.append(f"{pod.where}: not required on on-demand capacity (spot would preempt it)")
        protected = pod.annotations.get(DO_NOT_DISRUPT) == "true" or any(
            _selects(b.get("selector", {}).get("matchLabels", {}), pod.labels) and str(b.get("maxUnavailable")) == "0"
            for b in budgets)
        if not protected:
            out.append(f"{pod.where}: neither {DO_NOT_DISRUPT} nor a PodDisruptionBudget with maxUnavailable 0")
    return out


def _admitted(policy: dict, pod_labels: dict, port: int) -> list[dict]:
    """The `from` peers of a policy's ingress rules that open ``port``; a rule with no peers admits all."""
    peers = []
    for rule in policy["spec"].get("ingress") or []:
        ports = [p.get("port") for p in rule.get("ports") or []]
        if ports and port not in ports:
            continue
        peers += rule.get("from") or [{"everyone": True}]
    return peers


def check_network_policies(docs: list[dict]) -> list[str]:
    """MLflow (port 5000) and the dashboard (8265) admit only the Ray pods, the submitter and, for the
    dashboard, the KubeRay operator."""
    policies = [d for d in docs if d["kind"] == "NetworkPolicy"]
    all_pods = pods(docs)
    allowed = [p.labels for p in all_pods if p.role in ("ray-head", "ray-worker", "submitter")]
    out = []
    targets = [(p, 8265) for p in all_pods if p.role == "ray-head"]
    targets += [(p, 5000) for p in all_pods if p.role == "Deployment" and "mlflow" in p.where]
    for pod, port in targets:
        selecting = [pol for pol in policies if _selects(pol["spec"].get("podSelector", {}).get("matchLabels", {}), pod.labels)
                     and "Ingress" in pol["spec"].get("policyTypes", ["Ingress"])]
        if not selecting:
            out.append(f"{pod.where}: no NetworkPolicy selects it: port {port} is open to every pod")
        for policy in selecting:
            for peer in _admitted(policy, pod.labels, port):
                operator = "namespaceSelector" in peer and port == 8265 and \
                    (peer["namespaceSelector"].get("matchLabels") or {}).get("kubernetes.io/metadata.name") == "kuberay-system"
                ours = "podSelector" in peer and "namespaceSelector" not in peer and "ipBlock" not in peer and any(
                    _selects(peer["podSelector"].get("matchLabels", {}), labels) for labels in allowed)
                if not (ours or operator):
                    out.append(f"NetworkPolicy/{policy['metadata']['name']}: admits {peer} to {pod.where}:{port}")
    return out


def entrypoint_argv(job: dict) -> list[str]:
    """The words the shell passes to `ray job submit ... --` when KubeRay's submitter runs the RayJob."""
    head = f"{job['spec']['clusterSelector']['ray.io/cluster']}-head-svc"
    command = KUBERAY_SUBMIT.format(head=head, job_id=job["metadata"]["name"], entrypoint=job["spec"]["entrypoint"])
    lexer = shlex.shlex(command, posix=True, punctuation_chars=True)
    lexer.whitespace_split = True
    words = list(lexer)
    start = words.index("--") + 1
    return words[start:words.index(";", start)] if ";" in words[start:] else words[start:]


def check_entrypoint(docs: list[dict]) -> list[str]:
    """The whole entrypoint reaches `marepo` unchanged (no word the shell would take) and parses with
    the real CLI as `marepo run`."""
    out = []
    for job in (d for d in docs if d["kind"] == "RayJob"):
        text = job["spec"].get("entrypoint", "")
        where = f"RayJob/{job['metadata']['name']}.entrypoint"
        if any(c in text for c in "$`\\\"'*?~#"):
            out.append(f"{where}: shell syntax in {text!r} (KubeRay pastes it unquoted into `sh -c`)")
            continue
        argv = entrypoint_argv(job)
        if argv != text.split() or SHELL_WORDS & set(argv):
            out.append(f"{where}: the submitter's shell runs {argv}, not the entrypoint {text.split()}")
            continue
        if argv[:2] != ["marepo", "run"]:
            out.append(f"{where}: {argv[:2]} is not `marepo run`")
            continue
        try:
            args = build_parser().parse_args(argv[1:])
        except SystemExit:
            out.append(f"{where}: `marepo` rejects the arguments {argv[1:]}")
            continue
        if not str(args.storage or "").startswith("s3://"):
            out.append(f"{where}: --storage {args.storage!r} is not on the object store")
    return out


def _run_config(docs: list[dict]):
    """The config the RayJob's entrypoint runs (its preset with its --set items), or None."""
    for job in (d for d in docs if d["kind"] == "RayJob"):
        try:
            args = build_parser().parse_args(entrypoint_argv(job)[1:])
            return load_config(args.config, args.overrides)
        except (SystemExit, ValueError):
            return None  # reported by check_entrypoint
    return None


def _disk_volumes(pod: Pod, container: dict) -> dict[str, tuple[dict, float]]:
    """mount path -> (volume, sizeLimit bytes or 0) of the container's disk emptyDirs."""
    volumes = {v["name"]: v for v in pod.spec.get("volumes", [])}
    out = {}
    for mount in container.get("volumeMounts", []):
        empty_dir = (volumes.get(mount["name"]) or {}).get("emptyDir")
        if empty_dir is not None and empty_dir.get("medium") != "Memory":
            out[mount["mountPath"]] = (volumes[mount["name"]], quantity(empty_dir.get("sizeLimit", 0)))
    return out


def check_local_disk(docs: list[dict]) -> list[str]:
    """Every Ray pod writes only to disk emptyDirs with a sizeLimit (the dataset cache, which holds
    run.dataset_cache_gb; Ray's /tmp/ray, as the ray-logs volume KubeRay shares with its autoscaler) and
    requests the ephemeral-storage they add up to, so kubelet's DiskPressure eviction never picks it."""
    cfg = _run_config(docs)
    cache_bytes = (cfg.run.dataset_cache_gb if cfg else 0) * 1e9
    out = []
    for pod in _ray_pods(docs):
        container = pod.spec["containers"][0]
        disks = _disk_volumes(pod, container)
        env = {e["name"]: e.get("value", "") for e in container.get("env", [])}
        cache = env.get(CACHE_ENV, "")
        cache_mount = next((p for p in disks if cache == p or cache.startswith(p.rstrip("/") + "/")), None)
        if cache_mount is None:
            out.append(f"{pod.where}: {CACHE_ENV} {cache or '(unset: ~/.cache)'} is not on a disk emptyDir: "
                       f"the dataset cache would fill the container's layer")
        elif disks[cache_mount][1] < cache_bytes:
            out.append(f"{pod.where}: the dataset cache volume's sizeLimit {disks[cache_mount][1]:.3g} < "
                       f"run.dataset_cache_gb ({cache_bytes:.3g} bytes)")
        logs = disks.get("/tmp/ray")
        if logs is None or logs[0]["name"] != "ray-logs":
            out.append(f"{pod.where}: /tmp/ray (Ray's logs and spilled objects) is not the disk emptyDir "
                       f"'ray-logs' (KubeRay's shared log volume)")
        unbounded = [p for p, (_, size) in disks.items() if not size]
        out += [f"{pod.where}: emptyDir at {p} has no sizeLimit" for p in unbounded]
        requested = quantity(((container.get("resources") or {}).get("requests") or {}).get("ephemeral-storage", 0))
        needed = sum(size for _, size in disks.values())
        if requested < needed or not requested:
            out.append(f"{pod.where}: requests ephemeral-storage {requested:.3g} < its disk emptyDirs' "
                       f"{needed:.3g} bytes")
    return out


def check_redis_policy(docs: list[dict]) -> list[str]:
    """Redis (GCS fault tolerance) admits the head and KubeRay's Redis cleanup Job pod (the head's
    template labelled ray.io/node-type: redis-cleanup), and no one else."""
    heads = [p for p in pods(docs) if p.role == "ray-head"]
    redis = [p for p in pods(docs) if p.role == "Deployment" and "redis" in p.where]
    if not heads or not redis:
        return []
    wanted = {"head": heads[0].labels, "the Redis cleanup Job": heads[0].labels | {NODE_TYPE: REDIS_CLEANUP}}
    others = [p.labels for p in pods(docs) if p.role != "ray-head"]  # the workers, the submitter, ...
    policies = [d for d in docs if d["kind"] == "NetworkPolicy"]
    out = []
    for pod in redis:
        selecting = [pol for pol in policies
                     if _selects(pol["spec"].get("podSelector", {}).get("matchLabels", {}), pod.labels)]
        peers = [peer for pol in selecting for peer in _admitted(pol, pod.labels, REDIS_PORT)]
        if not selecting:
            out.append(f"{pod.where}: no NetworkPolicy selects it: Redis is open to every pod")
            continue
        for what, labels in wanted.items():
            if not any(_selects((p.get("podSelector") or {}).get("matchLabels", {}), labels)
                       and "namespaceSelector" not in p for p in peers):
                out.append(f"{pod.where}:{REDIS_PORT}: the NetworkPolicy does not admit {what} ({labels})")
        out += [f"{pod.where}:{REDIS_PORT}: admits {p}" for p in peers if set(p) != {"podSelector"} or any(
            _selects(p["podSelector"].get("matchLabels", {}), other) for other in others)]
    return out


def _command(container: dict) -> str:
    """What the container runs: the script of ``sh -c SCRIPT``, else its words joined."""
    words = container.get("command", []) + container.get("args", [])
    return words[2] if words[:2] == ["sh", "-c"] and len(words) == 3 else " ".join(words)


def check_fill_before_run(docs: list[dict]) -> list[str]:
    """Where a Job fills a volume the Ray pods read, the RayJob's submitter waits (an init container
    on the same claim) for the marker that Job writes last and removes first, so the run starts only
    after the fill has completed."""
    out = []
    ray_claims = {(v.get("persistentVolumeClaim") or {}).get("claimName") for p in _ray_pods(docs)
                  for v in p.spec.get("volumes", [])} - {None}
    submitters = [p for p in pods(docs) if p.role == "submitter"]
    for fill in (p for p in pods(docs) if p.role == "Job"):
        container = fill.spec["containers"][0]
        mounts = {m["name"]: m["mountPath"] for m in container.get("volumeMounts", []) if not m.get("readOnly")}
        claims = {v["name"]: v["persistentVolumeClaim"]["claimName"] for v in fill.spec.get("volumes", [])
                  if "persistentVolumeClaim" in v and v["name"] in mounts}
        for volume, claim in claims.items():
            if claim not in ray_claims:
                continue
            steps = [s.strip() for s in _command(container).split("&&")]
            marker = steps[-1].removeprefix("touch ").strip() if steps[-1].startswith("touch ") else ""
            if not marker or steps[0] != f"rm -f {marker}":
                out.append(f"{fill.where}: fills {claim!r} but does not remove a marker first and touch it last "
                           f"(got {steps})")
                continue
            relative = marker.removeprefix(mounts[volume].rstrip("/") + "/")
            for sub in submitters:
                if not any(_waits_for(sub, init, claim, relative) for init in sub.spec.get("initContainers", [])):
                    out.append(f"{sub.where}: starts without waiting for {fill.where}'s marker {marker} "
                               f"(an init container on {claim!r} that waits for it)")
    return out


def _waits_for(pod: Pod, init: dict, claim: str, relative: str) -> bool:
    volumes = {v["name"]: (v.get("persistentVolumeClaim") or {}).get("claimName") for v in pod.spec.get("volumes", [])}
    for mount in init.get("volumeMounts", []):
        if volumes.get(mount["name"]) == claim and mount.get("readOnly"):
            path = f"{mount['mountPath'].rstrip('/')}/{relative}"
            if f"until test -f {path};" in _command(init):
                return True
    return False
