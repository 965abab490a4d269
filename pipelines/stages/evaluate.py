"""Stage ``evaluate``: ACE + RANSAC, marepo and marepo_S on each evaluation scene's query scan.

Every evaluation scene has an ``orig`` head (mapped on scan 0); its query scan (scan 1) is localised
by each method from the same scene coordinates (encoder + head computed once per frame):

* ``ace``: RANSAC + refinement on the scene coordinates (:func:`marepo.ace.ransac.relocalize`);
* ``marepo``: the trained regressor (``train/<name>/regressor.pt``), given the head's mean;
* ``marepo_s``: the scene's fine-tuned regressor (``finetune/<scene>/regressor.pt``) where one exists;
* ``marepo_init``: where the training started from ``regressor.init``, those weights as they were
  (``train/<name>/init.pt``): what the training on this run's scenes added, measured on the same frames;
* ``constant``: one pose for every frame, the mean of the mapping scan's poses (the floor a regressor
  must beat: a network that ignores the image scores this).

Frames: every query frame, except on a Map-free-layout scene, where the leaderboard's subset is scored
by default (every 5th query line of ``poses.txt``, :func:`marepo.datasets.mapfree.scored_query_frames`);
``evaluate.all_frames`` scores every frame (the synthetic presets set it: their world is no benchmark).

Outputs under ``eval/``: ``report.json`` (per method: per-scene metrics and their mean over scenes,
:mod:`marepo.metrics`, the mean per evaluation dataset, and ``mapfree``: the Map-free leaderboard's
numbers, :mod:`marepo.mapfree_metrics`, pooled over the scenes (``leaderboard``) and per scene
(``scenes``), on the stored cameras, against the confidence: ACE's inlier count or the cells
consistent with the regressed pose; ``marepo mapfree score`` gives the same numbers for a zip),
``table.md`` (the paper's layout: median cm / deg per scene and on average,
then the threshold percentages and frames per second), pose files per method and scene in the
official formats (``poses/<method>/<scene>.txt``: ACE's 11 fields with the inlier count for ``ace``,
marepo's 10 for the regressors, image file names, the poses of the stored, un-turned cameras; see
:mod:`pipelines.stages.pose_files`), error CDFs and trajectory plots, then ``manifest.parquet`` listing
them all and ``_SUCCESS``.
Frames per second count the whole method on this device: encoder + head + the method's pose solver.
"""

from __future__ import annotations

import io
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from marepo.ace.ransac import relocalize
from marepo.checkpoints import load_ace_encoder, load_ace_head
from marepo.datasets import read_scene
from marepo.device import Precision, autocast, describe_precision, pick_device, resolve_precision
from marepo.geometry import mean_pose_c2w, scene_coordinates_from_depth
from marepo.datasets.mapfree import LAYOUT as MAPFREE_LAYOUT, scored_query_frames
from marepo.image import load_frame_depth, load_frame_gray, native_pose, orient_scene, preprocess, stored_camera
from marepo.logs import progress
from marepo.ace.quality import reprojection_inliers
from marepo.mapfree_metrics import METRIC_NAMES, leaderboard, scene_frames
from marepo.metrics import THRESHOLDS, SceneMetrics, average_over_scenes, pose_errors, scene_metrics
from marepo.regressor import MarepoRegressor
from marepo.regressor.checkpoint import checkpoint_meta, load_marepo_regressor
from pipelines.stages import plots
from pipelines.stages.generate import ENCODER_KEY, head_key, require_depth
from pipelines.store import manifest as manifest_lib
from pipelines.store.dataset_source import RunDatasets, open_scene
from pipelines.stages.pose_files import ace_pose_lines, marepo_pose_lines
from pipelines.stages.train_init import init_key, load_init
from pipelines.store.units import map_scan_index, query_scan_index, resolve_scenes
from pipelines.stages.variants import original

log = logging.getLogger(__name__)

