"""Which way a head's mapping frames were turned: ``marepo datasets orientation``.

The official conversion of Map-free's portrait frames to landscape is not published (see
:mod:`marepo.image`). A head answers it: its scene coordinates agree with the ground-truth poses only
for images turned the way it was mapped. For each orientation the scene's mapping frames are read
turned that way (image, ``K`` and pose together, :func:`marepo.image.orient_scene`), the encoder and
head predict scene coordinates, and the share of cells that reproject within ``threshold_px`` of
their cell centre under the frame's ground-truth pose is measured; the best share names the direction
the head was trained with. The two landscape directions differ by a 180 degree in-plane rotation, so a
head sees the wrong one upside down and its share collapses.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from marepo.ace.quality import reprojection_inliers
from marepo.datasets import read_scene
from marepo.geometry import ACE_SUBSAMPLE
from marepo.image import PORTRAIT_TURNS, PreprocessConfig, load_frame_gray, orient_scene, preprocess

MAPPING_SCAN = 0


@dataclass
class OrientationCheck:
    """Share of consistent cells per orientation, over ``frames`` mapping frames."""

    shares: dict[str, float]
    frames: int
    threshold_px: float

    @property
    def trained_with(self) -> str:
        return max(self.shares, key=self.shares.get)


def _share(frames, encoder: torch.nn.Module, head: torch.nn.Module, cfg: PreprocessConfig, threshold_px: float,
           device: torch.device) -> float:
    inside = total = 0
    for frame in frames:
        image_1hw, K_33 = preprocess(load_frame_gray(frame), frame.K_33, cfg)
        with torch.no_grad():
            sc_3hw = head(encoder(image_1hw[None].to(device)))[0].float().cpu()
        inliers_n, _ = reprojection_inliers(sc_3hw, K_33, frame.pose_c2w_44, threshold_px, ACE_SUBSAMPLE)
        inside += int(inliers_n.sum())
        total += inliers_n.size
    return inside / total


def check_orientation(scene_dir: Path | str, encoder: torch.nn.Module, head: torch.nn.Module, short_side: int = 480,
                      max_frames: int = 20, threshold_px: float = 10.0,
                      device: torch.device = torch.device("cpu")) -> OrientationCheck:
    """The share of consistent cells under every orientation (:data:`marepo.image.PORTRAIT_TURNS`) on up
    to ``max_frames`` mapping frames of the scene, spread evenly; the scene's frames must be portrait."""
    scene = read_scene(scene_dir)
    stored = scene.scans[MAPPING_SCAN].frames
    if not stored or not all(f.height > f.width for f in stored):
        raise ValueError(f"{scene_dir}: the orientation check needs portrait mapping frames (height > width), "
                         f"as Map-free's; these are {stored[0].width}x{stored[0].height} (or none)"
                         if stored else f"{scene_dir}: no mapping frames")
    picked = np.unique(np.linspace(0, len(stored) - 1, min(max_frames, len(stored))).round().astype(int))
    encoder, head = encoder.to(device).eval(), head.to(device).eval()
    shares = {}
    for orientation in PORTRAIT_TURNS:
        cfg = PreprocessConfig(short_side=short_side, orientation=orientation)
        frames = orient_scene(scene, cfg).scans[MAPPING_SCAN].frames
        shares[orientation] = _share([frames[i] for i in picked], encoder, head, cfg, threshold_px, device)
    return OrientationCheck(shares, len(picked), threshold_px)
