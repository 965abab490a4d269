"""How far the regressor gets on a run's own training data in a given number of steps: its learning curve
(training loss, the error on its own training frames, the error on a held-out scene from the head's and
from the true coordinates) for a few training settings side by side, against the constant pose. The
question it answers is whether a run's marepo misses for want of steps, of data or of coordinates; what
it measured and how to read it: docs/benchmarks/accuracy.md ("The demo's regressor").
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from marepo.checkpoints import load_ace_encoder, load_ace_head  # noqa: E402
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
from pipelines.store.manifest import read_manifest  # noqa: E402
from pipelines.store.shards import decode_batch, parquet_bytes_to_table  # noqa: E402
from pipelines.store.storage import Storage  # noqa: E402
from pipelines.store.units import map_scan_index, query_scan_index  # noqa: E402

FIELDS = ("sc_b3hw", "mask_b1hw", "K_b33", "pose_c2w_b44")
FIT_FRAMES = 80  # original (un-augmented) training frames the fit is measured on, spread over the heads
LOSS_WINDOW = 50  # steps the printed training loss is averaged over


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


def learning_curve(cfg, optim: RegressorOptimConfig, samples: dict, held: dict, steps: int,
                   evals: int, seed: int) -> list[dict]:
    """Train a fresh regressor (``cfg.regressor`` with ``optim``) for ``steps`` steps on random batches
    of ``samples``; measure it ``evals`` times on the way."""
    torch.manual_seed(seed)
    model = MarepoRegressor(dataclasses.replace(cfg.regressor, optim=optim))
    optimizer = build_optimizer(model, optim)
    scheduler = build_scheduler(optimizer, optim, steps)
    generator, rng = torch.Generator().manual_seed(seed), np.random.default_rng(seed)
    originals = np.flatnonzero(samples["variant"] == -1)
    fit_rows = originals[np.linspace(0, len(originals) - 1, min(FIT_FRAMES, len(originals))).astype(int)]
    marks = {round(steps * (i + 1) / evals) for i in range(evals)}
    final = cfg.regressor.groups - 1 if optim.aux_loss else 0  # index of the final output's loss terms
    losses, curve, t0 = [], [], time.perf_counter()
    for step in range(1, steps + 1):
        rows = rng.choice(len(samples["variant"]), optim.batch_size, replace=False)
        terms = train_step(model, {k: samples[k][rows] for k in FIELDS}, optimizer, scheduler, generator, optim)
        losses.append((terms[f"t_{final}"], terms[f"r_{final}"]))
        if step in marks:
            t_loss, r_loss = np.mean(losses[-LOSS_WINDOW:], axis=0)
            curve.append({"step": step, "loss_t_m": float(t_loss), "loss_r_rad": float(r_loss),
                          "fit": fit_error(model, samples, fit_rows), "held_head": held_out_error(model, held, "head"),
                          "held_true": held_out_error(model, held, "true"), "seconds": time.perf_counter() - t0})
            print(_line(curve[-1]), flush=True)
    return curve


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


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("config", help="preset name or YAML path of the run (its shards and heads must exist)")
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
    parser.add_argument("--out", default=str(REPO / "bench_out" / "regressor_learning.json"))
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    cfg = load_config(args.config, args.overrides)
    rows = [(name, load_config(args.config, args.overrides + extra).regressor.optim)
            for name, extra in args.row or [("as configured", []), ("no jitter", ["regressor.optim.augment=false"])]]
    if args.storage:
        cfg.run.storage = args.storage
    root = Storage.from_uri(cfg.run.storage)
    run_storage = root.child(cfg.run.name)
    scene = args.scene or cfg.run.eval_scenes[0]
    exclude = {*cfg.run.eval_scenes, *cfg.train.val_scenes, scene}
    train_storage = run_storage
    if args.train_coordinates == "depth":
        depth_cfg = load_config(args.config, args.overrides + [f"run.name={cfg.run.name}-depth"])
        depth_cfg.run.storage = cfg.run.storage
        run_generate_from_depth(depth_cfg)
        train_storage = root.child(depth_cfg.run.name)
    samples = training_samples(train_storage, exclude)
    held = held_out(cfg, run_storage, scene)
    originals = int((samples["variant"] == -1).sum())
    steps = args.steps or cfg.regressor.optim.epochs * max(1, originals // cfg.regressor.optim.batch_size)
    print(f"{len(samples['variant'])} training samples ({originals} frames); held-out {scene}: constant pose "
          f"{100 * held['constant'][0]:.1f} cm / {held['constant'][1]:.1f} deg; {steps} steps per row")
    quality = held["head_coordinate_error"]
    print(f"the head's coordinates on it: median {100 * quality['median_m']:.1f} cm from the truth, "
          f"{100 * quality['within']['0.1']:.1f} % within 10 cm, {100 * quality['within']['0.5']:.1f} % within 50 cm")
    report = {"scene": scene, "train_coordinates": args.train_coordinates, "steps": steps,
              "samples": len(samples["variant"]), "frames": originals, "constant": held["constant"],
              "head_coordinate_error": quality, "rows": {}}
    for name, optim in rows:
        print(f"\n{name}\n| step | train loss t (m) / r (rad) | own frames cm / deg | held-out, head coords | "
              f"held-out, true coords | s |\n|---|---|---|---|---|---|")
        report["rows"][name] = {"optim": to_dict(optim),
                                "curve": learning_curve(cfg, optim, samples, held, steps, args.evals, args.seed)}
    report["meta"] = {"command": " ".join([Path(sys.argv[0]).name, *(argv if argv is not None else sys.argv[1:])]),
                      "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, torch {torch.__version__}",
                      "load_average": os.getloadavg()}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