STAGE_FOLDER = "eval"
METHOD_NAMES = {"ace": "ACE + RANSAC", "marepo": "marepo", "marepo_s": "marepo_S",
                "marepo_init": "marepo's start (regressor.init)", "constant": "constant pose"}
# One line per table row, printed under the table so that it reads without the docs.
METHOD_MEANINGS = {
    "ace": "the scene's own ACE head, pose by RANSAC + P3P on its coordinates: the per-scene baseline",
    "marepo": "the regressor trained on the training scenes' heads, on this unseen scene's head, no fine-tuning",
    "marepo_s": "marepo fine-tuned on this scene's mapping scan (stage finetune), then the same query scan",
    "marepo_init": "the weights marepo's training started from (regressor.init), untrained here: what the "
                   "training on this run's scenes added",
    "constant": "the mean of the mapping scan's poses (which the map knows) for every query frame: the floor",
}
INTERPRETING_DOC = "docs/benchmarks/accuracy.md"


@dataclass
class EvaluateConfig:
    """What the evaluation runs and on what device."""

    # Also "marepo_init" (evaluated where the training started from regressor.init; not a default, so that
    # runs made before it existed keep their config).
    methods: list[str] = field(default_factory=lambda: ["ace", "marepo", "marepo_s", "constant"])
    batch_size: int = 8
    device: str = "auto"
    # Encoder, head and regressors (marepo.device): auto = bf16 on a CPU with native bf16, fp32 on other
    # CPUs and on CUDA (the reference's inference precision of the regressor).
    precision: Precision = "auto"
    max_frames: int = 0  # 0 = every query frame; else the first N (quick checks)
    # Map-free layout: False scores the leaderboard's subset (every 5th query line), True every frame.
    all_frames: bool = False

    def validate(self) -> None:
        unknown = [m for m in self.methods if m not in METHOD_NAMES]
        if unknown or not self.methods:
            raise ValueError(f"methods: expected a non-empty subset of {list(METHOD_NAMES)}, got {self.methods}")
        if self.batch_size < 1 or self.max_frames < 0:
            raise ValueError("batch_size: expected >= 1; max_frames: expected >= 0")

    def resolved_precision(self, device: torch.device) -> Precision:
        return inference_precision(self.precision, device)


def inference_precision(precision: Precision, device: torch.device) -> Precision:
    """What ``precision`` means for inference (evaluate, localize): ``auto`` is fp32 on CUDA, the
    reference's regressor inference (:func:`marepo.device.resolve_precision`)."""
    return resolve_precision(precision, device, cuda_auto="fp32")


def regressor_key(train_name: str) -> str:
    return f"train/{train_name}/regressor.pt"


def finetuned_key(scene: str) -> str:
    return f"finetune/{scene}/regressor.pt"


@dataclass
class SceneResult:
    scene: str
    frame_names: list[str]
    poses_gt_c2w_n44: np.ndarray
    poses_c2w: dict[str, np.ndarray]  # method -> (N, 4, 4), cameras as read (turned where the frame is)
    seconds: dict[str, float]         # method -> wall time of its frames (shared encoder + head included)
    file_names: list[str] = field(default_factory=list)  # image file names (the pose files' names)
    turns: list[int] = field(default_factory=list)        # each frame's quarter turns (undone in pose files)
    confidence: dict[str, np.ndarray] = field(default_factory=dict)  # method -> per frame (estimate_poses')
    stored_K_n33: np.ndarray | None = None    # full-size intrinsics of the stored (un-turned) images
    stored_size_n2: np.ndarray | None = None  # their (width, height)

    def native_poses(self, method: str) -> np.ndarray:
        """The method's poses for the stored (un-turned) cameras."""
        return self._native(self.poses_c2w[method])

    def _native(self, poses_c2w_n44: np.ndarray) -> np.ndarray:
        return np.stack([native_pose(p, t) for p, t in zip(poses_c2w_n44, self.turns)])

    def mapfree_frames(self, method: str):
        """The method's frames for :func:`marepo.mapfree_metrics.leaderboard`, stored cameras."""
        return scene_frames(self.scene, self.native_poses(method), self._native(self.poses_gt_c2w_n44),
                            self.stored_K_n33, self.stored_size_n2, self.confidence[method])

    def metrics(self, method: str) -> tuple[SceneMetrics, np.ndarray, np.ndarray]:
        t_err, r_err = pose_errors(self.poses_c2w[method], self.poses_gt_c2w_n44)
        seconds = self.seconds[method]  # 0 for a method that computes nothing per frame (constant): no fps
        fps = len(self.frame_names) / seconds if seconds > 0 else None
        return scene_metrics(self.scene, t_err, r_err, fps=fps), t_err, r_err


