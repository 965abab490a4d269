"""How far the regressor gets on a run's own training data in a given number of steps: its learning curve
(training loss, the error on its own training frames, the error on a held-out scene from the head's and
from the true coordinates) for a few training settings side by side, against the constant pose. The
question it answers is whether a run's marepo misses for want of steps, of data or of coordinates; what
it measured and how to read it: docs/benchmarks/accuracy.md ("The demo's regressor").
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import io
import json
import os
import platform
import re
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from marepo.checkpoints import load_ace_encoder, load_ace_head, save_atomic  # noqa: E402
from marepo.config import to_dict  # noqa: E402
from marepo.datasets import read_scene  # noqa: E402
from marepo.geometry import mean_pose_c2w  # noqa: E402
from marepo.image import orient_scene  # noqa: E402
from marepo.metrics import pose_errors  # noqa: E402
from marepo.regressor.model import MarepoRegressor  # noqa: E402
from marepo.regressor.optim import RegressorOptimConfig, build_optimizer, build_scheduler, train_step  # noqa: E402
from orchestration.executor import run_generate_from_depth  # noqa: E402
from pipelines.config import load_config  # noqa: E402
from pipelines.stages import evaluate  # noqa: E402
from pipelines.stages.analysis import query_coordinate_error  # noqa: E402
from pipelines.stages.generate import ENCODER_KEY, head_key  # noqa: E402
from pipelines.stages.plots import compare_curves_png  # noqa: E402
from pipelines.store.manifest import read_manifest  # noqa: E402
from pipelines.store.run_config import output_config  # noqa: E402
from pipelines.store.shards import decode_batch, parquet_bytes_to_table  # noqa: E402
from pipelines.store.storage import Storage  # noqa: E402
from pipelines.store.units import map_scan_index, query_scan_index  # noqa: E402

FIELDS = ("sc_b3hw", "mask_b1hw", "K_b33", "pose_c2w_b44")
FIT_FRAMES = 80  # original (un-augmented) training frames the fit is measured on, spread over the heads
LOSS_WINDOW = 50  # steps the printed training loss is averaged over
# Issue 31's marks: translation can beat a constant only once rotation is below ~0.3 rad.
TARGETS = {"translation_m": 0.3, "rotation_rad": 0.2}


def training_samples(storage: Storage, exclude: set[str]) -> dict[str, np.ndarray]:
    """Every row of the generate stage's shards (all stored versions), scenes in ``exclude`` left out."""
    parts = []
    for row in read_manifest(storage, "generate").to_pylist():
        if row["scene"] not in exclude:
            parts.append(decode_batch(parquet_bytes_to_table(storage.read_bytes(row["key"]))))
    if not parts:
        raise ValueError(f"{storage.uri_of('generate')}: no training shards outside {sorted(exclude)}")
    return {k: np.concatenate([p[k] for p in parts]) for k in (*FIELDS, "variant")}


def held_out(cfg, run_storage: Storage, scene_id: str) -> dict:
    """The held-out scene's query scan: the ``orig`` head's coordinates and the true ones (depth), how far
    apart they are (:func:`pipelines.stages.analysis.query_coordinate_error`), the truth, and the constant
    pose (mean mapping pose) with its errors."""
    device = torch.device("cpu")
    scene = orient_scene(read_scene(Path(cfg.run.dataset) / scene_id, cfg.run.layout), cfg.preprocess)
    frames = scene.scans[query_scan_index("orig")].frames
    encoder = load_ace_encoder(io.BytesIO(run_storage.read_bytes(ENCODER_KEY))).eval()
    head = load_ace_head(io.BytesIO(run_storage.read_bytes(head_key(scene_id, "orig")))).eval()
    head_maps = evaluate.head_coordinates(head, encoder, cfg, device)(frames)  # the encoder + head pass, once
    out = {"gt_n44": np.stack([f.pose_c2w_44 for f in frames]), "mean_13": head.mean.reshape(1, 3).float(),
           "head_coordinate_error": query_coordinate_error(cfg, lambda _: head_maps, frames, device)}
    true_maps = evaluate.depth_coordinates(cfg, device)(frames)
    for name, (sc_b3hw, K_n33, mask_b1hw) in (("head", head_maps), ("true", true_maps)):
        out[name] = (sc_b3hw, torch.as_tensor(K_n33, dtype=torch.float32), mask_b1hw)
    constant = mean_pose_c2w(np.stack([f.pose_c2w_44 for f in scene.scans[map_scan_index("orig")].frames]))
    out["constant"] = _medians(np.broadcast_to(constant, out["gt_n44"].shape), out["gt_n44"])
    return out


