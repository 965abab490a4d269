"""Render synthetic scenes into the official Map-free or DSAC* layout, idempotently.

Scene ``i`` (id ``sXXXXX``) depends only on ``(cfg.seed, i)`` and the settings, so scenes can be made in
any order or in parallel and the same settings give byte-identical files. A scene is rendered into a
hidden temporary folder and renamed into place with a completion marker (``.synth.json``) holding the
settings' fingerprint; a scene whose marker matches is skipped, any other content is replaced.

The written world frame is the camera of the first mapping frame (identity pose, as Map-free's
reference frame); the renderer's internal frame (z up, courtyard or room centre) is not exposed.
"""

from __future__ import annotations

import json
import logging
import multiprocessing
import shutil
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from marepo.datasets import LAYOUTS
from marepo.datasets.scene import Frame, Scan, Scene
from marepo.datasets.synth.config import SynthConfig
from marepo.datasets.synth.indoor import build_room
from marepo.datasets.synth.raycast import Lighting, render
from marepo.datasets.synth.trajectory import revisit_scan_poses, scan_poses
from marepo.datasets.synth.world import build_world
from marepo.geometry import invert_pose, make_K
from marepo.logs import progress

log = logging.getLogger(__name__)
MARKER = ".synth.json"


def scene_id(index: int) -> str:
    return f"s{index:05d}"


def is_complete(scene_root: Path, fingerprint: str) -> bool:
    marker = Path(scene_root) / MARKER
    try:
        return json.loads(marker.read_text()).get("fingerprint") == fingerprint
    except (OSError, ValueError):
        return False


def _encode(path: Path, ext: str, image: np.ndarray, params: list[int]) -> None:
    import cv2

    ok, buf = cv2.imencode(ext, image, params)
    if not ok:
        raise OSError(f"{path}: could not encode image")
    path.write_bytes(buf.tobytes())


def generate_scene(cfg: SynthConfig, layout: str, out_root: Path | str, index: int) -> Path:
    """Render scene ``index`` into ``out_root/sXXXXX`` unless it is already complete; returns its folder."""
    import cv2

    module = LAYOUTS[layout]
    out_root = Path(out_root)
    final = out_root / scene_id(index)
    fingerprint = cfg.scene_fingerprint(layout, index)
    if is_complete(final, fingerprint):
        return final
    tmp = out_root / f".tmp-{scene_id(index)}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)

    seeds = np.random.SeedSequence([cfg.seed, index]).spawn(4)
    world_rng, path_rng, light_rng, cam_rng = (np.random.default_rng(s) for s in seeds)
    if cfg.world == "indoor":
        world = build_room(world_rng, cfg.objects)
        scans_c2w = revisit_scan_poses(path_rng, world, cfg.frames_per_scan)
        lighting = Lighting.indoor
    else:
        world = build_world(world_rng, cfg.extent_m, cfg.objects)
        scans_c2w = scan_poses(path_rng, world, cfg.frames_per_scan)
        lighting = Lighting.random
    light0 = lighting(light_rng)
    lights = [light0, lighting(light_rng, like=light0) if cfg.relight_query else light0]
    width, height = cfg.image_size(layout)
    focal = min(width, height) * float(cam_rng.uniform(1.0, 1.25))
    K_33 = make_K(focal, focal, width / 2.0, height / 2.0)
    to_reference = invert_pose(scans_c2w[0][0])

    scene = Scene(scene_id=scene_id(index), layout=layout, root=tmp)
    jpeg = [cv2.IMWRITE_JPEG_QUALITY, cfg.jpeg_quality]
    for scan_index, (poses_c2w, light) in enumerate(zip(scans_c2w, lights)):
        scan = Scan(name=module.SCAN_NAMES[scan_index])
        for frame_index, pose_c2w in enumerate(poses_c2w):
            noise_rng = np.random.default_rng([cfg.seed, index, scan_index, frame_index])
            rgb, depth = render(world, K_33, pose_c2w, width, height, light, noise_rng,
                                sensor_noise=cfg.sensor_noise, supersample=cfg.supersample)
            image_path, depth_path = module.frame_files(tmp, scan_index, frame_index)
            image_path.parent.mkdir(parents=True, exist_ok=True)
            _encode(image_path, ".jpg", rgb[..., ::-1], jpeg)
            if cfg.write_depth:
                depth_path.parent.mkdir(parents=True, exist_ok=True)
                # Beyond 65.534 m: 65535, which reads back as no depth (7-Scenes' mark, load_depth).
                depth_mm = np.clip(np.rint(depth * 1000.0), 0, 65535).astype(np.uint16)
                _encode(depth_path, ".png", depth_mm, [cv2.IMWRITE_PNG_COMPRESSION, 3])
            scan.frames.append(Frame(frame_id=image_path.stem, image_path=image_path, width=width, height=height,
                                     K_33=K_33, pose_c2w_44=to_reference @ pose_c2w,
                                     depth_path=depth_path if cfg.write_depth else None))
        scene.scans.append(scan)
    if layout == "dsac":
        module.write_metadata(scene, calibration=cfg.calibration)
    else:
        module.write_metadata(scene)
    (tmp / MARKER).write_text(json.dumps({"fingerprint": fingerprint, "scene": scene_id(index),
                                          "frames_per_scan": cfg.frames_per_scan}) + "\n")
    shutil.rmtree(final, ignore_errors=True)
    tmp.rename(final)
    return final


def _generate_one(args) -> str:
    cfg, layout, out_root, index = args
    return str(generate_scene(cfg, layout, out_root, index))


def scenes_to_render(cfg: SynthConfig, layout: str, out_root: Path | str) -> list[int]:
    """The indices of ``cfg``'s scenes not yet complete (with these settings) under ``out_root``."""
    return [i for i in range(cfg.scenes)
            if not is_complete(Path(out_root) / scene_id(i), cfg.scene_fingerprint(layout, i))]


def generate_dataset(cfg: SynthConfig, layout: str, out_root: Path | str, workers: int = 1) -> Path:
    """Render all ``cfg.scenes`` scenes (complete ones are skipped); returns ``out_root``."""
    if layout not in LAYOUTS:
        raise ValueError(f"layout: expected one of {', '.join(LAYOUTS)}, got {layout!r}")
    out_root = Path(out_root)
    out_root.mkdir(parents=True, exist_ok=True)
    todo = scenes_to_render(cfg, layout, out_root)
    if not todo:
        log.info("synth: all %d scenes in %s are complete", cfg.scenes, out_root)
        return out_root
    log.info("synth: rendering %d of %d scenes into %s (%d workers)", len(todo), cfg.scenes, out_root, workers)
    jobs = [(cfg, layout, out_root, i) for i in todo]
    if workers <= 1:
        for job in progress(jobs, "synth scenes"):
            _generate_one(job)
    else:
        # spawn, not fork: a caller with threads (a Ray driver, an MLflow client) deadlocks forked children.
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=workers, initializer=_single_thread, mp_context=ctx) as pool:
            for _ in progress(pool.map(_generate_one, jobs), "synth scenes", total=len(jobs)):
                pass
    return out_root


def _single_thread() -> None:
    import cv2

    cv2.setNumThreads(1)
