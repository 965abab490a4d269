"""The orchestration at the paper's unit counts, measured: map + generate of N units on a loopback cluster.

    .venv/bin/python benchmarks/scale.py [--points 100,300,920] [--only N] [--work DIR] [--cpus 1]
    taskset -c 1 nice -n 19 .venv/bin/python benchmarks/scale.py --only 920   # one point, one core

For each point N (map units; N/2 tiny synthetic scenes, so ~N generate units too): a world of N/2 scenes
(4 frames per scan at 64x80, mapping 2 iterations: each unit's work small, the orchestration real) is
rendered and uploaded to SeaweedFS S3 on 127.0.0.1; a 3-node Ray cluster runs on loopback (a head
with no CPUs on 127.0.0.2, two worker nodes of ``--cpus`` CPUs on 127.0.0.3/.4); MLflow is a server on
SQLite, as on a cluster. ``marepo run --stages map,generate`` (train is left out: it is one Ray Train
job whatever N, not a per-unit cost) runs as a separate driver process (:mod:`benchmarks.scale_probe`),
then the same command again (the complete rerun: nothing to do), ``marepo status`` and ``marepo verify``.
Storage requests are counted twice: in the driver by a botocore hook on its real boto3 client, and for
every process (driver, Ray workers, Arrow's S3 reads, status, verify) by a counting proxy
(:class:`benchmarks.latency_proxy.LatencyProxy`, no delay) that all of them use as their endpoint.

Per point it reports (docs/benchmarks/scale.md defines each column): the driver's overhead per unit (its
wall time minus the units' own compute, from their markers, over the worker slots), the driver's CPU
per unit, requests per unit by kind, the driver's peak RSS, planning time, the rerun's time and
requests per unit, status and verify times, and the MLflow rows written. It fits each against N, says
whether the growth is linear, checks the targets at the largest N, prints a table and writes
``bench_out/scale.json``, ``bench_out/scale.md`` (the table for the docs) and ``bench_out/scale.png``.

Resumable: each point lives in ``--work``/n<N>/ (world, SeaweedFS data, MLflow store, ``state.json``
with its phases); a finished point is read back from its ``point.json``. A point whose first pass was
interrupted continues with the pipeline's own resume, and its first-pass figures are then marked
resumed: shown, but left out of the fits and targets. ``--restart N`` measures that point's first pass
again in a fresh run folder (same world and services).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import sqlite3
import subprocess
import sys
import tempfile
import time
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

# Run as a script (python benchmarks/X.py), the repository root is not on the path for `benchmarks.`.
if str(Path(__file__).resolve().parents[1]) not in sys.path:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.latency_proxy import KINDS, LatencyProxy  # noqa: E402
from marepo.config import to_dict  # noqa: E402
from orchestration.services import MlflowServer, RayHead, RayWorkerNode, SeaweedS3Server, venv_bin  # noqa: E402
from pipelines.config import load_config  # noqa: E402
from pipelines.store.storage import Storage  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
POINTS = (100, 300, 920)
BUCKET = "marepo"
HEAD_IP, WORKER_IPS = "127.0.0.2", ("127.0.0.3", "127.0.0.4")
STAGES = ("map", "generate")
# The demo's per-unit compute on machine A (AMD EPYC, AVX2), BENCHMARKS.md's demo row of 2026-12-23:
# map 415.9 s for 11 heads and generate 90.8 s for 10 units, on 2 cores (2 slots): stage wall x 2 / units.
DEMO_UNIT_COMPUTE_S = {"map": 415.9 * 2 / 11, "generate": 90.8 * 2 / 10}
OVERHEAD_SHARE = 0.05
RERUN_REQUESTS_PER_UNIT = 2.0
STATUS_S = 10.0
RSS_MB_PER_100_UNITS = 1.0
LINEAR_RATIO = 1.5  # per-unit value at the largest N over the smallest: above it, growth is not linear

# The demo preset shrunk to tiny units: sizes only (as the tests' tiny world), and no held-out scene
# (finetune and evaluate do not run).
TINY = {
    "synth": {"frames_per_scan": 4, "width": 64, "height": 80},
    "preprocess": {"short_side": 64},
    "mapping": {"buffer_size": 1024, "batch_size": 512, "epochs": 1, "head_formulation": "flat"},
    "head": {"width": 64},
    "ransac": {"hypotheses": 16},
    "generate": {"variants": 1, "crop_height": 64, "crop_width": 80},
    "regressor": {"init": ""},
    "train": {"val_scenes": []},
    "map": {"num_cpus": 1},
}


# --- the point's config and services ------------------------------------------------------------------

def run_name(n: int, restart: int) -> str:
    return f"scale-{n}" + (f"-r{restart}" if restart else "")


def write_config(folder: Path, n: int, name: str) -> Path:
    """The point's preset (``base: demo`` with :data:`TINY`), validated by the project's loader; its
    resolved form is saved beside it (``resolved_config.yaml``)."""
    preset = {"base": "demo", **TINY,
              "synth": {**TINY["synth"], "scenes": n // 2},
              "run": {"name": name, "dataset": f"s3://{BUCKET}/data", "storage": f"s3://{BUCKET}/runs",
                      "eval_scenes": [], "train_scenes": []},
              "mlflow": {"experiment": "marepo-scale-bench"}}
    path = folder / "scale.yaml"
    path.write_text(yaml.safe_dump(preset, sort_keys=False))
    (folder / "resolved_config.yaml").write_text(yaml.safe_dump(to_dict(load_config(str(path))), sort_keys=False))
    return path


@dataclass
class Services:
    """What one invocation starts for a point: SeaweedFS (data kept in the point's folder), the counting
    proxy in front of it, MLflow (SQLite in the point's folder) and the 3-node Ray cluster."""

    s3: SeaweedS3Server
    proxy: LatencyProxy
    mlflow: MlflowServer
    head: RayHead

    def direct_env(self) -> dict[str, str]:
        """S3 settings straight to SeaweedFS: for set-up and this process's own reads (not counted)."""
        return self.s3.env()

    def run_env(self) -> dict[str, str]:
        """The environment of the measured commands: every S3 request through the proxy."""
        env = {**os.environ, **self.s3.env(), "AWS_ENDPOINT_URL": self.proxy.url,
               "RAY_AUTH_TOKEN_PATH": str(self.head.auth_token_path), "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "1",
               "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")]))}
        env.pop("RAY_ADDRESS", None)
        return env