def _medians(poses_n44: np.ndarray, gt_n44: np.ndarray) -> tuple[float, float]:
    t_err, r_err = pose_errors(poses_n44, gt_n44)
    return float(np.median(t_err)), float(np.median(r_err))


@torch.no_grad()
def held_out_error(model: MarepoRegressor, held: dict, source: str) -> tuple[float, float]:
    model.eval()
    sc_b3hw, K_b33, mask_b1hw = held[source]
    poses = model(sc_b3hw, K_b33, mask_b1hw, held["mean_13"].expand(len(sc_b3hw), 3))
    return _medians(poses.double().numpy(), held["gt_n44"])


@torch.no_grad()
def fit_error(model: MarepoRegressor, samples: dict, rows: np.ndarray) -> tuple[float, float]:
    """Median error on training rows as stored (mean-subtracted, no jitter)."""
    model.eval()
    batch = {k: torch.as_tensor(samples[k][rows]) for k in FIELDS}
    poses = model(batch["sc_b3hw"], batch["K_b33"], batch["mask_b1hw"], torch.zeros(len(rows), 3))
    return _medians(poses.double().numpy(), samples["pose_c2w_b44"][rows].astype(np.float64))


@dataclass
class Checkpointing:
    """Where a row's training state goes (``folder/<row>.pt``, written every ``every`` steps and at its
    end) and what identifies it (``arguments``: everything that determines the curve); ``session_steps``
    (> 0) stops the row after that many steps of this invocation, checkpointed."""

    folder: Path | None = None
    every: int = 500
    arguments: dict = field(default_factory=dict)
    session_steps: int = 0

    def path(self, row: str) -> Path | None:
        return None if self.folder is None else self.folder / f"{re.sub(r'[^A-Za-z0-9._-]+', '-', row)}.pt"


@dataclass
class _Training:
    """One row's training and what it measured so far: everything a checkpoint holds."""

    model: MarepoRegressor
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LRScheduler
    generator: torch.Generator
    rng: np.random.Generator
    step: int = 0
    seconds: float = 0.0  # training and measuring, summed over invocations
    losses: list = field(default_factory=list)  # the final output's (t, r) loss terms of the last LOSS_WINDOW steps
    curve: list = field(default_factory=list)
    first_below: dict = field(default_factory=dict)

    def state(self, arguments: dict) -> dict:
        return {"arguments": json.dumps(arguments, sort_keys=True), "step": self.step, "seconds": self.seconds,
                "model": self.model.state_dict(), "optimizer": self.optimizer.state_dict(),
                "scheduler": self.scheduler.state_dict(), "generator": self.generator.get_state(),
                "rng": json.dumps(self.rng.bit_generator.state), "torch_rng": torch.get_rng_state(),
                "losses": self.losses, "curve": json.dumps(self.curve), "first_below": json.dumps(self.first_below)}

    def restore(self, state: dict) -> None:
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.generator.set_state(state["generator"])
        self.rng.bit_generator.state = json.loads(state["rng"])
        torch.set_rng_state(state["torch_rng"])
        self.step, self.seconds, self.losses = state["step"], state["seconds"], [tuple(x) for x in state["losses"]]
        self.curve, self.first_below = json.loads(state["curve"]), json.loads(state["first_below"])


