"""Poses for a folder of new images from a map (ACE head) and a regressor: ``marepo localize``.

Intrinsics come from one of:

* a Map-free ``intrinsics.txt`` (``frame_path fx fy cx cy width height`` per image, ``frame_path``
  relative to the scene folder that holds the file): an image under that folder is matched by its path
  relative to it (``seq0/`` and ``seq1/`` reuse file names, so the bare name is not enough); an image
  elsewhere by its file name, refused when two lines share it;
* a file holding a single 3x3 matrix (9 numbers) or a single focal length, used for every image;
* ``focal``: fx = fy = focal, principal point at the image centre ``(W/2, H/2)`` (ACE's default).

How images are read and run (:class:`LocalizeSettings`: the preprocess section, e.g. ``short_side`` and
``orientation``, the encoder + head precision, the encoder file and RANSAC's settings) comes from the run the
head belongs to, ``<run>/heads/<scene>/<dir>.pt`` beside ``<run>/config.yaml`` (the values its evaluate stage
used, so the poses are the same), unless given explicitly; a head outside a run needs every one of them
given. Portrait images are turned to landscape before the networks see them under ``orientation:
landscape``; every pose written is that of the stored image's camera.

Writes ``poses.txt`` in the official format of the method (``method="marepo"``: marepo's 10 fields,
``"ace"``: ACE's 11 fields with the inlier count; :mod:`pipelines.stages.pose_files`; errors ``nan``, no
ground truth here) and ``submission.txt`` (Map-free: ``frame_path qw qx qy qz tx ty tz confidence``,
world-to-camera; a frame without an estimate has no line, and the count left out is logged).
``mapfree_submission`` adds the scene's ``pose_sXXXXX.txt`` to a Map-free
leaderboard zip (created, or updated in place: one run per scene fills it). Confidence: ACE's inlier
count, for marepo the cells consistent with the regressed pose (:func:`marepo.inference.estimate_poses`).
"""

from __future__ import annotations

import dataclasses
import logging
import os
import re
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import yaml

from marepo.ace.ransac import RansacConfig
from marepo.checkpoints import load_ace_encoder, load_ace_head
from marepo.config import ConfigError, from_dict
from marepo.datasets.mapfree import is_depth_file
from marepo.device import Precision, pick_device
from marepo.geometry import make_K
from marepo.image import PreprocessConfig, load_gray
from marepo.inference import estimate_poses
from marepo.regressor.checkpoint import load_marepo_regressor
from pipelines.stages.evaluate import EvaluateConfig, inference_precision
from pipelines.stages.generate import ENCODER_KEY
from pipelines.stages.pose_files import ace_pose_lines, mapfree_submission_lines, marepo_pose_lines
from pipelines.store.run_config import CONFIG_KEY

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
METHODS = ("marepo", "ace")
MAPFREE_SCENE = re.compile(r"^s\d{5}$")


def list_images(images_dir: Path) -> list[Path]:
    """The folder's images, sorted; depth maps (Map-free's ``frame_NNNNN.<any suffix>.png``) are not images."""
    images = sorted(p for p in Path(images_dir).iterdir()
                    if p.suffix.lower() in IMAGE_SUFFIXES and not is_depth_file(p.name))
    if not images:
        raise FileNotFoundError(f"{images_dir}: no images ({', '.join(IMAGE_SUFFIXES)})")
    return images