def head_coordinates(head, encoder, cfg, device: torch.device):
    """``coordinates(frames) -> (sc_b3hw, K_b33, mask_b1hw)``: encoder + head on the preprocessed frames
    (mask ``None``: a head predicts every cell), with the intrinsics of the preprocessed images."""
    def coordinates(frames) -> tuple[torch.Tensor, np.ndarray, None]:
        prepared = [preprocess(load_frame_gray(f), f.K_33, cfg.preprocess) for f in frames]
        images = torch.stack([p[0] for p in prepared]).to(device)
        with torch.no_grad(), autocast(device, cfg.evaluate.resolved_precision(device)):
            sc_b3hw = head(encoder(images)).float()
        return sc_b3hw, np.stack([p[1] for p in prepared]), None
    return coordinates


def depth_coordinates(cfg, device: torch.device):
    """``coordinates(frames)`` like :func:`head_coordinates`, but the true scene coordinates of the
    preprocessed frames from their rendered depth (:func:`marepo.geometry.scene_coordinates_from_depth`;
    cells without depth are masked): the upper-bound ablation of ``benchmarks/accuracy.py``."""
    def coordinates(frames) -> tuple[torch.Tensor, np.ndarray, torch.Tensor]:
        require_depth(frames)
        maps, masks, Ks = [], [], []
        for f in frames:
            sample = original(load_frame_gray(f), f.K_33, f.pose_c2w_44, cfg.preprocess)
            sc_3hw, valid_hw = scene_coordinates_from_depth(load_frame_depth(f), f.K_33, f.pose_c2w_44,
                                                            sample.K_33, sample.pose_c2w_44, sample.mask_hw.shape)
            maps.append(sc_3hw)
            masks.append(valid_hw & sample.mask_hw)
            Ks.append(sample.K_33)
        return (torch.as_tensor(np.stack(maps), dtype=torch.float32, device=device),
                np.stack(Ks), torch.as_tensor(np.stack(masks)[:, None], device=device))
    return coordinates


def evaluate_scene(scene_dir: Path, layout: str, head, encoder, regressors: dict[str, torch.nn.Module],
                   cfg, device: torch.device) -> SceneResult:
    """Localise the query scan of one scene with ACE + RANSAC (if ``"ace"`` in ``cfg.evaluate.methods``)
    and each regressor of ``regressors`` (method name -> model); all methods share the coordinates."""
    scene = orient_scene(read_scene(scene_dir, layout), cfg.preprocess)
    return evaluate_frames(scene, head_coordinates(head, encoder, cfg, device), head.mean.reshape(1, 3).float(),
                           regressors, cfg, device)