def read_checkpoint(path: Path, arguments: dict) -> dict | None:
    """The row's saved state, or None when there is none; one made with other arguments is refused,
    naming them (its curve would not be this command's)."""
    if not path.is_file():
        return None
    state = torch.load(path, map_location="cpu", weights_only=True)
    saved = json.loads(state["arguments"])
    if saved != json.loads(json.dumps(arguments, sort_keys=True)):
        differ = sorted(k for k in set(saved) | set(arguments) if saved.get(k) != json.loads(json.dumps(arguments.get(k))))
        raise SystemExit(f"{path}: a checkpoint of this row made with other arguments (they differ in "
                         f"{', '.join(differ)}); rerun with the arguments it was made with, or give another "
                         f"--checkpoint-dir")
    return state


def learning_curve(cfg, optim: RegressorOptimConfig, samples: dict, held: dict, steps: int,
                   evals: int, seed: int, row: str = "row", ckpt: Checkpointing | None = None) -> dict | None:
    """Train a fresh regressor (``cfg.regressor`` with ``optim``) for ``steps`` steps on random batches
    of ``samples``; measure it ``evals`` times on the way. Returns the curve and the first steps below
    :data:`TARGETS`, or None when ``ckpt.session_steps`` stopped it first (rerun to continue from the
    checkpoint: the result is the same as without the stop, bar the ``seconds``)."""
    ckpt = ckpt or Checkpointing()
    torch.manual_seed(seed)
    model = MarepoRegressor(dataclasses.replace(cfg.regressor, optim=optim))
    optimizer = build_optimizer(model, optim)
    training = _Training(model, optimizer, build_scheduler(optimizer, optim, steps),
                         torch.Generator().manual_seed(seed), np.random.default_rng(seed))
    path = ckpt.path(row)
    state = read_checkpoint(path, ckpt.arguments) if path is not None else None
    if state is not None:
        training.restore(state)
        print(f"{row}: resumed at step {training.step} from {path}", flush=True)
    originals = np.flatnonzero(samples["variant"] == -1)
    fit_rows = originals[np.linspace(0, len(originals) - 1, min(FIT_FRAMES, len(originals))).astype(int)]
    marks = {round(steps * (i + 1) / evals) for i in range(evals)}
    final = cfg.regressor.groups - 1 if optim.aux_loss else 0  # index of the final output's loss terms
    stop = training.step + ckpt.session_steps if ckpt.session_steps else steps
    t0 = time.perf_counter() - training.seconds
    while training.step < min(steps, stop):
        training.step += 1
        rows = training.rng.choice(len(samples["variant"]), optim.batch_size, replace=False)
        terms = train_step(model, {k: samples[k][rows] for k in FIELDS}, optimizer, training.scheduler,
                           training.generator, optim)
        training.losses = [*training.losses[1 - LOSS_WINDOW:], (terms[f"t_{final}"], terms[f"r_{final}"])]
        _record_first_below(training.first_below, "train_loss", training.step, *np.mean(training.losses, axis=0))
        if training.step in marks:
            training.curve.append(_measure(training, samples, fit_rows, held, time.perf_counter() - t0))
            print(_line(training.curve[-1]), flush=True)
        training.seconds = time.perf_counter() - t0
        if path is not None and (training.step % ckpt.every == 0 or training.step in (steps, stop)):
            save_atomic(training.state(ckpt.arguments), path)
    if training.step < steps:
        return None
    return {"curve": training.curve, "first_below": training.first_below}


def _measure(training: _Training, samples: dict, fit_rows: np.ndarray, held: dict, seconds: float) -> dict:
    """One point of the curve: the training loss (window mean), the error on its own frames and on the
    held-out scene from both coordinates, also as a fraction of the constant pose's."""
    t_loss, r_loss = np.mean(training.losses[-LOSS_WINDOW:], axis=0)
    point = {"step": training.step, "loss_t_m": float(t_loss), "loss_r_rad": float(r_loss),
             "fit": fit_error(training.model, samples, fit_rows)}
    for source in ("head", "true"):
        t_m, r_deg = point[f"held_{source}"] = held_out_error(training.model, held, source)
        point[f"held_{source}_over_constant"] = (t_m / held["constant"][0], r_deg / held["constant"][1])
        _record_first_below(training.first_below, f"held_{source}", training.step, t_m, np.radians(r_deg))
    point["seconds"] = seconds
    return point