def read_intrinsics(path: Path, images: list[Path]) -> list[np.ndarray]:
    """``K_33`` per image from an intrinsics file (see the module docstring); errors name file and line."""
    rows = [(n, line.split()) for n, line in enumerate(Path(path).read_text().splitlines(), 1)
            if line.strip() and not line.lstrip().startswith("#")]
    if not rows:
        raise ValueError(f"{path}: empty intrinsics file")
    numbers_only = all(_is_number(v) for _, fields in rows for v in fields)
    if numbers_only:
        values = [float(v) for _, fields in rows for v in fields]
        if len(values) == 9:
            K = np.array(values).reshape(3, 3)
            if not np.allclose(K[2], [0, 0, 1]):
                raise ValueError(f"{path}: a 3x3 intrinsics matrix must end with the row 0 0 1, got {K[2]}")
            return [K] * len(images)
        if len(values) == 1:
            return [_focal_K(values[0], image) for image in images]
        raise ValueError(f"{path}: expected 9 numbers (a 3x3 K) or 1 (a focal length), got {len(values)}")
    by_path: dict[str, tuple[int, np.ndarray]] = {}
    for n, fields in rows:
        if len(fields) != 7 or not all(_is_number(v) for v in fields[1:]):
            raise ValueError(f"{path}:{n}: expected 'frame_path fx fy cx cy width height', got {' '.join(fields)!r}")
        if fields[0] in by_path:
            raise ValueError(f"{path}:{n}: duplicate frame path {fields[0]!r} (first at line {by_path[fields[0]][0]})")
        fx, fy, cx, cy = (float(v) for v in fields[1:5])
        by_path[fields[0]] = (n, make_K(fx, fy, cx, cy))
    scene_root = Path(path).resolve().parent
    Ks, missing = [], []
    for image in images:
        match = _match_line(path, scene_root, image, by_path)
        if match is None:
            missing.append(image.name)
        else:
            Ks.append(by_path[match][1])
    if missing:
        raise ValueError(f"{path}: no intrinsics for {missing[:5]}{' ...' if len(missing) > 5 else ''}")
    return Ks


def _match_line(path: Path, scene_root: Path, image: Path, by_path: dict[str, tuple[int, np.ndarray]]) -> str | None:
    """The frame path of ``image``'s line: its path relative to the scene where it lies under it, else
    its file name, which must then be unique in the file."""
    try:
        rel = image.resolve().relative_to(scene_root).as_posix()
    except ValueError:
        rel = None
    if rel is not None:
        return rel if rel in by_path else None
    same_name = [p for p in by_path if Path(p).name == image.name]
    if len(same_name) > 1:
        a, b = same_name[:2]
        raise ValueError(f"{path}: image {image} is not under the scene folder {scene_root} and its name matches "
                         f"line {by_path[a][0]} ({a}) and line {by_path[b][0]} ({b}); give the images "
                         f"from inside the scene folder so that their paths relative to it decide")
    return same_name[0] if same_name else None


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _focal_K(focal: float, image: Path) -> np.ndarray:
    if focal <= 0:
        raise ValueError(f"focal: expected > 0, got {focal}")
    h, w = load_gray(image).shape
    return make_K(focal, focal, w / 2.0, h / 2.0)


# The settings a run gives a head, with the ``marepo localize`` flag that gives each explicitly.
SETTING_FLAGS = {"short_side": "--short-side", "orientation": "--orientation", "precision": "--precision",
                 "encoder": "--encoder"}


@dataclass(frozen=True)
class LocalizeSettings:
    """How the images are read and run, and where each setting came from (``sources``: setting -> the
    flag, or the run's config / encoder file)."""

    preprocess: PreprocessConfig
    precision: Precision
    encoder: Path
    ransac: RansacConfig
    sources: dict[str, str]

    def describe(self) -> list[str]:
        """One ``setting: value (source)`` line per setting, as ``marepo localize`` prints them."""
        values = {"short_side": self.preprocess.short_side, "orientation": self.preprocess.orientation,
                  "precision": self.precision, "encoder": self.encoder}
        return [f"{name}: {value} ({self.sources[name]})" for name, value in values.items()] + [
            f"ransac: {self.sources['ransac']}"]


def run_folder_of(head_path: Path) -> Path | None:
    """The run a head belongs to: ``<run>`` of ``<run>/heads/<scene>/<dir>.pt`` when ``<run>/config.yaml``
    exists, else None."""
    head = Path(head_path).resolve()
    if len(head.parents) < 3 or head.parents[1].name != "heads":
        return None
    run = head.parents[2]
    return run if (run / CONFIG_KEY).is_file() else None


