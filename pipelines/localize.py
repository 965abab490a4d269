"""Poses for a folder of new images from a map (ACE head) and a regressor: ``marepo localize``.

Intrinsics come from one of:

* a Map-free ``intrinsics.txt`` (``frame_path fx fy cx cy width height`` per image; matched by file
  name, so ``seq1/frame_00000.jpg`` matches ``frame_00000.jpg`` in the folder);
* a file holding a single 3x3 matrix (9 numbers) or a single focal length, used for every image;
* ``focal``: fx = fy = focal, principal point at the image centre ``(W/2, H/2)`` (ACE's default).

Writes ``poses.txt`` (reference format: ``name qw qx qy qz tx ty tz``, world-to-camera) and
``submission.txt`` (Map-free: ``frame_path qw qx qy qz tx ty tz confidence``, world-to-camera; the
regressor gives no confidence, so it is 1 for every finite pose and 0 for a failed one).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch

from marepo.checkpoints import load_ace_encoder, load_ace_head
from marepo.device import pick_device
from marepo.geometry import make_K
from marepo.image import PreprocessConfig, load_gray
from marepo.inference import localize_images
from marepo.regressor.checkpoint import load_marepo_regressor
from pipelines.pose_files import mapfree_submission_lines, reference_pose_lines

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")


def list_images(images_dir: Path) -> list[Path]:
    """The folder's images, sorted; ``*.depth.png`` depth maps (synthetic datasets) are not images."""
    images = sorted(p for p in Path(images_dir).iterdir()
                    if p.suffix.lower() in IMAGE_SUFFIXES and not p.stem.endswith(".depth"))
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
    by_name: dict[str, np.ndarray] = {}
    for n, fields in rows:
        if len(fields) != 7 or not all(_is_number(v) for v in fields[1:]):
            raise ValueError(f"{path}:{n}: expected 'frame_path fx fy cx cy width height', got {' '.join(fields)!r}")
        fx, fy, cx, cy = (float(v) for v in fields[1:5])
        by_name[Path(fields[0]).name] = make_K(fx, fy, cx, cy)
    missing = [image.name for image in images if image.name not in by_name]
    if missing:
        raise ValueError(f"{path}: no intrinsics for {missing[:5]}{' ...' if len(missing) > 5 else ''}")
    return [by_name[image.name] for image in images]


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


def default_encoder_path(head_path: Path) -> Path:
    """The encoder of the run a head came from: ``<run>/heads/<scene>/<dir>.pt`` -> ``<run>/encoder/encoder.pt``."""
    return Path(head_path).resolve().parents[2] / "encoder" / "encoder.pt"


def localize_folder(images_dir: Path, head_path: Path, regressor_path: Path, out_dir: Path,
                    intrinsics_path: Path | None = None, focal: float | None = None,
                    encoder_path: Path | None = None, preprocess_cfg: PreprocessConfig | None = None,
                    batch_size: int = 8, device: str = "auto") -> dict[str, Path]:
    """Localise every image of ``images_dir``; returns the paths written (``poses``, ``submission``)."""
    if (intrinsics_path is None) == (focal is None):
        raise ValueError("give exactly one of an intrinsics file or a focal length")
    images = list_images(images_dir)
    K_33s = read_intrinsics(intrinsics_path, images) if intrinsics_path else [_focal_K(focal, i) for i in images]
    encoder_path = Path(encoder_path) if encoder_path else default_encoder_path(head_path)
    for what, path in (("encoder", encoder_path), ("head", head_path), ("regressor", regressor_path)):
        if not Path(path).is_file():
            raise FileNotFoundError(f"{path}: no such {what} file")
    dev = pick_device(device)
    encoder = load_ace_encoder(encoder_path)
    head = load_ace_head(head_path)
    regressor = load_marepo_regressor(regressor_path)
    with torch.no_grad():
        poses_c2w = localize_images(images, K_33s, encoder, head, regressor, preprocess_cfg or PreprocessConfig(),
                                    batch_size=batch_size, device=dev)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    names = [image.name for image in images]
    finite = np.isfinite(poses_c2w).all(axis=(1, 2))
    written = {"poses": out_dir / "poses.txt", "submission": out_dir / "submission.txt"}
    written["poses"].write_text(reference_pose_lines(names, poses_c2w))
    written["submission"].write_text(mapfree_submission_lines(
        [f"{Path(images_dir).name}/{n}" for n in names], poses_c2w, finite.astype(np.float64)))
    log.info("localised %d images (%d failed) -> %s", len(images), int((~finite).sum()), out_dir)
    return written