def _record_first_below(first: dict, what: str, step: int, t_m: float, r_rad: float) -> None:
    """The first step at which ``what``'s translation (m) and rotation (rad) fell below :data:`TARGETS`."""
    record = first.setdefault(what, {name: None for name in TARGETS})
    for name, value in (("translation_m", t_m), ("rotation_rad", r_rad)):
        if record[name] is None and value < TARGETS[name]:
            record[name] = step


def _line(point: dict) -> str:
    def cm_deg(x):
        return f"{100 * x[0]:.1f} / {x[1]:.1f}"
    return (f"| {point['step']} | {point['loss_t_m']:.3f} / {point['loss_r_rad']:.3f} | {cm_deg(point['fit'])} | "
            f"{cm_deg(point['held_head'])} | {cm_deg(point['held_true'])} | {point['seconds']:.0f} |")


def parse_row(text: str) -> tuple[str, list[str]]:
    """``NAME`` or ``NAME:KEY=VALUE,KEY=VALUE``: the row's name and its ``--set`` overrides of fields of
    ``regressor.optim`` (parsed and checked by the config loader like any ``--set``)."""
    name, _, assignments = text.partition(":")
    overrides = []
    for item in filter(None, assignments.split(",")):
        if "=" not in item:
            raise argparse.ArgumentTypeError(f"row {text!r}: expected KEY=VALUE, got {item!r}")
        overrides.append(f"regressor.optim.{item}")
    return name, overrides


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("config", nargs="?", help="preset name or YAML path of the run (its shards and heads must exist)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--storage", help="root of all runs (overrides run.storage)")
    parser.add_argument("--scene", help="held-out scene (default: the first of run.eval_scenes)")
    parser.add_argument("--train-coordinates", choices=["head", "depth"], default="head",
                        help="depth: train on true coordinates, the shards of run folder <run.name>-depth (made "
                             "from the rendered depth first where missing, as benchmarks/accuracy.py --coordinates depth)")
    parser.add_argument("--row", action="append", type=parse_row, metavar="NAME[:KEY=VALUE,...]",
                        help="a training setting: regressor.optim of the run with these fields changed "
                             "(default: 'as configured' and 'no jitter:augment=false')")
    parser.add_argument("--steps", type=int, default=0, help="steps per row (default: the run's epochs x frames / batch)")
    parser.add_argument("--evals", type=int, default=4, help="measurements along each curve")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1: two rows can run side by side)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--checkpoint-dir", type=Path,
                        help="keep each row's training state here (<row>.pt) and continue from it when the same "
                             "command is run again (other arguments are refused); the result is the same as "
                             "one uninterrupted run, bar the seconds")
    parser.add_argument("--checkpoint-every", type=int, default=500, help="steps between checkpoints")
    parser.add_argument("--session-steps", type=int, default=0,
                        help="with --checkpoint-dir: stop after this many steps of this invocation, checkpointed "
                             "(exit code 3 until every row is done); 0 = run to the end")
    parser.add_argument("--out", default=str(REPO / "bench_out" / "regressor_learning.json"))
    parser.add_argument("--plot", type=Path, help="also write the curves of every row as a PNG")
    parser.add_argument("--csv", type=Path, help="also write every curve point as CSV (one line per row and step)")
    parser.add_argument("--combine", type=Path, nargs="+", metavar="JSON",
                        help="train nothing: write --plot / --csv of the rows of these reports (of one held-out "
                             "scene) together, each row named '<train coordinates>: <row>'")
    return parser