def start_services(stack: ExitStack, folder: Path, cpus: int) -> Services:
    s3 = stack.enter_context(SeaweedS3Server(folder / "s3", bucket=BUCKET))
    proxy = stack.enter_context(LatencyProxy("127.0.0.1", s3.port, delay_s=0.0))
    mlflow = stack.enter_context(MlflowServer(f"sqlite:///{folder / 'mlflow' / 'mlflow.db'}",
                                              str(folder / "mlflow" / "artifacts")))
    # Ray puts unix sockets under its temp dir: a short one, outside the work folder. The nodes' own
    # environment has the S3 settings (as on a cluster), through the proxy.
    temp = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="mrs-")))
    head = stack.enter_context(RayHead(temp / "h", num_cpus=0, node_ip=HEAD_IP, extra_args=["--num-gpus=0"],
                                       extra_env={**s3.env(), "AWS_ENDPOINT_URL": proxy.url}))
    for ip in WORKER_IPS:
        stack.enter_context(RayWorkerNode(head, ip, num_cpus=cpus, extra_args=["--num-gpus=0"]))
    return Services(s3, proxy, mlflow, head)


@contextmanager
def environ(values: dict[str, str]):
    """``os.environ`` with ``values`` for the block (this process's own S3 reads), then as it was."""
    saved = {name: os.environ.get(name) for name in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


# --- measured commands ----------------------------------------------------------------------------------

def marepo(args: list[str], env: dict[str, str]) -> None:
    """A ``marepo`` command that is set-up, not measured (render, upload); its failure stops the benchmark."""
    proc = subprocess.run([venv_bin("marepo"), *args], env=env, cwd=REPO, capture_output=True, text=True)
    if proc.returncode != 0:
        sys.exit(f"marepo {' '.join(args)} failed (rc {proc.returncode}):\n"
                 f"{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")


def probe(args: list[str], services: Services, out: Path) -> dict:
    """``args`` run by :mod:`benchmarks.scale_probe` in its own process, with the proxy's count of every
    process's requests during it (``all_requests``) added to its record."""
    services.proxy.reset()
    log_path = out.with_suffix(".log")
    with open(log_path, "w") as log_file:
        code = subprocess.run([sys.executable, "-m", "benchmarks.scale_probe", str(out), *args], cwd=REPO,
                              env=services.run_env(), stdout=log_file, stderr=subprocess.STDOUT).returncode
    if code != 0 or not out.exists():
        tail = "\n".join(log_path.read_text(errors="replace").splitlines()[-40:])
        sys.exit(f"{' '.join(args)} failed (rc {code}), log {log_path}:\n{tail}")
    record = json.loads(out.read_text())
    record["all_requests"] = services.proxy.snapshot()
    record["load_avg"] = os.getloadavg()  # the machine is shared: its load beside each measured command
    return record


def unit_compute(storage) -> dict[str, dict]:
    """Per stage: the units' count and their own seconds summed (``timings.seconds`` of each marker)."""
    out = {}
    for stage in STAGES:
        keys = storage.list(f"_markers/{stage}/")
        out[stage] = {"units": len(keys), "seconds": sum(storage.read_json(k)["timings"]["seconds"] for k in keys)}
    return out


MLFLOW_TABLES = ("runs", "params", "tags", "metrics", "latest_metrics")


def mlflow_rows(db: Path) -> dict[str, int]:
    with sqlite3.connect(f"file:{db}?mode=ro", uri=True) as conn:
        return {table: conn.execute(f"SELECT COUNT(*) FROM {table}").fetchone()[0] for table in MLFLOW_TABLES}


# --- one point, in phases -----------------------------------------------------------------------------

class PointState:
    """``state.json`` of a point: its run index and each phase's status (``started`` / ``done``), result,
    wall seconds and how many invocations found it started but not done (``interrupted``)."""

    def __init__(self, path: Path):
        self.path = path
        self.data = json.loads(path.read_text()) if path.exists() else {"restart": 0, "phases": {}}

    def save(self) -> None:
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.data, indent=2))
        tmp.replace(self.path)

    def restart(self) -> None:
        """A fresh run folder for the measured phases; the world and its upload stay."""
        self.data["restart"] += 1
        self.data["phases"] = {k: v for k, v in self.data["phases"].items() if k in ("world", "upload")}
        self.save()

    def phase(self, name: str, fn):
        """``fn()``'s result, run once: a done phase is read back; a started one is run again and counted
        as interrupted."""
        entry = self.data["phases"].setdefault(name, {"status": "new", "interrupted": 0})
        if entry["status"] == "done":
            return entry["result"]
        if entry["status"] == "started":
            entry["interrupted"] += 1
        entry["status"] = "started"
        self.save()
        t0 = time.monotonic()
        entry["result"] = fn()
        entry["status"], entry["seconds"] = "done", time.monotonic() - t0
        self.save()
        return entry["result"]

    def interrupted(self, name: str) -> int:
        return self.data["phases"].get(name, {}).get("interrupted", 0)


