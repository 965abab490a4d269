"""The data x capacity study through the pipeline: what moves marepo's held-out error.

One world is rendered (``marepo synth``'s code) with enough rooms for the largest data point, mapped and
generated once by ``marepo run --stages map,generate``; every grid point (training rooms x regressor
``d_model`` x ``nlayers``) is then a training of that run folder (``train.name`` = the point's name, on
``train.scenes`` = the first N training rooms), resumable by the same command (the train stage's own
checkpoints), evaluated on the held-out rooms and a second world of its own seed (``run.eval_datasets``)
by the evaluate stage's code. A finished point is read back, not trained again.

    .venv/bin/python benchmarks/study.py [synth-bench] [--rooms 4,26,60,120]
        [--capacities 64x6,128x6,64x12,128x12,256x12] [--steps 13000] [--points NAME,...] [--cpus 1]
        [--set KEY=VALUE ...] [--storage URI] [--name RUN] [--out bench_out/study.json]

How to run it at scale, the costs measured and what it writes: docs/benchmarks/accuracy.md ("The data x
capacity study: how to run it").
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import os
import shlex
import sys
import time
from pathlib import Path

import torch
import yaml

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from benchmarks.scale import cpu_model  # noqa: E402
from marepo.datasets.synth import generate_dataset  # noqa: E402
from marepo.datasets.synth.writer import generate_scene, scene_id  # noqa: E402
from marepo.logs import setup_logging  # noqa: E402
from orchestration import tracking  # noqa: E402
from orchestration.cli import main as marepo_main  # noqa: E402
from orchestration.runtime import tracking_uri_for  # noqa: E402
from orchestration.train_runner import mlflow_record_key, run_train, training_steps_per_epoch  # noqa: E402
from pipelines.config import load_config  # noqa: E402
from pipelines.stages import evaluate, plots  # noqa: E402
from pipelines.stages.train_data import index_from_manifest  # noqa: E402
from pipelines.store.manifest import read_manifest  # noqa: E402
from pipelines.store.run_config import CONFIG_KEY  # noqa: E402
from pipelines.store.storage import Storage  # noqa: E402

log = logging.getLogger("study")

DEFAULT_ROOMS = "4,26,60,120"
DEFAULT_CAPACITIES = "64x6,128x6,64x12,128x12,256x12"
DEFAULT_STEPS = 13_000  # synth-bench's budget (100 epochs of its 26 rooms at batch 16)
STUDY_FOLDER = "study"  # in the run folder: one folder per point (result.json, wall.json, eval/)
LOSS_POINTS = 10  # the training loss at the end: the mean of the last logged points (10 steps each)


@dataclasses.dataclass(frozen=True)
class Capacity:
    """A regressor size; ``nhead`` as the paper pairs them (256/12/8: 32 channels per head), at least 4."""

    d_model: int
    nlayers: int
    nhead: int

    @property
    def label(self) -> str:
        return f"d{self.d_model}x{self.nlayers}"

    def overrides(self) -> list[str]:
        return [f"regressor.d_model={self.d_model}", f"regressor.nlayers={self.nlayers}",
                f"regressor.nhead={self.nhead}"]


def parse_rooms(text: str) -> tuple[int, ...]:
    """``"4,26"`` -> ``(4, 26)``: training-room counts of the data axis, ascending."""
    try:
        rooms = sorted({int(r) for r in text.split(",")})
    except ValueError:
        rooms = []
    if not rooms or rooms[0] < 1:
        raise argparse.ArgumentTypeError(f"--rooms: expected comma-separated counts >= 1, e.g. 4,26; got {text!r}")
    return tuple(rooms)


def parse_capacities(text: str) -> tuple[Capacity, ...]:
    """``"64x6,256x12x8"`` -> capacities ``D x L`` (nhead: ``max(4, D // 32)``) or ``D x L x H``."""
    out = []
    for item in text.split(","):
        try:
            numbers = [int(n) for n in item.lower().split("x")]
        except ValueError:
            numbers = []
        if len(numbers) not in (2, 3) or min(numbers) < 1:
            raise argparse.ArgumentTypeError(f"--capacities: {item!r}: expected DxL or DxLxH (d_model x nlayers "
                                             "[x nhead]), e.g. 64x6,256x12x8")
        d_model, nlayers = numbers[:2]
        nhead = numbers[2] if len(numbers) == 3 else max(4, d_model // 32)
        if d_model % nhead:
            raise argparse.ArgumentTypeError(f"--capacities: {item!r}: nhead {nhead} does not divide d_model {d_model}")
        out.append(Capacity(d_model, nlayers, nhead))
    return tuple(dict.fromkeys(out))


def point_name(rooms: int, capacity: Capacity, steps: int) -> str:
    """The point's training name (``train/<name>/``), e.g. ``r26-d128x6-s13000``."""
    return f"r{rooms}-{capacity.label}-s{steps}"


def _index_of(scene: str, setting: str) -> int:
    if len(scene) != 6 or scene[0] != "s" or not scene[1:].isdigit():
        raise ValueError(f"{setting}: {scene!r} is not a synthetic scene id (sNNNNN)")
    return int(scene[1:])


def world_rooms(eval_scenes: list[str], val_scenes: list[str], max_rooms: int) -> tuple[int, list[str]]:
    """The world's scene count and its training rooms in order (room i comes from (seed, i) alone, so
    a larger world holds a smaller one's rooms): every index that is neither held out (``eval_scenes``)
    nor validation (``val_scenes``), the first ``max_rooms`` of them."""
    held = {_index_of(s, "run.eval_scenes") for s in eval_scenes} | {_index_of(s, "train.val_scenes")
                                                                       for s in val_scenes}
    training = [i for i in range(max_rooms + len(held)) if i not in held][:max_rooms]
    return max([*training, *held]) + 1, [scene_id(i) for i in training]


def saved_world(run_storage, val_scenes: list[str]) -> tuple[int, list[str], list[str]] | None:
    """The world of a run folder made before (its ``config.yaml``): scene count, training rooms and its
    ``run.train_scenes`` as saved (``[]``: every scene not in ``run.eval_scenes``, as ``marepo run
    synth-bench`` makes it). A later invocation keeps it whatever its ``--rooms``, so its points share the
    folder's heads."""
    if not run_storage.exists(CONFIG_KEY):
        return None
    saved = yaml.safe_load(run_storage.read_bytes(CONFIG_KEY))
    n_scenes, listed = saved["synth"]["scenes"], saved["run"]["train_scenes"]
    held = set(saved["run"].get("eval_scenes") or [])
    scenes = listed or [scene_id(i) for i in range(n_scenes) if scene_id(i) not in held]
    return n_scenes, [s for s in scenes if s not in val_scenes], listed


def second_world_scenes(first_world_scenes: int, rooms: int) -> list[str]:
    """The second world's room ids: indices after the first world's, so ids stay unique in the run."""
    return [scene_id(first_world_scenes + k) for k in range(rooms)]


class Study:
    """The grid of one invocation: its world, the run folder, and each point's training and evaluation."""

    def __init__(self, args):
        self.args = args
        self.storage = [f"run.storage={args.storage}"] if args.storage else []
        base = load_config(args.config, self._placement() + args.overrides + self.storage)
        run_name = args.name or f"{base.run.name}-study"
        self.run_storage = Storage.from_uri(base.run.storage).child(run_name)
        saved = saved_world(self.run_storage, base.train.val_scenes)
        if saved:
            self.n_scenes, self.training_rooms, listed = saved
        else:
            self.n_scenes, self.training_rooms = world_rooms(base.run.eval_scenes, base.train.val_scenes,
                                                             max(args.rooms))
            listed = self.training_rooms + list(base.train.val_scenes)
        if max(args.rooms) > len(self.training_rooms):
            raise SystemExit(f"--rooms {max(args.rooms)}: the world of {self.run_storage.uri_of('')} has "
                             f"{len(self.training_rooms)} training rooms; run a larger one under another --name")
        self.second_seed = base.synth.seed + 1 if args.second_world_seed is None else args.second_world_seed
        self.second_path = f"{base.run.dataset}-seed{self.second_seed}"
        self.second_scenes = second_world_scenes(self.n_scenes, args.second_world_rooms)
        self.world = [f"run.name={run_name}", f"synth.scenes={self.n_scenes}",
                      *([f"run.train_scenes=[{','.join(listed)}]"] if listed else [])]
        if self.second_scenes:
            self.world.append(f"run.eval_datasets=[{{name: seed{self.second_seed}, path: '{self.second_path}', "
                              f"layout: {base.run.layout}, scenes: [{','.join(self.second_scenes)}]}}]")
        self.base = self.config([])

    def _placement(self) -> list[str]:
        """One worker per core of ``--cpus``; the user's ``--set`` come after and win (e.g. a GPU's)."""
        cpus = self.args.cpus
        return [f"ray.num_cpus={cpus}", f"train.num_workers={cpus}", "train.cpus_per_worker=1",
                "map.num_cpus=1", "generate.num_cpus=1"]

    def config(self, point: list[str]):
        overrides = self._placement() + self.args.overrides + self.world + point + self.storage
        return load_config(self.args.config, overrides)

    def pipeline_argv(self) -> list[str]:
        """``marepo run`` of the map and generate stages for every point (the world's heads and shards)."""
        sets = self._placement() + self.args.overrides + self.world + self.storage
        return ["run", self.args.config, "--stages", "map,generate", *[a for s in sets for a in ("--set", s)]]

    def render(self) -> None:
        """The world (``marepo synth``'s code; complete rooms are skipped) and the second world's rooms."""
        cfg = self.base
        generate_dataset(cfg.synth, cfg.run.layout, cfg.run.dataset, workers=self.args.cpus)
        second = dataclasses.replace(cfg.synth, seed=self.second_seed)
        for scene in self.second_scenes:
            generate_scene(second, cfg.run.layout, self.second_path, int(scene[1:]))

    def points(self) -> list[tuple[str, int, Capacity]]:
        grid = [(point_name(r, c, self.args.steps), r, c) for c in self.args.capacities for r in self.args.rooms]
        if self.args.points:
            unknown = sorted(set(self.args.points) - {name for name, _, _ in grid})
            if unknown:
                raise SystemExit(f"--points: {unknown} are not points of this grid ({[n for n, _, _ in grid]})")
            grid = [p for p in grid if p[0] in self.args.points]
        return grid

    def point_overrides(self, name: str, rooms: int, capacity: Capacity, epochs: int) -> list[str]:
        return [f"train.name={name}", f"train.scenes=[{','.join(self.training_rooms[:rooms])}]",
                *capacity.overrides(), f"regressor.optim.epochs={epochs}", "evaluate.methods=[marepo,constant]"]

    def point_command(self, name: str) -> str:
        """The command that runs (or resumes, or reads back) this one point."""
        argv = ["benchmarks/study.py", self.args.config, "--rooms", ",".join(map(str, self.args.rooms)),
                "--capacities", ",".join(f"{c.d_model}x{c.nlayers}x{c.nhead}" for c in self.args.capacities),
                "--steps", str(self.args.steps), "--cpus", str(self.args.cpus), "--points", name,
                "--second-world-rooms", str(self.args.second_world_rooms)]
        if self.args.second_world_seed is not None:
            argv += ["--second-world-seed", str(self.args.second_world_seed)]
        for flag in ("storage", "name"):
            if getattr(self.args, flag):
                argv += [f"--{flag}", getattr(self.args, flag)]
        argv += [a for s in self.args.overrides for a in ("--set", s)]
        return shlex.join(argv)

    def run_point(self, name: str, rooms: int, capacity: Capacity) -> dict:
        """Read the point back, or train (resuming) and evaluate it; returns its result."""
        folder = self.run_storage.child(f"{STUDY_FOLDER}/{name}")
        probe = self.config(self.point_overrides(name, rooms, capacity, 1))
        per_epoch = training_steps_per_epoch(probe, index_from_manifest(read_manifest(self.run_storage, "generate")))
        epochs = max(1, math.floor(self.args.steps / per_epoch + 0.5))
        overrides = self.point_overrides(name, rooms, capacity, epochs)
        if folder.exists("result.json"):
            return read_back(folder, overrides)
        cfg = self.config(overrides)
        train_s = timed(folder, "train_s", lambda: run_train(cfg, run_storage=self.run_storage))
        eval_s = timed(folder, "eval_s", lambda: evaluate.run(cfg, self.run_storage, out_storage=folder))
        report = folder.read_json(f"{evaluate.STAGE_FOLDER}/report.json")
        result = point_result(cfg, report, self.run_storage, rooms, capacity, per_epoch, overrides)
        result.update(name=name, command=self.point_command(name), train_s=train_s, eval_s=eval_s,
                      **compute_hours(cfg, train_s))
        folder.write_json("result.json", result)
        return result


def timed(folder, key: str, call) -> float:
    """Run ``call``; add its seconds to ``wall.json[key]`` even when it fails or is interrupted, so a point
    resumed over several sessions reports all of them. Returns the total so far."""
    t0 = time.monotonic()
    try:
        call()
    finally:
        wall = folder.read_json("wall.json") if folder.exists("wall.json") else {}
        wall[key] = wall.get(key, 0.0) + time.monotonic() - t0
        folder.write_json("wall.json", wall)
    return wall[key]


def read_back(folder, overrides: list[str]) -> dict:
    """A finished point's result, refused if it was made with other point settings."""
    result = folder.read_json("result.json")
    if result.get("overrides") != overrides:
        raise RuntimeError(f"{folder.uri_of('result.json')}: made with {result.get('overrides')}, this grid gives "
                           f"{overrides}; run the study under another --name, or delete that folder to redo the point")
    log.info("study: %s read back (%s)", result["name"], folder.uri_of("result.json"))
    return result


def compute_hours(cfg, train_s: float) -> dict:
    """Core-hours (every worker's CPUs) and, with ``train.use_gpu``, GPU-hours of the training."""
    tcfg = cfg.train
    return {"core_h": train_s * tcfg.num_workers * tcfg.cpus_per_worker / 3600,
            "gpu_h": train_s * tcfg.num_workers / 3600 if tcfg.use_gpu else 0.0}


def final_loss(cfg, run_storage) -> dict:
    """The training loss at the end: the mean of the last :data:`LOSS_POINTS` logged points of the total
    loss and of the final pose's translation (m) and rotation (rad) terms, from the training's MLflow run."""
    tracking_uri = tracking_uri_for(cfg, run_storage)
    run_id = run_storage.read_json(mlflow_record_key(cfg.train))["mlflow_run_id"]
    mlc = tracking.client(tracking_uri)
    keys = mlc.get_run(run_id).data.metrics
    final = max(int(k.removeprefix("train_t_")) for k in keys if k.startswith("train_t_"))
    out = {}
    for name, key in (("loss", "train_loss"), ("t_m", f"train_t_{final}"), ("r_rad", f"train_r_{final}")):
        history = sorted(mlc.get_metric_history(run_id, key), key=lambda m: m.step)[-LOSS_POINTS:]
        out[name] = sum(m.value for m in history) / len(history)
    return out


def point_result(cfg, report: dict, run_storage, rooms: int, capacity: Capacity, per_epoch: int,
                 overrides: list[str]) -> dict:
    """One point's numbers: its budget, the medians of marepo and the constant pose on each evaluation
    dataset (held-out rooms, second world), the training loss at the end and the selected checkpoint."""
    epochs = cfg.regressor.optim.epochs
    datasets = {}
    # The held-out rooms of the world first, then the second world (the report's JSON keys are sorted).
    for dataset in [Path(cfg.run.dataset).name or "dataset", *[d.name for d in cfg.run.eval_datasets]]:
        row = {m: {"median_t_m": report["methods"][m]["by_dataset"][dataset]["median_t_m"],
                   "median_r_deg": report["methods"][m]["by_dataset"][dataset]["median_r_deg"]}
               for m in ("marepo", "constant")}
        row["ratio"] = row["constant"]["median_t_m"] / row["marepo"]["median_t_m"]
        datasets[dataset] = row
    return {"rooms": rooms, "d_model": capacity.d_model, "nlayers": capacity.nlayers, "nhead": capacity.nhead,
            "epochs": epochs, "steps_per_epoch": per_epoch, "steps": epochs * per_epoch,
            "batch_size": cfg.regressor.optim.batch_size,
            "samples": epochs * per_epoch * cfg.regressor.optim.batch_size, "datasets": datasets,
            "train_loss": final_loss(cfg, run_storage), "selection": report.get("marepo_selection"),
            "overrides": overrides}


def _cm_deg(entry: dict) -> str:
    return f"{entry['median_t_m'] * 100:.1f} / {entry['median_r_deg']:.2f}"


def markdown(study: dict) -> str:
    """The table: one row per point, marepo and the constant pose per evaluation dataset."""
    points = study["points"]
    datasets = list(points[0]["datasets"]) if points else []
    head = ["point", "rooms", "d_model x nlayers (nhead)", "steps (samples)"]
    for d in datasets:
        head += [f"{d}: marepo cm / deg", f"{d}: constant", f"{d}: constant / marepo"]
    head += ["train loss (t m / r rad)", "train wall (s)", "core-h", "GPU-h"]
    lines = [f"The data x capacity study: {study['run']}, budget {study['steps']} steps per point "
             f"(rounded to whole epochs), {study['machine']}.", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for p in points:
        cells = [p["name"], str(p["rooms"]), f"{p['d_model']} x {p['nlayers']} ({p['nhead']})",
                 f"{p['steps']} ({p['samples']})"]
        for d in datasets:
            row = p["datasets"][d]
            cells += [_cm_deg(row["marepo"]), _cm_deg(row["constant"]), f"{row['ratio']:.2f}x"]
        loss = p["train_loss"]
        cells += [f"{loss['t_m']:.3f} / {loss['r_rad']:.3f}", f"{p['train_s']:.0f}", f"{p['core_h']:.3f}",
                  f"{p['gpu_h']:.3f}"]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "Commands (each runs, resumes or reads back its point):", ""]
    lines += [f"- `{study['pipeline_command']}` (the world's heads and shards, once)"]
    lines += [f"- {p['name']}: `{p['command']}`" for p in points]
    return "\n".join(lines) + "\n"


def plot_png(study: dict) -> bytes:
    """Held-out median translation vs training rooms, one line per capacity, the training loss beside it."""
    panels: dict[str, dict[str, list[tuple[float, float]]]] = {}
    references = {}
    for p in study["points"]:
        label = f"d{p['d_model']}x{p['nlayers']}"
        for dataset, row in p["datasets"].items():
            panel = f"{dataset}: median translation (m)"
            panels.setdefault(panel, {}).setdefault(label, []).append((p["rooms"], row["marepo"]["median_t_m"]))
            references[panel] = row["constant"]["median_t_m"]
        panels.setdefault("training loss, final pose t (m)", {}).setdefault(label, []).append(
            (p["rooms"], p["train_loss"]["t_m"]))
    return plots.compare_curves_png(panels, f"{study['run']}: {study['steps']} steps per point (dashed: constant pose)",
                                    references, xlabel="training rooms")


def write_outputs(study: dict, out: Path) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(study, indent=2) + "\n")
    out.with_suffix(".md").write_text(markdown(study))
    if study["points"]:
        out.with_suffix(".png").write_bytes(plot_png(study))


def parse_args(argv: list[str] | None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("config", nargs="?", default="synth-bench", help="preset name or YAML path")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="config overrides of every point (after the study's own, so they win)")
    parser.add_argument("--rooms", type=parse_rooms, default=parse_rooms(DEFAULT_ROOMS),
                        help=f"training rooms of the data axis (default {DEFAULT_ROOMS})")
    parser.add_argument("--capacities", type=parse_capacities, default=parse_capacities(DEFAULT_CAPACITIES),
                        help=f"d_model x nlayers [x nhead] of the capacity axis (default {DEFAULT_CAPACITIES})")
    parser.add_argument("--steps", type=int, default=DEFAULT_STEPS,
                        help="step budget of every point, rounded to whole epochs (same samples per point)")
    parser.add_argument("--points", type=lambda t: t.split(","), default=[], help="only these points (names)")
    parser.add_argument("--second-world-rooms", type=int, default=4,
                        help="held-out rooms of a second world (run.eval_datasets); 0 = none")
    parser.add_argument("--second-world-seed", type=int, default=None, help="its seed (default synth.seed + 1)")
    parser.add_argument("--cpus", type=int, default=1, help="cores: Ray's CPUs and the training's workers")
    parser.add_argument("--threads", type=int, default=1, help="torch threads of this driver (evaluation)")
    parser.add_argument("--nice", type=int, default=10, help="niceness of this process and the Ray it starts")
    parser.add_argument("--storage", help="root of all runs (overrides run.storage)")
    parser.add_argument("--name", help="the study's run folder (default <run.name>-study)")
    parser.add_argument("--out", default=str(REPO / "bench_out" / "study.json"))
    args = parser.parse_args(argv)
    if args.steps < 1 or args.cpus < 1 or args.second_world_rooms < 0:
        parser.error("--steps and --cpus: expected >= 1; --second-world-rooms: >= 0")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    setup_logging()
    os.nice(args.nice)
    torch.set_num_threads(args.threads)
    study = Study(args)
    grid = study.points()
    pipeline_command = shlex.join(["marepo", *study.pipeline_argv()])
    if not all(study.run_storage.exists(f"{STUDY_FOLDER}/{name}/result.json") for name, _, _ in grid):
        study.render()
        log.info("study: %s", pipeline_command)
        if marepo_main(study.pipeline_argv()) != 0:
            print("error: map/generate did not complete; rerun the same command to continue", file=sys.stderr)
            return 1
    results = [study.run_point(*point) for point in grid]
    report = {"run": study.run_storage.uri_of(""), "steps": args.steps, "rooms": list(args.rooms),
              "capacities": [dataclasses.asdict(c) for c in args.capacities],
              "training_rooms": study.training_rooms, "held_out": study.base.run.eval_scenes,
              "val_scenes": study.base.train.val_scenes, "second_world": {"seed": study.second_seed,
                                                                          "scenes": study.second_scenes},
              "machine": f"{cpu_model()}, {len(os.sched_getaffinity(0))} of {os.cpu_count()} cores allowed, "
                         f"torch {torch.__version__}",
              "pipeline_command": pipeline_command, "points": results}
    out = Path(args.out)
    write_outputs(report, out)
    print(markdown(report))
    print(f"wrote {out}, {out.with_suffix('.md')} and {out.with_suffix('.png')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