def evaluate_frames(scene, coordinates, mean_13: torch.Tensor, regressors: dict[str, torch.nn.Module],
                    cfg, device: torch.device) -> SceneResult:
    """:func:`evaluate_scene` given the scene coordinates' source: ``coordinates(frames) -> (sc_b3hw
    world frame, K_b33, mask_b1hw or None)`` and the map mean ``mean_13`` the regressors are given.
    Masked cells are left out of RANSAC and of the regressors' attention."""
    ecfg = cfg.evaluate
    frames = scored_frames(scene, ecfg)
    if ecfg.max_frames:
        frames = frames[:ecfg.max_frames]
    methods = (["ace"] if "ace" in ecfg.methods else []) + list(regressors)
    poses = {m: np.zeros((len(frames), 4, 4)) for m in methods}
    confidence = {m: np.zeros(len(frames)) for m in methods}
    seconds = {m: 0.0 for m in methods}
    for start in progress(range(0, len(frames), ecfg.batch_size), f"evaluate {scene.scene_id}"):
        chunk = frames[start:start + ecfg.batch_size]
        t0 = time.perf_counter()
        sc_b3hw, K_n33, mask_b1hw = coordinates(chunk)
        K_b33 = torch.as_tensor(K_n33, dtype=torch.float32, device=device)
        shared = time.perf_counter() - t0
        if "ace" in methods:
            t0 = time.perf_counter()
            sc_cpu = sc_b3hw.cpu()
            if mask_b1hw is not None:
                sc_cpu = sc_cpu.masked_fill(~mask_b1hw.cpu(), float("nan"))  # relocalize skips non-finite cells
            for i, K_33 in enumerate(K_n33):
                poses["ace"][start + i], confidence["ace"][start + i] = relocalize(sc_cpu[i], K_33, cfg.ransac)
            seconds["ace"] += shared + time.perf_counter() - t0
        for name, model in regressors.items():
            t0 = time.perf_counter()
            with torch.no_grad():
                pose = model(sc_b3hw, K_b33, mask_b1hw, mean_13.to(device).expand(len(chunk), 3))
            poses[name][start:start + len(chunk)] = pose.double().cpu().numpy()
            seconds[name] += shared + time.perf_counter() - t0
            confidence[name][start:start + len(chunk)] = consistent_cells(sc_b3hw.cpu(), K_n33, mask_b1hw,
                                                                          poses[name][start:start + len(chunk)],
                                                                          cfg.ransac)
    if "constant" in ecfg.methods:
        constant_c2w_44 = mean_pose_c2w(np.stack([f.pose_c2w_44 for f in scene.scans[map_scan_index("orig")].frames]))
        poses["constant"] = np.broadcast_to(constant_c2w_44, (len(frames), 4, 4)).copy()
        confidence["constant"] = np.zeros(len(frames))
        seconds["constant"] = 0.0  # no computation per frame: no fps
    stored = [stored_camera(f) for f in frames]
    return SceneResult(scene.scene_id, [f.frame_id for f in frames], np.stack([f.pose_c2w_44 for f in frames]),
                       poses, seconds, [f.image_path.name for f in frames], [f.quarter_turns for f in frames],
                       confidence, np.stack([K for K, _ in stored]), np.array([size for _, size in stored]))


def scored_frames(scene, ecfg: EvaluateConfig) -> list:
    """The query frames evaluated: the leaderboard's subset on a Map-free scene unless ``all_frames``."""
    frames = scene.scans[query_scan_index("orig")].frames
    if scene.layout != MAPFREE_LAYOUT or ecfg.all_frames:
        return frames
    scored = set(scored_query_frames(scene.root))
    return [f for f in frames if f.image_path.relative_to(scene.root).as_posix() in scored]


def consistent_cells(sc_b3hw: torch.Tensor, K_b33: np.ndarray, mask_b1hw, poses_c2w_b44: np.ndarray,
                     ransac_cfg) -> np.ndarray:
    """Per frame, the valid cells whose coordinates reproject within the RANSAC threshold under the pose:
    the regressors' confidence, on the scale of ACE's inlier count."""
    counts = np.zeros(len(poses_c2w_b44))
    for i, pose in enumerate(poses_c2w_b44):
        if np.isfinite(pose).all():
            inside = reprojection_inliers(sc_b3hw[i], K_b33[i], pose, ransac_cfg.threshold_px, ransac_cfg.subsample)[0]
            if mask_b1hw is not None:
                inside &= mask_b1hw[i].cpu().numpy().reshape(-1)
            counts[i] = float(inside.sum())
    return counts