def measure_point(n: int, work: Path, cpus: int, restart: bool = False) -> dict:
    """The point's record: read back from ``point.json`` when finished, else measured (continuing
    whatever phases an earlier invocation finished)."""
    folder = work / f"n{n}"
    done = folder / "point.json"
    if done.exists() and not restart:
        return json.loads(done.read_text())
    folder.mkdir(parents=True, exist_ok=True)
    state = PointState(folder / "state.json")
    if restart:
        done.unlink(missing_ok=True)
        state.restart()
    name = run_name(n, state.data["restart"])
    config = str(write_config(folder, n, name))
    world = folder / "world"
    workers = str(len(os.sched_getaffinity(0)))
    state.phase("world", lambda: marepo(["synth", config, "--set", f"run.dataset={world}", "--workers", workers],
                                        dict(os.environ)))
    with ExitStack() as stack:
        services = start_services(stack, folder, cpus)
        state.phase("upload", lambda: marepo(["datasets", "upload", str(world), f"s3://{BUCKET}/data", "--quiet"],
                                             {**os.environ, **services.direct_env()}))
        run = ["run", config, "--stages", ",".join(STAGES), "--storage", f"s3://{BUCKET}/runs",
               "--mlflow-uri", services.mlflow.tracking_uri, "--ray-address", services.head.address]
        db = folder / "mlflow" / "mlflow.db"
        storage = Storage.from_uri(f"s3://{BUCKET}/runs").child(name)

        def first_pass() -> dict:
            before = mlflow_rows(db)
            record = probe(run, services, folder / "first.json")
            with environ(services.direct_env()):
                units = unit_compute(storage)
            return {**record, "units": units, "mlflow_before": before, "mlflow_after": mlflow_rows(db)}

        def rerun() -> dict:
            before = mlflow_rows(db)
            return {**probe(run, services, folder / "rerun.json"), "mlflow_before": before,
                    "mlflow_after": mlflow_rows(db)}

        first = state.phase("first", first_pass)
        again = state.phase("rerun", rerun)
        status = state.phase("status", lambda: probe(["status", config, "--storage", f"s3://{BUCKET}/runs"],
                                                     services, folder / "status.json"))
        verified = state.phase("verify", lambda: probe(["verify", f"s3://{BUCKET}/runs/{name}", "--mlflow-uri",
                                                        services.mlflow.tracking_uri], services,
                                                       folder / "verify.json"))
    point = point_record(n, cpus, first, again, status, verified, resumed=state.interrupted("first"))
    point["phase_s"] = {phase: entry.get("seconds") for phase, entry in state.data["phases"].items()}
    point["config"] = yaml.safe_load((folder / "resolved_config.yaml").read_text())
    done.write_text(json.dumps(point, indent=2))
    return point


