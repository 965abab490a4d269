"""The paper's accuracy comparisons on a run's held-out scenes (ACE + RANSAC, marepo, marepo_S, a
per-scene regressor from scratch, a constant pose; optionally a regressor trained on true coordinates),
marepo under coordinate noise (the paper supplement's robustness table), and the same on true
coordinates as an upper bound (``--coordinates depth``). How to run it, what each row is and what it
writes: docs/benchmarks/accuracy.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import io
import json
import logging
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from marepo.ace.mapping import camera_centre_mean, camera_centres_n3  # noqa: E402
from marepo.checkpoints import load_ace_encoder, load_ace_head  # noqa: E402
from marepo.datasets import read_scene  # noqa: E402
from marepo.image import orient_scene  # noqa: E402
from marepo.device import pick_device  # noqa: E402
from marepo.logs import setup_logging  # noqa: E402
from marepo.metrics import THRESHOLDS, SceneMetrics, average_over_scenes  # noqa: E402
from marepo.regressor.checkpoint import load_marepo_regressor, save_marepo_regressor  # noqa: E402
from orchestration.executor import run_generate_from_depth  # noqa: E402
from orchestration.pipeline import run_pipeline  # noqa: E402
from orchestration.train_runner import run_train  # noqa: E402
from pipelines.config import load_config  # noqa: E402
from pipelines.stages import evaluate, finetune  # noqa: E402
from pipelines.store.dataset_source import RunDatasets  # noqa: E402
from pipelines.stages.analysis import coordinate_quality, query_coordinate_error  # noqa: E402
from pipelines.stages.generate import ENCODER_KEY, head_key, run_depth_unit  # noqa: E402
from pipelines.store.manifest import manifest_key, read_manifest  # noqa: E402
from pipelines.store.storage import Storage  # noqa: E402
from pipelines.stages.map_stage import report_key  # noqa: E402
from pipelines.stages.train import TrainConfig, WorkerEnv, train_worker  # noqa: E402
from pipelines.store.units import (DIRECTIONS, Fingerprint, Unit, map_scan_index, query_scan_index,  # noqa: E402
                             resolve_scenes)

log = logging.getLogger("accuracy")

METHODS: dict[str, str] = {
    "ace": "ACE + RANSAC",
    "marepo": "marepo",
    "marepo_s": "marepo_S",
    "per_scene": "per-scene regressor (from scratch)",
    "marepo_true": "marepo trained on true coordinates, given the heads'",
    "constant": "constant pose (mean mapping pose)",
}
# Row names when every method gets the true coordinates (``--coordinates depth``).
DEPTH_METHODS: dict[str, str] = {
    "ace": "RANSAC on true coordinates",
    "marepo": "marepo (trained on true coordinates)",
    "per_scene": "per-scene regressor (from scratch, true coordinates)",
    "constant": METHODS["constant"],
}
NOISE_FRACTIONS: tuple[float, ...] = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)
NOISE_HALF_WIDTHS_M: tuple[float, ...] = (0.10, 0.50)  # the paper supplement's two rows
TABLE_THRESHOLDS = tuple(name for name, _, _ in THRESHOLDS[:3])


class UniformNoise:
    """Uniform noise in ``[-half_width_m, half_width_m]`` (each axis) on a random ``fraction`` of the
    cells of every scene-coordinate map ``[B, 3, H, W]``; the draws come from one seeded generator, so
    the same frames in the same order get the same noise."""

    def __init__(self, fraction: float, half_width_m: float, seed: int):
        if not 0.0 <= fraction <= 1.0 or half_width_m < 0:
            raise ValueError(f"fraction: expected 0..1, got {fraction}; half_width_m: expected >= 0")
        self.fraction, self.half_width_m = fraction, half_width_m
        self.generator = torch.Generator().manual_seed(seed)

    def __call__(self, sc_b3hw: torch.Tensor) -> torch.Tensor:
        b, _, h, w = sc_b3hw.shape
        chosen_b1hw = torch.rand((b, 1, h, w), generator=self.generator) < self.fraction
        noise_b3hw = (torch.rand((b, 3, h, w), generator=self.generator) * 2 - 1) * self.half_width_m
        return sc_b3hw + (noise_b3hw * chosen_b1hw).to(sc_b3hw.device, sc_b3hw.dtype)


def with_noise(coordinates, noise: UniformNoise):
    """A ``coordinates(frames)`` source (:func:`pipelines.stages.evaluate.head_coordinates`) with ``noise``."""
    def noisy(frames):
        sc_b3hw, K_b33, mask_b1hw = coordinates(frames)
        return noise(sc_b3hw), K_b33, mask_b1hw
    return noisy


def _seed(*parts) -> int:
    return int.from_bytes(hashlib.sha256("/".join(map(str, parts)).encode()).digest()[:4], "little")


def _load(storage, key: str):
    return io.BytesIO(storage.read_bytes(key))


def _with_methods(cfg, methods: list[str]):
    return dataclasses.replace(cfg, evaluate=dataclasses.replace(cfg.evaluate, methods=methods))


def per_scene_key(scene: str, epochs: int) -> str:
    return f"bench/per_scene_e{epochs}/{scene}/regressor.pt"


def depth_mapping_correspondences(cfg, run_storage, scene: str):
    """:func:`pipelines.stages.finetune.mapping_correspondences` with true coordinates from depth
    (:func:`pipelines.stages.generate.run_depth_unit` on the mapping scan); returns the data storage and index."""
    data = run_storage.child(f"{finetune.scene_prefix(scene)}/data")
    payload = {**RunDatasets(cfg.run).unit_payload(cfg.run, scene), "seed": cfg.run.seed, "query_scan": 0}
    unit = Unit(finetune.STAGE, scene, "orig", Fingerprint({"coordinates": "depth"}), payload)
    return data, finetune.write_unit_manifest(data, unit, run_depth_unit(cfg.generate, cfg.preprocess, unit, data, 1))


def per_scene_regressor(cfg, run_storage, scene: str, epochs: int,
                        correspondences=finetune.mapping_correspondences) -> tuple[nn.Module, float]:
    """The scene's from-scratch regressor (trained once, then read back) and its data + training
    seconds. Architecture and schedule: ``regressor`` of the config, for ``epochs`` epochs; data:
    ``correspondences(cfg, run_storage, scene) -> (storage, index)`` of its mapping scan."""
    key = per_scene_key(scene, epochs)
    info_key = key.removesuffix(".pt") + ".json"
    if run_storage.exists(key) and run_storage.exists(info_key):
        return load_marepo_regressor(_load(run_storage, key)), float(run_storage.read_json(info_key)["seconds"])
    t0 = time.perf_counter()
    data, index = correspondences(cfg, run_storage, scene)
    regressor_cfg = dataclasses.replace(cfg.regressor, optim=dataclasses.replace(cfg.regressor.optim, epochs=epochs))
    train_cfg = TrainConfig(name=f"per-scene-{scene}", num_workers=1, use_gpu=False, seed=cfg.run.seed,
                            shuffle_window=cfg.finetune.shuffle_window)
    model, _ = train_worker(regressor_cfg, train_cfg, data, index, WorkerEnv(device=pick_device(cfg.finetune.device)))
    seconds = time.perf_counter() - t0
    buf = io.BytesIO()
    save_marepo_regressor(model.cpu().eval(), buf, meta={"scene": scene, "frames": index.n_frames, "epochs": epochs})
    run_storage.write_bytes(key, buf.getvalue())
    run_storage.write_json(info_key, {"scene": scene, "epochs": epochs, "frames": index.n_frames, "seconds": seconds})
    return model.eval(), seconds


def scan_centres(cfg):
    """``(scene, direction) -> (N, 3)`` camera centres of the direction's mapping scan, from the dataset
    (each scene read once)."""
    cache: dict[tuple[str, str], np.ndarray] = {}

    def centres(scene: str, direction: str) -> np.ndarray:
        if (scene, direction) not in cache:
            scans = read_scene(Path(cfg.run.dataset) / scene, cfg.run.layout).scans
            cache.update({(scene, d): camera_centres_n3(scans[map_scan_index(d)].frames) for d in DIRECTIONS})
        return cache[scene, direction]
    return centres


def _finetune_seconds(run_storage) -> dict[str, float]:
    """Fine-tuning seconds (data + training) per scene, from the finetune stage's summary."""
    if not run_storage.exists("finetune/_SUCCESS"):
        return {}
    entries = run_storage.read_json("finetune/_SUCCESS").get("scenes", [])
    return {e["scene"]: float(e["data_s"]) + float(e["train_s"]) for e in entries if "train_s" in e}