def _load(storage, key: str):
    return io.BytesIO(storage.read_bytes(key))


def table_markdown(report: dict) -> str:
    """The paper's table layout: median translation (cm) / rotation (deg) per scene and averaged, then
    the threshold percentages and frames per second (mean over scenes)."""
    methods = list(report["methods"])
    scenes = report["scenes"]
    head = "| method | " + " | ".join(scenes) + " | Avg. |"
    lines = ["Median error, translation (cm) / rotation (deg), per scene and averaged over scenes:", "",
             head, "|" + "---|" * (len(scenes) + 2)]
    for m in methods:
        per = {s["scene"]: s for s in report["methods"][m]["scenes"]}
        avg = report["methods"][m]["average"]
        cells = [f"{per[s]['median_t_m'] * 100:.1f} / {per[s]['median_r_deg']:.2f}" if s in per else "-" for s in scenes]
        lines.append(f"| {METHOD_NAMES[m]} | " + " | ".join(cells) +
                     f" | {avg['median_t_m'] * 100:.1f} / {avg['median_r_deg']:.2f} |")
    names = [n for n, _, _ in THRESHOLDS[:3]]
    lines += ["", "Frames within thresholds (%, mean over scenes) and throughput:", "",
              "| method | " + " | ".join(f"{n[:-4]} / 5°" for n in names) + " | fps |",
              "|" + "---|" * (len(names) + 2)]
    for m in methods:
        avg = report["methods"][m]["average"]
        fps = "-" if avg["fps"] is None else f"{avg['fps']:.1f}"
        lines.append(f"| {METHOD_NAMES[m]} | " + " | ".join(f"{avg['pct'][n]:.1f}" for n in names) + f" | {fps} |")
    lines += ["", "The Map-free leaderboard's numbers, pooled over the scenes (marepo.mapfree_metrics; metres, "
              "degrees, pixels):", "", "| method | " + " | ".join(METRIC_NAMES) + " |",
              "|" + "---|" * (len(METRIC_NAMES) + 1)]
    for m in methods:
        numbers = report["methods"][m]["mapfree"]["leaderboard"]
        lines.append(f"| {METHOD_NAMES[m]} | " + " | ".join(f"{numbers[n]:.3f}" for n in METRIC_NAMES) + " |")
    lines += ["", "Rows (each method localises the scored query frames of the held-out scenes):"]
    lines += [f"- {METHOD_NAMES[m]}: {METHOD_MEANINGS[m]}" for m in methods]
    if report.get("marepo_started_from"):
        lines.append(f"- marepo's training started from: {report['marepo_started_from']}")
    if report.get("marepo_selection"):
        lines.append(f"- marepo's checkpoint: {selection_line(report['marepo_selection'])}")
    lines += ["- columns: median camera-position (cm) / orientation (deg) error; % of query frames within "
              "both thresholds; fps = encoder + head + the method's solver on this device",
              f"How to read these numbers (what each row is, and what the small demo world can and cannot "
              f"show): {INTERPRETING_DOC}"]
    return "\n".join(lines) + "\n"


def selection_line(selection: dict) -> str:
    """Which checkpoint of its training the evaluated marepo is (``train.select``), in one line."""
    where = f"step {selection['global_step']} of {selection['last_step']}"
    if selection["global_step"] == 0:
        where += " (the start)"
    if selection["select"] != "best_val":
        return f"{where}, the last"
    return (f"{where}, the lowest validation error (train.val_scenes: median "
            f"{selection['val_median_t_m'] * 100:.1f} cm / {selection['val_median_r_deg']:.2f} deg)")