def per_unit_requests(counts: dict[str, int], units: int) -> dict[str, float]:
    return {kind: counts.get(kind, 0) / units for kind in KINDS if counts.get(kind)} | \
        {"total": sum(counts.values()) / units}


def point_record(n: int, cpus: int, first: dict, rerun: dict, status: dict, verify: dict, resumed: int) -> dict:
    """The figures of one point from its phases' records (docs/benchmarks/scale.md defines each)."""
    units = first["units"]
    total_units = sum(u["units"] for u in units.values())
    slots = cpus * len(WORKER_IPS)
    compute_s = sum(u["seconds"] for u in units.values())
    overhead_s = first["wall_s"] - compute_s / slots
    stages = {}
    for stage in STAGES:
        timing = first["stages"].get(stage, {})
        count = max(units[stage]["units"], 1)
        stages[stage] = {"units": units[stage]["units"], "wall_s": timing.get("seconds"),
                         "planning_s": timing.get("planning_s"), "unit_compute_s": units[stage]["seconds"],
                         "overhead_s_per_unit": (timing.get("seconds", 0) - units[stage]["seconds"] / slots) / count}
    rows = {t: first["mlflow_after"][t] - first["mlflow_before"][t] for t in MLFLOW_TABLES}
    rerun_rows = {t: rerun["mlflow_after"][t] - rerun["mlflow_before"][t] for t in MLFLOW_TABLES}
    return {
        "n": n, "scenes": n // 2, "units": total_units, "slots": slots, "first_pass_resumed": resumed,
        "first_wall_s": first["wall_s"], "unit_compute_s": compute_s,
        "overhead_s_per_unit": overhead_s / total_units, "driver_cpu_s_per_unit": first["cpu_s"] / total_units,
        "planning_s": sum(s["planning_s"] or 0 for s in stages.values()), "stages": stages,
        "driver_peak_rss_mb": first["peak_rss_mb"],
        "driver_requests_per_unit": per_unit_requests(first["requests"], total_units),
        "all_requests_per_unit": per_unit_requests(first["all_requests"]["kinds"], total_units),
        "rerun_s": rerun["wall_s"], "rerun_peak_rss_mb": rerun["peak_rss_mb"],
        "rerun_driver_requests_per_unit": per_unit_requests(rerun["requests"], total_units),
        "rerun_all_requests_per_unit": per_unit_requests(rerun["all_requests"]["kinds"], total_units),
        "status_s": status["wall_s"], "status_requests": sum(status["all_requests"]["kinds"].values()),
        "verify_s": verify["wall_s"], "verify_requests": sum(verify["all_requests"]["kinds"].values()),
        "mlflow_rows": rows, "mlflow_rows_total": sum(rows.values()),
        "rerun_mlflow_rows_total": sum(rerun_rows.values()),
        "load_avg": {name: r.get("load_avg") for name, r in
                     (("first", first), ("rerun", rerun), ("status", status), ("verify", verify))},
    }