def combine_reports(reports: list[dict]) -> dict:
    """One report of the rows of several (one held-out scene), rows named by their training coordinates."""
    scenes = {r["scene"] for r in reports}
    if len(scenes) != 1:
        raise SystemExit(f"--combine: the reports hold different held-out scenes {sorted(scenes)}")
    rows = {f"{r['train_coordinates']}: {name}": row for r in reports for name, row in r["rows"].items()}
    return {"scene": scenes.pop(), "train_coordinates": " + ".join(dict.fromkeys(r["train_coordinates"] for r in reports)),
            "rows": rows}


def _training_data(args, cfg) -> tuple[dict, dict, str]:
    """The training samples, the held-out scene's data and its id."""
    root = Storage.from_uri(cfg.run.storage)
    run_storage = root.child(cfg.run.name)
    scene = args.scene or cfg.run.eval_scenes[0]
    train_storage = run_storage
    if args.train_coordinates == "depth":
        depth_cfg = load_config(args.config, args.overrides + [f"run.name={cfg.run.name}-depth"])
        depth_cfg.run.storage = cfg.run.storage
        run_generate_from_depth(depth_cfg)
        train_storage = root.child(depth_cfg.run.name)
    samples = training_samples(train_storage, {*cfg.run.eval_scenes, *cfg.train.val_scenes, scene})
    return samples, held_out(cfg, run_storage, scene), scene