def _metrics_dict(metrics: SceneMetrics, mapping_s: float | None) -> dict:
    out = metrics.to_dict()
    out["mapping_s"] = mapping_s
    return out


def _summarise(per_scene: list[SceneMetrics], mapping_s: list[float | None]) -> dict:
    avg = average_over_scenes(per_scene)
    known = [s for s in mapping_s if s is not None]
    avg["mapping_s"] = float(np.mean(known)) if len(known) == len(mapping_s) else None
    return {"scenes": [_metrics_dict(m, s) for m, s in zip(per_scene, mapping_s)], "average": avg}


def run_accuracy(cfg, run_storage, per_scene_epochs: int | None = None,
                 noise_half_widths_m: tuple[float, ...] = NOISE_HALF_WIDTHS_M,
                 noise_fractions: tuple[float, ...] = NOISE_FRACTIONS, coordinates: str = "head",
                 true_regressor: nn.Module | None = None) -> dict:
    """Every comparison of docs/benchmarks/accuracy.md on a finished run folder; returns the report.

    ``coordinates="depth"``: the run folder holds a regressor trained on true coordinates
    (:func:`orchestration.executor.run_generate_from_depth`) and every method gets the query frames'
    true coordinates; no head or encoder exists there, so marepo_S and the mapping time are left out
    and the per-scene regressor learns from the mapping scan's true coordinates.

    ``true_regressor`` (head coordinates only): a regressor trained on true coordinates (the
    ``--coordinates depth`` run's), localising from the heads' coordinates as a row ``marepo_true``:
    whether the heads' coordinates carry the pose for a regressor that learned map-relative pose."""
    if coordinates not in ("head", "depth"):
        raise ValueError(f"coordinates: expected 'head' or 'depth', got {coordinates!r}")
    if true_regressor is not None and coordinates == "depth":
        raise ValueError("true_regressor: only with head coordinates (the depth run's own marepo already is one)")
    _, eval_scenes = resolve_scenes(cfg.run)
    if not eval_scenes:
        raise ValueError("run.eval_scenes: the accuracy benchmark needs held-out evaluation scenes")
    bench = _Bench(cfg, run_storage, per_scene_epochs or cfg.regressor.optim.epochs, coordinates == "depth",
                   noise_half_widths_m, noise_fractions, true_regressor)
    for scene_id in eval_scenes:
        bench.scene(scene_id)
    methods = {m: _summarise(bench.metrics[m], bench.mapping[m]) for m in METHODS if bench.metrics[m]}
    manifest = read_manifest(run_storage, "generate") if run_storage.exists(manifest_key("generate")) else None
    training_data = coordinate_quality(run_storage, manifest, cfg.ransac.threshold_px, cfg.ransac.subsample,
                                       scan_centres(cfg))
    return {
        "run": cfg.run.name, "scenes": eval_scenes, "query_scan": query_scan_index("orig"),
        "coordinates": coordinates, "per_scene_epochs": bench.epochs, "methods": methods,
        "training_data": training_data,
        "noise": [{"half_width_m": h, "model": "marepo",
                   "rows": [{"fraction": f, **_summarise(bench.noise[h, f], [None] * len(bench.noise[h, f]))}
                            for f in noise_fractions]} for h in noise_half_widths_m],
        "query_coordinates": _mean_errors(bench.query_errors) if bench.query_errors else None,
    }