def run(cfg, run_storage, source: RunDatasets | None = None, out_storage=None) -> dict:
    """Evaluate every evaluation scene; writes ``eval/`` (see the module docstring) and returns the
    report. Idempotent: a finished evaluation (``eval/_SUCCESS``) is read back, not recomputed.
    ``out_storage`` (default ``run_storage``): where ``eval/`` goes, e.g. a folder per training of the
    run (benchmarks/study.py); heads, encoder and regressor are read from ``run_storage``."""
    out_storage = out_storage or run_storage
    success = f"{STAGE_FOLDER}/_SUCCESS"
    if out_storage.exists(success):
        return out_storage.read_json(f"{STAGE_FOLDER}/report.json")
    source = source or RunDatasets(cfg.run)
    _, eval_scenes = resolve_scenes(cfg.run, source)
    if not eval_scenes:
        raise ValueError("run.eval_scenes: no evaluation scenes configured")
    device = pick_device(cfg.evaluate.device)
    precision = cfg.evaluate.resolved_precision(device)
    precision_note = describe_precision(cfg.evaluate.precision, device, cuda_auto="fp32")
    log.info("evaluate: precision %s", precision_note)
    encoder = load_ace_encoder(_load(run_storage, ENCODER_KEY)).to(device).eval()
    trained, provenance = trained_regressors(cfg, run_storage, device, precision)
    results: list[SceneResult] = []
    for scene_id in eval_scenes:
        head = load_ace_head(_load(run_storage, head_key(scene_id, "orig"))).to(device).eval()
        regressors = dict(trained)
        if "marepo_s" in cfg.evaluate.methods and run_storage.exists(finetuned_key(scene_id)):
            regressors["marepo_s"] = ready(load_marepo_regressor(_load(run_storage, finetuned_key(scene_id))),
                                           device, precision)
        payload = source.unit_payload(cfg.run, scene_id)
        with open_scene(payload) as (scene_dir, _):
            results.append(evaluate_scene(scene_dir, payload["layout"], head, encoder, regressors, cfg, device))
    datasets = {d.name: d.scenes for d in cfg.run.eval_datasets}
    if cfg.run.eval_scenes:
        datasets = {Path(cfg.run.dataset).name or "dataset": list(cfg.run.eval_scenes), **datasets}
    report = write_outputs(out_storage, results, datasets, precision_note, provenance)
    outputs = [(_output_unit(key, eval_scenes), manifest_lib.object_record(out_storage, key))
               for key in output_keys(out_storage)]
    manifest_lib.write_outputs_manifest(out_storage, "evaluate", outputs, {
        "stage": "evaluate", "scenes": eval_scenes, "methods": list(report["methods"]), "precision": precision_note,
        "created": time.time()})
    return report


def trained_regressors(cfg, run_storage, device: torch.device, precision: Precision) -> tuple[dict, dict]:
    """The train stage's regressors the configured methods ask for (``marepo``; ``marepo_init`` where the
    training started from ``regressor.init``), on ``device`` at ``precision``, and marepo's provenance
    for the report (empty without marepo): ``marepo_started_from``, the line saying where its training
    started, and ``marepo_selection``, which checkpoint it is (``train.select``), where recorded."""
    regressors, provenance = {}, {}
    if "marepo" in cfg.evaluate.methods:
        trained_bytes = run_storage.read_bytes(regressor_key(cfg.train.name))
        regressors["marepo"] = load_marepo_regressor(io.BytesIO(trained_bytes))
        meta = checkpoint_meta(io.BytesIO(trained_bytes))
        provenance["marepo_started_from"] = meta.get(
            "started_from", "not recorded (trained before trainings recorded their start)")
        if meta.get("selection"):
            provenance["marepo_selection"] = meta["selection"]
    if "marepo_init" in cfg.evaluate.methods and cfg.regressor.init and run_storage.exists(init_key(cfg.train)):
        start = MarepoRegressor(cfg.regressor)
        start.load_state_dict(load_init(run_storage, cfg))
        regressors["marepo_init"] = start
    return {name: ready(model, device, precision) for name, model in regressors.items()}, provenance


