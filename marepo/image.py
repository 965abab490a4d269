"""Image preprocessing as ACE does it: grayscale, shorter side to 480 px, ``(x/255 - 0.4) / 0.25``.

Differences from the reference, on purpose:

* Intrinsics are scaled by ``new_short / old_short`` (the reference uses the height, which is only
  right for landscape images); portrait Map-free frames 540x720 become 480x640 with ``f * 480/540``.
  One factor for both axes keeps ``fx == fy`` (DSAC*'s RANSAC requires it); the longer side is
  truncated to an integer as torchvision does, so the long-axis scale differs from it by < 1/long.
* Resizing uses OpenCV: ``INTER_AREA`` when shrinking (antialiased, like PIL's bilinear with
  antialias) and ``INTER_LINEAR`` when enlarging (scale augmentation up to 1.5x).
* Grayscale is ITU-R 601 luma (``0.299 R + 0.587 G + 0.114 B``) computed once on load, before the
  resize (the reference converts after resizing; the two differ by rounding only).

Orientation: the official marepo pipeline handles landscape frames only (its positional-encoding grid
is a fixed 480 x 640, its maps 60 x 80), so its Map-free data, the released Map-free heads and
``marepo.pt`` are portrait frames turned to landscape. ``orientation`` (:data:`Orientation`) says how
every portrait frame (height > width) is turned when read, by :func:`orient_scene` for dataset scenes
and :func:`orient_image` for loose images: the image (and depth), ``K_33`` and ``pose_c2w_44`` together
(:func:`marepo.geometry.quarter_turn_intrinsics`, :func:`marepo.geometry.quarter_turn_pose`):

* ``landscape_ccw`` (the default): 90 degrees counter-clockwise (the image's top edge becomes its left
  edge). The official conversion's direction is not published; circumstantial evidence (ACE's handling
  of Niantic's sideways-stored Wayspots frames, whose pixels follow the sensor) favours this one.
  Unverified until ``marepo datasets orientation`` is run with a released head.
* ``landscape_cw``: 90 degrees clockwise (this project's earlier ``landscape``);
* ``native``: frames as stored.

The two landscape directions differ by a 180 degree in-plane rotation: a head mapped one way sees the
other way's frames upside down. Poses written for the outside world (pose files, Map-free
submissions) are turned back to the stored camera (:func:`native_pose`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
import torch

from marepo.datasets.scene import DatasetError, Frame, Problem, Scan, Scene, load_depth
from marepo.geometry import quarter_turn_intrinsics, quarter_turn_pose

# Normalisation of the ACE encoder ("statistics of 7-Scenes").
ACE_MEAN = 0.4
ACE_STD = 0.25
Orientation = Literal["landscape_ccw", "landscape_cw", "native"]
# Clockwise quarter turns of a portrait frame under each orientation (negative: counter-clockwise).
PORTRAIT_TURNS = {"landscape_ccw": -1, "landscape_cw": 1, "native": 0}


@dataclass
class PreprocessConfig:
    """How frames are turned into encoder input."""

    short_side: int = 480  # shorter image side fed to the encoder (pixels)
    orientation: Orientation = "landscape_ccw"  # how portrait frames are turned when read (module docstring)

    def validate(self) -> None:
        if self.short_side < 8:
            raise ValueError(f"short_side: expected at least 8 pixels, got {self.short_side}")


def load_gray(path: Path | str) -> np.ndarray:
    """uint8 ``(H, W)`` ITU-R 601 luma of an image file; raises DatasetError naming the file."""
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise DatasetError([Problem(str(path), None, "unreadable or corrupt image")])
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)


def landscape_turns(width: int, height: int, cfg: PreprocessConfig) -> int:
    """Clockwise quarter turns a ``width x height`` frame gets when read (negative: counter-clockwise):
    :data:`PORTRAIT_TURNS` of the orientation for a portrait frame, else 0 (the rule every stage follows)."""
    return PORTRAIT_TURNS[cfg.orientation] if height > width else 0


def turn_frame(frame: Frame, turns: int) -> Frame:
    """``frame`` with its image turned ``turns`` more times clockwise (negative: counter-clockwise) on
    load; size, ``K_33`` and ``pose_c2w_44`` describe the turned image."""
    if turns % 4 == 0:
        return frame
    width, height = (frame.height, frame.width) if turns % 2 else (frame.width, frame.height)
    return dataclasses.replace(frame, width=width, height=height,
                               K_33=quarter_turn_intrinsics(frame.K_33, frame.width, frame.height, turns),
                               pose_c2w_44=quarter_turn_pose(frame.pose_c2w_44, turns),
                               quarter_turns=frame.quarter_turns + turns)


def orient_scene(scene: Scene, cfg: PreprocessConfig) -> Scene:
    """The scene as ACE and marepo see it under ``cfg.orientation`` (see the module docstring)."""
    scans = [Scan(name=scan.name, frames=[turn_frame(f, landscape_turns(f.width, f.height, cfg)) for f in scan.frames])
             for scan in scene.scans]
    return dataclasses.replace(scene, scans=scans)


def orient_image(gray_hw: np.ndarray, K_33: np.ndarray, cfg: PreprocessConfig) -> tuple[np.ndarray, np.ndarray, int]:
    """A loose image and its intrinsics under ``cfg.orientation``: ``(gray_hw, K_33, turns)``."""
    height, width = gray_hw.shape
    turns = landscape_turns(width, height, cfg)
    return turn_pixels(gray_hw, turns), quarter_turn_intrinsics(K_33, width, height, turns), turns


def stored_camera(frame: Frame) -> tuple[np.ndarray, tuple[int, int]]:
    """``(K_33, (width, height))`` of the stored image of a (possibly turned) frame."""
    size = (frame.height, frame.width) if frame.quarter_turns % 2 else (frame.width, frame.height)
    return quarter_turn_intrinsics(frame.K_33, frame.width, frame.height, -frame.quarter_turns), size


def native_pose(pose_c2w_44: np.ndarray, turns: int) -> np.ndarray:
    """A pose estimated for a turned image, turned back to the camera of the stored image."""
    return quarter_turn_pose(pose_c2w_44, -turns)


def turn_pixels(array_hw: np.ndarray, turns: int) -> np.ndarray:
    """``array_hw`` turned ``turns`` x 90 degrees clockwise (pixel ``(u, v)`` -> ``(H - v, u)``;
    negative: counter-clockwise)."""
    return np.ascontiguousarray(np.rot90(array_hw, -turns)) if turns % 4 else array_hw


def load_frame_gray(frame: Frame) -> np.ndarray:
    """uint8 ``(H, W)`` luma of a dataset frame as ACE sees it (turned as ``frame.quarter_turns`` says)."""
    return turn_pixels(load_gray(frame.image_path), frame.quarter_turns)


def load_frame_depth(frame: Frame) -> np.ndarray:
    """float32 ``(H, W)`` z-depth (metres, 0 = none) of a dataset frame, turned like its image."""
    return turn_pixels(load_depth(frame.depth_path), frame.quarter_turns)


def resized_size(width: int, height: int, short_side: int) -> tuple[int, int]:
    """``(width, height)`` after scaling the shorter side to ``short_side`` (longer side truncated)."""
    if width <= height:
        return short_side, int(short_side * height / width)
    return int(short_side * width / height), short_side


def preprocess(gray_hw: np.ndarray, K_33: np.ndarray, cfg: PreprocessConfig,
               short_side: int | None = None) -> tuple[torch.Tensor, np.ndarray]:
    """Encoder input ``image_1hw`` (float32, normalised) and the intrinsics ``K_33`` of the resized image.

    ``short_side`` overrides ``cfg.short_side`` for one call (ACE's scale augmentation).
    """
    gray_hw = np.asarray(gray_hw)
    if gray_hw.ndim != 2 or gray_hw.dtype != np.uint8:
        raise ValueError(f"gray_hw: expected a uint8 (H, W) image, got {gray_hw.dtype} {gray_hw.shape}")
    K_33 = np.asarray(K_33, dtype=np.float64)
    if K_33.shape != (3, 3):
        raise ValueError(f"K_33: expected shape (3, 3), got {K_33.shape}")
    target = cfg.short_side if short_side is None else int(short_side)
    if target < 8:
        raise ValueError(f"short_side: expected at least 8 pixels, got {target}")
    height, width = gray_hw.shape
    new_w, new_h = resized_size(width, height, target)
    if (new_w, new_h) != (width, height):
        shrink = new_w * new_h < width * height
        gray_hw = cv2.resize(gray_hw, (new_w, new_h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    scale = target / min(width, height)
    K_scaled = K_33.copy()
    K_scaled[:2, :] *= scale
    image = torch.from_numpy(gray_hw.astype(np.float32) / 255.0)
    image_1hw = ((image - ACE_MEAN) / ACE_STD).unsqueeze(0)
    return image_1hw, K_scaled