class _Bench:
    """The per-scene steps of :func:`run_accuracy` and the tables they fill, one scene at a time."""

    def __init__(self, cfg, run_storage, epochs: int, from_depth: bool, noise_half_widths_m: tuple[float, ...],
                 noise_fractions: tuple[float, ...], true_regressor: nn.Module | None):
        self.cfg, self.run_storage, self.epochs, self.from_depth = cfg, run_storage, epochs, from_depth
        self.noise_half_widths_m, self.noise_fractions, self.true_regressor = (noise_half_widths_m, noise_fractions,
                                                                               true_regressor)
        self.device = pick_device(cfg.evaluate.device)
        self.encoder = None if from_depth else load_ace_encoder(_load(run_storage, ENCODER_KEY)).to(self.device).eval()
        self.marepo = load_marepo_regressor(_load(run_storage, evaluate.regressor_key(cfg.train.name))
                                            ).to(self.device).eval()
        self.finetune_s = _finetune_seconds(run_storage)
        self.metrics: dict[str, list[SceneMetrics]] = {m: [] for m in METHODS}
        self.mapping: dict[str, list[float | None]] = {m: [] for m in METHODS}
        self.noise: dict[tuple[float, float], list[SceneMetrics]] = {(h, f): [] for h in noise_half_widths_m
                                                                      for f in noise_fractions}
        self.query_errors: list[dict] = []

    def scene(self, scene_id: str) -> None:
        """Every method on one held-out scene (the constant pose among them), then the noise rows."""
        cfg = self.cfg
        scene = orient_scene(read_scene(Path(cfg.run.dataset) / scene_id, cfg.run.layout), cfg.preprocess)
        map_frames = scene.scans[map_scan_index("orig")].frames
        source, mean_13, head_s = self._coordinates(scene_id, scene, map_frames)
        regressors, scratch_s = self._regressors(scene_id)
        result = evaluate.evaluate_frames(scene, source, mean_13, regressors,
                                          _with_methods(cfg, ["ace", "marepo", "constant"]), self.device)
        extra_s = {"ace": 0.0, "marepo": 0.0, "marepo_s": self.finetune_s.get(scene_id), "per_scene": scratch_s,
                   "marepo_true": 0.0, "constant": None}
        for method in ("ace", *regressors, "constant"):
            self.metrics[method].append(result.metrics(method)[0])
            # From depth there is no head: only the per-scene regressor's training counts as mapping.
            known = extra_s[method] is not None and (head_s is not None or method == "per_scene")
            self.mapping[method].append((head_s or 0.0) + extra_s[method] if known else None)
        self._under_noise(scene_id, scene, source, mean_13)
        log.info("accuracy: scene %s done (query frames: %d)", scene_id, len(result.frame_names))

    def _coordinates(self, scene_id: str, scene, map_frames):
        """The scene coordinates every method localises from (the ``orig`` head's, or the true ones from
        depth), the map mean, and the head's mapping seconds (None from depth); measures the head's
        coordinates on the query scan against the truth on the way."""
        cfg, device = self.cfg, self.device
        if self.from_depth:
            mean_13 = torch.as_tensor(camera_centre_mean(map_frames), dtype=torch.float32).reshape(1, 3)
            return evaluate.depth_coordinates(cfg, device), mean_13, None
        head = load_ace_head(_load(self.run_storage, head_key(scene_id, "orig"))).to(device).eval()
        source, mean_13 = evaluate.head_coordinates(head, self.encoder, cfg, device), head.mean.reshape(1, 3).float()
        head_s = float(self.run_storage.read_json(report_key(scene_id, "orig"))["train_s"])
        self.query_errors.append({"scene": scene_id, **query_coordinate_error(
            cfg, source, scene.scans[query_scan_index("orig")].frames, device)})
        return source, mean_13, head_s

    def _regressors(self, scene_id: str) -> tuple[dict[str, nn.Module], float]:
        """The regressors compared on the scene, and the from-scratch one's data + training seconds."""
        device = self.device
        regressors = {"marepo": self.marepo}
        if self.run_storage.exists(evaluate.finetuned_key(scene_id)):
            regressors["marepo_s"] = load_marepo_regressor(_load(self.run_storage, evaluate.finetuned_key(scene_id))
                                                           ).to(device).eval()
        scratch, scratch_s = per_scene_regressor(self.cfg, self.run_storage, scene_id, self.epochs,
                                                 depth_mapping_correspondences if self.from_depth
                                                 else finetune.mapping_correspondences)
        regressors["per_scene"] = scratch.to(device).eval()
        if self.true_regressor is not None:
            regressors["marepo_true"] = self.true_regressor.to(device).eval()
        return regressors, scratch_s

    def _under_noise(self, scene_id: str, scene, source, mean_13: torch.Tensor) -> None:
        """marepo (no fine-tuning) on the scene's coordinates with each noise level added."""
        for half_width in self.noise_half_widths_m:
            for i, fraction in enumerate(self.noise_fractions):
                seed = _seed(self.cfg.run.seed, scene_id, half_width, i)
                noisy = with_noise(source, UniformNoise(fraction, half_width, seed))
                noisy_result = evaluate.evaluate_frames(scene, noisy, mean_13, {"marepo": self.marepo},
                                                        _with_methods(self.cfg, ["marepo"]), self.device)
                self.noise[half_width, fraction].append(noisy_result.metrics("marepo")[0])