def default_encoder_path(head_path: Path) -> Path:
    """The encoder of the run a head came from: ``<run>/heads/<scene>/<dir>.pt`` -> ``<run>/encoder/encoder.pt``;
    a FileNotFoundError that asks for ``--encoder`` for a head outside a run folder or a run without it."""
    folders = Path(head_path).resolve().parents
    if len(folders) < 3 or folders[1].name != "heads":
        raise FileNotFoundError(f"{head_path}: not in a run folder (<run>/heads/<scene>/<name>.pt), so there is "
                                "no run encoder to use: pass --encoder with the encoder the head was mapped with")
    encoder = folders[2] / ENCODER_KEY
    if not encoder.is_file():
        raise FileNotFoundError(f"{encoder}: no such encoder file (the encoder of the run of {head_path}); "
                                "pass --encoder with the encoder the head was mapped with")
    return encoder


def _run_values(run: Path) -> tuple[dict, RansacConfig]:
    """The localize settings of a run's ``config.yaml`` (``preprocess``, ``evaluate.precision``,
    ``ransac``, the run's encoder): the values its evaluate stage used."""
    where = run / CONFIG_KEY
    try:
        saved = yaml.safe_load(where.read_text()) or {}
        preprocess = from_dict(PreprocessConfig, saved.get("preprocess") or {}, "preprocess")
        precision = from_dict(EvaluateConfig, saved.get("evaluate") or {}, "evaluate").precision
        ransac = from_dict(RansacConfig, saved.get("ransac") or {}, "ransac")
    except (yaml.YAMLError, ConfigError, AttributeError, TypeError) as exc:
        raise ValueError(f"{where}: the run's config, read for the head's settings, is unreadable ({exc}); "
                         f"give {', '.join(SETTING_FLAGS.values())} explicitly") from None
    return {"preprocess": preprocess, "precision": precision}, ransac


def resolve_settings(head_path: Path, short_side: int | None = None, orientation: str | None = None,
                     precision: Precision | None = None, encoder: Path | None = None) -> LocalizeSettings:
    """The settings for a head (see the module docstring): each given value, else its run's."""
    given = {"short_side": short_side, "orientation": orientation, "precision": precision, "encoder": encoder}
    if not Path(head_path).is_file():  # before its run: a mistyped head is named, not what its run lacks
        raise FileNotFoundError(f"{head_path}: no such head file")
    run = run_folder_of(head_path)
    if run is None:
        missing = [SETTING_FLAGS[name] for name, value in given.items() if value is None]
        if missing:
            raise ValueError(f"{head_path}: not in a run folder (<run>/heads/<scene>/<dir>.pt beside "
                             f"<run>/{CONFIG_KEY}), so what a run would give must be passed: {', '.join(missing)} "
                             "(the values the head was mapped with)")
        return LocalizeSettings(PreprocessConfig(short_side=short_side, orientation=orientation), precision,
                                Path(encoder), RansacConfig(),
                                {**{name: SETTING_FLAGS[name] for name in given}, "ransac": "defaults (no run)"})
    values, ransac = _run_values(run)
    config = str(run / CONFIG_KEY)
    sources = {name: SETTING_FLAGS[name] if value is not None else config for name, value in given.items()}
    if encoder is None:
        sources["encoder"] = "the run's encoder"
    sources["ransac"] = f"the run's, {config}"
    preprocess = dataclasses.replace(values["preprocess"], **{k: given[k] for k in ("short_side", "orientation")
                                                              if given[k] is not None})
    preprocess.validate()
    return LocalizeSettings(preprocess, precision or values["precision"], Path(encoder or default_encoder_path(head_path)),
                            ransac, sources)


def mapfree_scene_id(images_dir: Path) -> str:
    """The Map-free scene of a scan folder ``.../sXXXXX/seq1``; a clear error for anything else."""
    scene = Path(images_dir).resolve().parent.name
    if not MAPFREE_SCENE.match(scene):
        raise ValueError(f"{images_dir}: a Map-free submission needs the images of a scan folder "
                         f"<scene>/seq1 with a scene named sXXXXX, got scene {scene!r}")
    return scene