def ready(model: torch.nn.Module, device: torch.device, precision: Precision) -> torch.nn.Module:
    """``model`` for inference: on ``device``, eval mode, forward passes at ``precision``."""
    model.to(device).eval().set_precision(precision)
    return model


def output_keys(run_storage) -> list[str]:
    """What :func:`write_outputs` wrote: report, table, pose files and plots."""
    return [f"{STAGE_FOLDER}/report.json", f"{STAGE_FOLDER}/table.md",
            *run_storage.list(f"{STAGE_FOLDER}/poses/"), *run_storage.list(f"{STAGE_FOLDER}/plots/")]


def _output_unit(key: str, scenes: list[str]) -> str:
    """The manifest unit of an output: its scene for a pose file, else ``report``."""
    scene = key.rsplit("/", 1)[-1].removesuffix(".txt")
    return scene if key.startswith(f"{STAGE_FOLDER}/poses/") and scene in scenes else "report"


def write_outputs(run_storage, results: list[SceneResult], datasets: dict[str, list[str]] | None = None,
                  precision: str = "fp32", provenance: dict | None = None) -> dict:
    """Write ``eval/`` from the scene results; ``datasets`` (name -> scenes) adds each dataset's own
    mean over its scenes (``by_dataset``), as the paper reports 7-Scenes and Wayspots apart; ``precision``
    says what the networks ran in; ``provenance`` (:func:`trained_regressors`) where the evaluated
    regressor's training started and which of its checkpoints it is."""
    methods = [m for m in METHOD_NAMES if any(m in r.poses_c2w for r in results)]
    report: dict = {"scenes": [r.scene for r in results], "datasets": datasets or {}, "precision": precision,
                    "methods": {}, **(provenance or {})}
    cdfs: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for m in methods:
        per_scene, t_all, r_all, mapfree = [], [], [], {}
        for r in results:
            if m not in r.poses_c2w:
                continue
            metrics, t_err, r_err = r.metrics(m)
            per_scene.append(metrics)
            t_all.append(t_err)
            r_all.append(r_err)
            native = r.native_poses(m)
            text = (ace_pose_lines(r.file_names, native, r.confidence["ace"], (t_err, r_err)) if m == "ace"
                    else marepo_pose_lines(r.file_names, native, (t_err, r_err)))
            mapfree[r.scene] = r.mapfree_frames(m)
            run_storage.write_bytes(f"{STAGE_FOLDER}/poses/{m}/{r.scene}.txt", text.encode())
        report["methods"][m] = {"scenes": [s.to_dict() for s in per_scene], "average": average_over_scenes(per_scene),
                                "by_dataset": {name: average_over_scenes([s for s in per_scene if s.scene in scenes])
                                               for name, scenes in (datasets or {}).items()
                                               if any(s.scene in scenes for s in per_scene)},
                                "mapfree": {"leaderboard": leaderboard(list(mapfree.values())),
                                            "scenes": {s: leaderboard([f]) for s, f in mapfree.items()}}}
        cdfs[METHOD_NAMES[m]] = (np.concatenate(t_all), np.concatenate(r_all))
    run_storage.write_json(f"{STAGE_FOLDER}/report.json", report)
    run_storage.write_bytes(f"{STAGE_FOLDER}/table.md", table_markdown(report).encode())
    run_storage.write_bytes(f"{STAGE_FOLDER}/plots/error_cdf.png", plots.error_cdf_png(cdfs, "query-scan errors"))
    for m in methods:
        tracks = {r.scene: (r.poses_c2w[m][:, :3, 3], r.poses_gt_c2w_n44[:, :3, 3]) for r in results if m in r.poses_c2w}
        run_storage.write_bytes(f"{STAGE_FOLDER}/plots/trajectories_{m}.png",
                                plots.trajectory_png(tracks, f"{METHOD_NAMES[m]}: estimated vs true"))
    return report