def _mean_errors(per_scene: list[dict]) -> dict:
    """Per-scene :func:`query_coordinate_error` entries and their means over scenes."""
    known = [e["within_px_depth_error_m"] for e in per_scene if e["within_px_depth_error_m"] is not None]
    return {"scenes": per_scene, "average": {
        "median_m": float(np.mean([e["median_m"] for e in per_scene])),
        "within": {k: float(np.mean([e["within"][k] for e in per_scene])) for k in per_scene[0]["within"]},
        "within_px": float(np.mean([e["within_px"] for e in per_scene])),
        "within_px_depth_error_m": float(np.mean(known)) if len(known) == len(per_scene) else None}}


def _cm_deg(entry: dict) -> str:
    return f"{entry['median_t_m'] * 100:.1f} / {entry['median_r_deg']:.2f}"


def _range_m(lo: float, hi: float | None) -> str:
    return f">= {lo:g} m" if hi is None else f"{lo:g}-{hi:g} m"


def _number(value: float | None, fmt: str) -> str:
    return "-" if value is None else format(value, fmt)


def markdown(report: dict) -> str:
    """Three tables: median cm / deg per scene and averaged; thresholds, fps and mapping time (means
    over scenes); marepo under coordinate noise."""
    scenes, methods = report["scenes"], report["methods"]
    names = DEPTH_METHODS if report.get("coordinates") == "depth" else METHODS
    lines = [f"Median error, translation (cm) / rotation (deg), query scan of each held-out scene "
             f"({len(scenes)} scenes):", "",
             "| method | " + " | ".join(scenes) + " | Avg. |", "|" + "---|" * (len(scenes) + 2)]
    for m, result in methods.items():
        per = {s["scene"]: s for s in result["scenes"]}
        cells = [_cm_deg(per[s]) if s in per else "-" for s in scenes]
        lines.append(f"| {names[m]} | " + " | ".join(cells) + f" | {_cm_deg(result['average'])} |")
    lines += ["", "Frames within thresholds (%), fps and mapping time (s), means over scenes:", "",
              "| method | " + " | ".join(f"{n.replace('cm5deg', ' cm')} / 5°" for n in TABLE_THRESHOLDS) +
              " | fps | mapping (s) |", "|" + "---|" * (len(TABLE_THRESHOLDS) + 3)]
    for m, result in methods.items():
        avg = result["average"]
        lines.append(f"| {names[m]} | " + " | ".join(f"{avg['pct'][n]:.1f}" for n in TABLE_THRESHOLDS) +
                     f" | {_number(avg['fps'], '.1f')} | {_number(avg['mapping_s'], '.0f')} |")
    for noise in report["noise"]:
        lines += ["", f"marepo under uniform noise of ±{noise['half_width_m'] * 100:.0f} cm on a fraction of the "
                  "scene coordinates (means over scenes):", "",
                  "| noisy coordinates | median cm / deg | " + " | ".join(f"{n.replace('cm5deg', ' cm')} / 5°"
                                                                   for n in TABLE_THRESHOLDS) + " |",
                  "|" + "---|" * (len(TABLE_THRESHOLDS) + 2)]
        for row in noise["rows"]:
            avg = row["average"]
            lines.append(f"| {row['fraction'] * 100:.0f}% | {_cm_deg(avg)} | " +
                         " | ".join(f"{avg['pct'][n]:.1f}" for n in TABLE_THRESHOLDS) + " |")
    query = report.get("query_coordinates")
    if query:
        edges = list(query["average"]["within"])
        lines += ["", "The heads' scene coordinates on the query scans against the true ones (rendered depth); "
                  "'reproject' = within the RANSAC threshold under the true pose, with those cells' median "
                  "depth error:", "",
                  "| scene | cells | median 3D error (cm) | " + " | ".join(f"within {float(e) * 100:.0f} cm"
                                                                      for e in edges) +
                  " | reproject | their depth error (cm) |", "|" + "---|" * (len(edges) + 5)]
        for e in [*query["scenes"], {"scene": "Avg.", "cells": None, **query["average"]}]:
            depth_cm = e["within_px_depth_error_m"] * 100 if e["within_px_depth_error_m"] is not None else None
            lines.append(f"| {e['scene']} | {_number(e['cells'], 'd')} | {e['median_m'] * 100:.1f} | " +
                         " | ".join(f"{e['within'][k] * 100:.1f} %" for k in edges) +
                         f" | {e['within_px'] * 100:.1f} % | {_number(depth_cm, '.1f')} |")
    data = report.get("training_data")
    if data:
        lines += ["", f"Training samples' scene coordinates under their true pose: median {data['median'] * 100:.1f} % "
                  f"of valid cells within {data['threshold_px']:g} px (10th-90th percentile "
                  f"{data['p10'] * 100:.1f}-{data['p90'] * 100:.1f} %; originals {data['originals_median'] * 100:.1f} %; "
                  f"{data['samples']} samples of {data['objects']} shard objects)."]
        if data.get("by_view_distance"):
            lines += ["", "By distance from the sample's camera to the nearest camera of its head's mapping scan:", "",
                      "| distance | samples | median share within threshold |", "|---|---|---|"]
            lines += [f"| {_range_m(b['from_m'], b['to_m'])} | {b['samples']} | {b['median'] * 100:.1f} % |"
                      for b in data["by_view_distance"]]
    return "\n".join(lines) + "\n"