# --- fits, targets, report ----------------------------------------------------------------------------

def fit(ns: list[float], ys: list[float]) -> dict:
    """Least squares ``y = a + b N`` over the points, its R^2, and the per-N ratio: ``(y/N)`` at the
    largest N over the smallest. ``linear`` when that ratio is at most :data:`LINEAR_RATIO` (a term
    growing faster than N would raise the per-N value with N)."""
    x, y = np.asarray(ns, float), np.asarray(ys, float)
    if len(x) < 2:
        return {"slope": None, "intercept": None, "r2": None, "per_n_ratio": None, "linear": None}
    slope, intercept = np.polyfit(x, y, 1)
    residual = float(((y - (intercept + slope * x)) ** 2).sum())
    spread = float(((y - y.mean()) ** 2).sum())
    lo, hi = int(x.argmin()), int(x.argmax())
    ratio = (y[hi] / x[hi]) / (y[lo] / x[lo]) if y[lo] else None
    return {"slope": float(slope), "intercept": float(intercept), "r2": 1 - residual / spread if spread else 1.0,
            "per_n_ratio": None if ratio is None else float(ratio),
            "linear": None if ratio is None else bool(ratio <= LINEAR_RATIO)}


# Totals fitted against N: name -> the total of a point (per-unit figures times the point's units).
FITTED = {
    "driver overhead s": lambda p: p["overhead_s_per_unit"] * p["units"],
    "driver CPU s": lambda p: p["driver_cpu_s_per_unit"] * p["units"],
    "planning s": lambda p: p["planning_s"],
    "requests (all)": lambda p: p["all_requests_per_unit"]["total"] * p["units"],
    "requests (driver)": lambda p: p["driver_requests_per_unit"]["total"] * p["units"],
    "driver peak RSS MB": lambda p: p["driver_peak_rss_mb"],
    "rerun s": lambda p: p["rerun_s"],
    "rerun requests (all)": lambda p: p["rerun_all_requests_per_unit"]["total"] * p["units"],
    "status s": lambda p: p["status_s"],
    "verify s": lambda p: p["verify_s"],
    "MLflow rows": lambda p: p["mlflow_rows_total"],
}
# The figures that come from the first pass: a resumed one is left out of their fits.
FIRST_PASS = {"driver overhead s", "driver CPU s", "planning s", "requests (all)", "requests (driver)",
              "driver peak RSS MB", "MLflow rows"}


def fits(points: list[dict]) -> dict[str, dict]:
    out = {}
    for name, value in FITTED.items():
        usable = [p for p in points if not (name in FIRST_PASS and p["first_pass_resumed"])]
        out[name] = fit([p["n"] for p in usable], [value(p) for p in usable])
    return out