def data_digest(*arrays) -> str:
    """sha256 of arrays' bytes (the data a checkpoint's curve was made from)."""
    h = hashlib.sha256()
    for array in arrays:
        h.update(np.ascontiguousarray(torch.as_tensor(array).numpy()).tobytes())
    return h.hexdigest()


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.combine:
        report = combine_reports([json.loads(path.read_text()) for path in args.combine])
        _write_figures(report, args)
        return 0
    if not args.config:
        raise SystemExit("config: required unless --combine")
    if args.checkpoint_every < 1 or args.session_steps < 0:
        raise SystemExit("--checkpoint-every: expected >= 1; --session-steps: expected >= 0")
    if args.session_steps and args.checkpoint_dir is None:
        raise SystemExit("--session-steps needs --checkpoint-dir (where the next invocation continues from)")
    torch.set_num_threads(args.threads)
    cfg = load_config(args.config, args.overrides)
    rows = [(name, load_config(args.config, args.overrides + extra).regressor.optim)
            for name, extra in args.row or [("as configured", []), ("no jitter", ["regressor.optim.augment=false"])]]
    if args.storage:
        cfg.run.storage = args.storage
    samples, held, scene = _training_data(args, cfg)
    originals = int((samples["variant"] == -1).sum())
    steps = args.steps or cfg.regressor.optim.epochs * max(1, originals // cfg.regressor.optim.batch_size)
    print(f"{len(samples['variant'])} training samples ({originals} frames); held-out {scene}: constant pose "
          f"{100 * held['constant'][0]:.1f} cm / {held['constant'][1]:.1f} deg; {steps} steps per row")
    quality = held["head_coordinate_error"]
    print(f"the head's coordinates on it: median {100 * quality['median_m']:.1f} cm from the truth, "
          f"{100 * quality['within']['0.1']:.1f} % within 10 cm, {100 * quality['within']['0.5']:.1f} % within 50 cm")
    report = {"scene": scene, "train_coordinates": args.train_coordinates, "steps": steps,
              "samples": len(samples["variant"]), "frames": originals, "constant": held["constant"],
              "head_coordinate_error": quality, "targets": TARGETS, "rows": {}}
    common = {"config": output_config(cfg), "steps": steps, "evals": args.evals, "seed": args.seed, "scene": scene,
              "train_coordinates": args.train_coordinates, "threads": args.threads,
              "samples_sha256": data_digest(*(samples[k] for k in (*FIELDS, "variant"))),
              "held_out_sha256": data_digest(held["head"][0], held["true"][0], held["gt_n44"])}
    complete = True
    for name, optim in rows:
        print(f"\n{name}\n| step | train loss t (m) / r (rad) | own frames cm / deg | held-out, head coords | "
              f"held-out, true coords | s |\n|---|---|---|---|---|---|")
        ckpt = Checkpointing(args.checkpoint_dir, args.checkpoint_every,
                             {**common, "row": name, "optim": to_dict(optim)}, args.session_steps)
        result = learning_curve(cfg, optim, samples, held, steps, args.evals, args.seed, name, ckpt)
        if result is None:
            complete = False
            print(f"{name}: stopped after {args.session_steps} steps of this invocation; run the same command "
                  f"again to continue from {ckpt.path(name)}")
            break
        report["rows"][name] = {"optim": to_dict(optim), **result}
    _write(report, args, argv, complete)
    return 0 if complete else 3


def _write(report: dict, args, argv: list[str] | None, complete: bool) -> None:
    report["complete"] = complete
    report["meta"] = {"command": " ".join([Path(sys.argv[0]).name, *(argv if argv is not None else sys.argv[1:])]),
                      "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, torch {torch.__version__}",
                      "load_average": os.getloadavg()}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {out}")
    _write_figures(report, args)


def _write_figures(report: dict, args) -> None:
    if args.csv and report["rows"]:
        args.csv.parent.mkdir(parents=True, exist_ok=True)
        args.csv.write_text(curves_csv(report))
        print(f"wrote {args.csv}")
    if args.plot and report["rows"]:
        args.plot.parent.mkdir(parents=True, exist_ok=True)
        args.plot.write_bytes(curves_png(report))
        print(f"wrote {args.plot}")


CSV_COLUMNS = ("row", "step", "loss_t_m", "loss_r_rad", "fit_t_m", "fit_r_deg", "held_head_t_m", "held_head_r_deg",
               "held_true_t_m", "held_true_r_deg", "held_head_t_over_constant", "held_head_r_over_constant",
               "held_true_t_over_constant", "held_true_r_over_constant", "seconds")


def curves_csv(report: dict) -> str:
    """Every curve point of the report, one line per row and step (:data:`CSV_COLUMNS`)."""
    lines = [",".join(CSV_COLUMNS)]
    for name, row in report["rows"].items():
        for p in row["curve"]:
            values = [p["step"], p["loss_t_m"], p["loss_r_rad"], *p["fit"], *p["held_head"], *p["held_true"],
                      *p["held_head_over_constant"], *p["held_true_over_constant"], p["seconds"]]
            lines.append(",".join([json.dumps(name), *(f"{v:.6g}" for v in values)]))
    return "\n".join(lines) + "\n"


def curves_png(report: dict) -> bytes:
    """The rows' curves side by side: training loss of the final output against the targets, and the
    held-out error from both coordinates as a fraction of the constant pose's (1 = no better)."""
    panels: dict[str, dict] = {}
    quantities = {"train loss t (m)": lambda p: p["loss_t_m"], "train loss r (rad)": lambda p: p["loss_r_rad"],
                  "held-out t / constant, head coords": lambda p: p["held_head_over_constant"][0],
                  "held-out r / constant, head coords": lambda p: p["held_head_over_constant"][1],
                  "held-out t / constant, true coords": lambda p: p["held_true_over_constant"][0],
                  "held-out r / constant, true coords": lambda p: p["held_true_over_constant"][1]}
    for quantity, value in quantities.items():
        panels[quantity] = {name: [(p["step"], value(p)) for p in row["curve"]] for name, row in report["rows"].items()}
    references = {q: 1.0 for q in quantities if "constant" in q}
    references.update({"train loss t (m)": TARGETS["translation_m"], "train loss r (rad)": TARGETS["rotation_rad"]})
    return compare_curves_png(panels, f"regressor learning curves ({report['train_coordinates']} coordinates, "
                                      f"held-out {report['scene']})", references)


if __name__ == "__main__":
    sys.exit(main())