def add_to_submission(zip_path: Path, scene: str, text: str) -> None:
    """Put ``pose_<scene>.txt`` into the Map-free submission zip (replacing an earlier one), atomically."""
    zip_path = Path(zip_path)
    zip_path.parent.mkdir(parents=True, exist_ok=True)
    entries: dict[str, bytes] = {}
    if zip_path.exists():
        try:
            with zipfile.ZipFile(zip_path) as old:
                entries = {name: old.read(name) for name in old.namelist()}
        except zipfile.BadZipFile as exc:
            raise ValueError(f"{zip_path}: exists but is not a zip file ({exc}); not overwritten") from None
    entries[f"pose_{scene}.txt"] = text.encode()
    fd, tmp = tempfile.mkstemp(dir=zip_path.parent, prefix=f".{zip_path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh, zipfile.ZipFile(fh, "w", zipfile.ZIP_DEFLATED) as out:
            for name in sorted(entries):
                out.writestr(name, entries[name])
        os.replace(tmp, zip_path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def localize_folder(images_dir: Path, head_path: Path, regressor_path: Path | None, out_dir: Path,
                    settings: LocalizeSettings, intrinsics_path: Path | None = None, focal: float | None = None,
                    batch_size: int = 8, device: str = "auto", method: str = "marepo",
                    mapfree_submission: Path | None = None) -> dict[str, Path]:
    """Localise every image of ``images_dir`` with ``settings`` (:func:`resolve_settings`); returns the
    paths written (``poses``, ``submission``, and ``mapfree_submission`` when asked)."""
    if (intrinsics_path is None) == (focal is None):
        raise ValueError("give exactly one of an intrinsics file or a focal length")
    if method not in METHODS:
        raise ValueError(f"method: expected one of {', '.join(METHODS)}, got {method!r}")
    if (regressor_path is None) != (method == "ace"):
        raise ValueError("method marepo needs a regressor file; method ace (RANSAC) takes none")
    scene = mapfree_scene_id(images_dir) if mapfree_submission else None
    images = list_images(images_dir)
    K_33s = read_intrinsics(intrinsics_path, images) if intrinsics_path else [_focal_K(focal, i) for i in images]
    # The head first: the run's encoder is found from it.
    files = (("head", head_path),) + ((("regressor", regressor_path),) if regressor_path else ()) + (
        ("encoder", settings.encoder),)
    for what, path in files:
        if not Path(path).is_file():
            raise FileNotFoundError(f"{path}: no such {what} file")
    dev = pick_device(device)
    precision = inference_precision(settings.precision, dev)
    encoder = load_ace_encoder(settings.encoder)
    head = load_ace_head(head_path)
    regressor = load_marepo_regressor(regressor_path) if regressor_path else None
    if regressor is not None:
        regressor.set_precision(precision)  # as the evaluate stage runs it
    with torch.no_grad():
        result = estimate_poses(images, K_33s, encoder, head, regressor, settings.preprocess, settings.ransac,
                                batch_size=batch_size, device=dev, precision=precision)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    names = [image.name for image in images]
    poses_c2w = result.poses_c2w_n44
    written = {"poses": out_dir / "poses.txt", "submission": out_dir / "submission.txt"}
    written["poses"].write_text(ace_pose_lines(names, poses_c2w, result.confidence_n) if method == "ace"
                                else marepo_pose_lines(names, poses_c2w))
    submission = mapfree_submission_lines([f"{Path(images_dir).name}/{n}" for n in names], poses_c2w,
                                          result.confidence_n)
    written["submission"].write_text(submission)
    if mapfree_submission:
        add_to_submission(mapfree_submission, scene, submission)
        written["mapfree_submission"] = Path(mapfree_submission)
    failed = int((~np.isfinite(poses_c2w).all(axis=(1, 2))).sum())
    log.log(logging.WARNING if failed else logging.INFO,
            "localised %d images -> %s; %d without an estimate, left out of submission.txt%s", len(images), out_dir,
            failed, f" and {mapfree_submission}" if mapfree_submission else "")
    return written