def _half_widths(text: str) -> tuple[float, ...]:
    try:
        widths = tuple(float(h) for h in text.split(","))
    except ValueError:
        widths = ()
    if not widths or min(widths) < 0:
        raise argparse.ArgumentTypeError(f"expected comma-separated half-widths >= 0 in metres, e.g. 0.1,0.5; got {text!r}")
    return widths


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("config", help="preset name (configs/<name>.yaml) or YAML path")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--storage", help="root of all runs (overrides run.storage)")
    parser.add_argument("--no-pipeline", action="store_true", help="use the run folder as it is")
    parser.add_argument("--per-scene-epochs", type=int, default=0,
                        help="epochs of the from-scratch per-scene regressor (default: regressor.optim.epochs)")
    parser.add_argument("--noise-m", type=_half_widths, default=NOISE_HALF_WIDTHS_M,
                        help="comma-separated noise half-widths in metres, one table each (default 0.1,0.5)")
    parser.add_argument("--coordinates", choices=["head", "depth"], default="head",
                        help="depth: the upper bound, every method on true coordinates from the rendered depth, "
                             "in the run folder <run.name>-depth (generate from depth + train; no map stage)")
    parser.add_argument("--true-regressor", metavar="RUN",
                        help="also localise from the heads' coordinates with the regressor of run folder RUN "
                             "(same storage), one trained on true coordinates, e.g. <run.name>-depth")
    parser.add_argument("--out", default=str(REPO / "bench_out" / "accuracy.json"))
    args = parser.parse_args(argv)
    setup_logging()
    cfg = load_config(args.config, args.overrides)
    if args.storage:
        cfg.run.storage = args.storage
    if args.coordinates == "depth":
        cfg.run.name = f"{cfg.run.name}-depth"
    t0 = time.monotonic()
    if args.no_pipeline:
        pass
    elif args.coordinates == "depth":
        print(run_generate_from_depth(cfg))
        print(run_train(cfg))
    else:
        result = run_pipeline(cfg)
        print(result.summary())
        if not result.ok:
            print("error: the pipeline did not complete; rerun to continue", file=sys.stderr)
            return 1
    pipeline_s = time.monotonic() - t0
    run_storage = Storage.from_uri(cfg.run.storage).child(cfg.run.name)
    true_regressor = None
    if args.true_regressor:
        key = evaluate.regressor_key(cfg.train.name)
        true_regressor = load_marepo_regressor(_load(Storage.from_uri(cfg.run.storage).child(args.true_regressor), key))
    report = run_accuracy(cfg, run_storage, args.per_scene_epochs or None,
                          args.noise_m,
                          coordinates=args.coordinates, true_regressor=true_regressor)
    report["meta"] = {"command": " ".join([Path(sys.argv[0]).name, *(argv if argv is not None else sys.argv[1:])]),
                      "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, torch {torch.__version__}",
                      "pipeline_s": pipeline_s, "benchmark_s": time.monotonic() - t0 - pipeline_s}
    table = markdown(report)
    print(table)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2) + "\n")
    out.with_suffix(".md").write_text(table)
    print(f"wrote {out} and {out.with_suffix('.md')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