def targets(points: list[dict], fitted: dict[str, dict]) -> list[dict]:
    """The issue's targets at the largest clean point (None: not measured)."""
    clean = [p for p in points if not p["first_pass_resumed"]]
    top = max(clean, key=lambda p: p["n"]) if clean else None
    largest = max(points, key=lambda p: p["n"]) if points else None
    demo = DEMO_UNIT_COMPUTE_S

    def row(what, value, limit, met):
        return {"target": what, "value": value, "limit": limit, "met": met}

    out = []
    for stage in STAGES:
        value = top["stages"][stage]["overhead_s_per_unit"] if top else None
        limit = OVERHEAD_SHARE * demo[stage]
        out.append(row(f"{stage}: driver overhead per unit <= 5 % of the demo's {demo[stage]:.1f} s", value, limit,
                       None if value is None else value <= limit))
    rerun = largest["rerun_all_requests_per_unit"]["total"] if largest else None
    out.append(row("complete rerun: storage requests per unit (all processes)", rerun, RERUN_REQUESTS_PER_UNIT,
                   None if rerun is None else rerun <= RERUN_REQUESTS_PER_UNIT))
    status = largest["status_s"] if largest else None
    out.append(row("marepo status seconds", status, STATUS_S, None if status is None else status <= STATUS_S))
    rss = fitted["driver peak RSS MB"]["slope"]
    rss = None if rss is None else rss * 100
    out.append(row("driver RSS growth, MB per 100 units (slope)", rss, RSS_MB_PER_100_UNITS,
                   None if rss is None else rss <= RSS_MB_PER_100_UNITS))
    cpu = fitted["driver CPU s"]
    out.append(row(f"scheduling loop O(U): driver CPU per unit, largest N over smallest <= {LINEAR_RATIO}",
                   cpu["per_n_ratio"], LINEAR_RATIO, cpu["linear"]))
    return out


COLUMNS = [  # (header, value of a point)
    ("N", lambda p: f"{p['n']}"), ("units", lambda p: f"{p['units']}"),
    ("first pass s", lambda p: f"{p['first_wall_s']:.0f}" + (" (resumed)" if p["first_pass_resumed"] else "")),
    ("overhead s/unit", lambda p: f"{p['overhead_s_per_unit']:.3f}"),
    ("driver CPU s/unit", lambda p: f"{p['driver_cpu_s_per_unit']:.3f}"),
    ("planning s", lambda p: f"{p['planning_s']:.1f}"),
    ("req/unit all (L/G/H/P/D)", lambda p: _kinds(p["all_requests_per_unit"])),
    ("req/unit driver", lambda p: _kinds(p["driver_requests_per_unit"])),
    ("peak RSS MB", lambda p: f"{p['driver_peak_rss_mb']:.0f}"),
    ("rerun s", lambda p: f"{p['rerun_s']:.1f}"),
    ("rerun req/unit", lambda p: f"{p['rerun_all_requests_per_unit']['total']:.2f}"),
    ("status s", lambda p: f"{p['status_s']:.1f}"), ("verify s", lambda p: f"{p['verify_s']:.1f}"),
    ("MLflow rows", lambda p: f"{p['mlflow_rows_total']}"),
]


def _kinds(per_unit: dict[str, float]) -> str:
    return f"{per_unit['total']:.1f} (" + "/".join(f"{per_unit.get(k, 0):.1f}" for k in KINDS[:5]) + ")"


def _number(value) -> str:
    return "-" if value is None else f"{value:.4g}" if isinstance(value, float) else str(value)


def markdown(points: list[dict], fitted: dict[str, dict], checked: list[dict]) -> str:
    lines = ["| " + " | ".join(h for h, _ in COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    lines += ["| " + " | ".join(f(p) for _, f in COLUMNS) + " |" for p in sorted(points, key=lambda p: p["n"])]
    lines += ["", "| fitted against N | slope per map unit | intercept | R^2 | per-N ratio, largest / smallest N "
              "| linear |",
              "|---|---|---|---|---|---|"]
    lines += [f"| {name} | {_number(f['slope'])} | {_number(f['intercept'])} | {_number(f['r2'])} | "
              f"{_number(f['per_n_ratio'])} | {_number(f['linear'])} |" for name, f in fitted.items()]
    lines += ["", "| target at the largest N | measured | limit | met |", "|---|---|---|---|"]
    lines += [f"| {t['target']} | {_number(t['value'])} | {_number(t['limit'])} | "
              f"{'-' if t['met'] is None else 'met' if t['met'] else 'not met'} |" for t in checked]
    return "\n".join(lines) + "\n"


def plot(points: list[dict], path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    ns = [p["n"] for p in points]
    panels = [("driver overhead and CPU, s per unit", ["overhead_s_per_unit", "driver_cpu_s_per_unit"]),
              ("requests per unit (all processes)", ["all_requests_per_unit", "rerun_all_requests_per_unit"]),
              ("driver peak RSS, MB", ["driver_peak_rss_mb", "rerun_peak_rss_mb"]),
              ("seconds", ["planning_s", "rerun_s", "status_s", "verify_s"])]
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.4))
    for ax, (title, keys) in zip(axes, panels):
        for key in keys:
            ys = [p[key]["total"] if isinstance(p[key], dict) else p[key] for p in points]
            ax.plot(ns, ys, "o-", label=key.replace("_", " "))
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("map units N")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def cpu_model() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines() if Path("/proc/cpuinfo").exists() else []:
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--points", default=",".join(map(str, POINTS)), help="map-unit counts N (even)")
    parser.add_argument("--only", type=int, default=None, help="measure this N only (others read back if done)")
    parser.add_argument("--restart", type=int, action="append", default=[], metavar="N",
                        help="measure N's first pass again in a fresh run folder (once: a later plain call "
                             "continues it)")
    parser.add_argument("--work", type=Path, default=Path.home() / ".cache" / "marepo-bench" / "scale",
                        help="where each point's world, services' data and records live (outside the repo)")
    parser.add_argument("--cpus", type=int, default=1, help="CPUs of each of the two Ray worker nodes")
    parser.add_argument("--out", type=Path, default=REPO / "bench_out" / "scale.json")
    args = parser.parse_args()
    ns = sorted({int(x) for x in args.points.split(",") if x.strip()} | ({args.only} if args.only else set()))
    if any(n < 2 or n % 2 for n in ns):
        parser.error(f"--points/--only: each N must be an even number >= 2 (N/2 scenes), got {ns}")
    for name, value in {"MLFLOW_DISABLE_TELEMETRY": "true", "RAY_USAGE_STATS_ENABLED": "0"}.items():
        os.environ.setdefault(name, value)
    # A plain `kill PID` (SIGTERM) ends the benchmark like Ctrl-C: the measured command is stopped and the
    # services it started are shut down (they run in their own process groups), the phase left started.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    points = []
    for n in ns:
        if args.only and n != args.only and not (args.work / f"n{n}" / "point.json").exists():
            continue
        t0 = time.monotonic()
        points.append(measure_point(n, args.work, args.cpus, restart=n in args.restart))
        print(f"N={n}: {time.monotonic() - t0:.0f} s", flush=True)
    fitted = fits(points)
    checked = targets(points, fitted)
    table = markdown(points, fitted, checked)
    print(table)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    machine = f"{cpu_model()}, {len(os.sched_getaffinity(0))} of {os.cpu_count()} cores allowed"
    args.out.write_text(json.dumps({"machine": machine, "points": points, "fits": fitted, "targets": checked,
                                    "demo_unit_compute_s": DEMO_UNIT_COMPUTE_S}, indent=2))
    args.out.with_suffix(".md").write_text(table)
    if len(points) >= 2:
        plot(sorted(points, key=lambda p: p["n"]), args.out.with_suffix(".png"))


if __name__ == "__main__":
    main()
