"""Dataset validation: every problem of every scene, with file and line.

:func:`validate_dataset` runs the readers' own checks (so a scene that validates also reads) and then
decodes every image and depth map, which the readers skip for speed: corrupt pixel data and image sizes
that differ from the calibration are only found here. :func:`validation_report` also says what was
checked: per split, the scenes and frames read and every note of the readers (e.g. the test split's
queries without ground truth, left out).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from marepo.datasets import LAYOUTS, discovery, local_names, parse_scene
from marepo.datasets.scene import Problem, Scene, SceneFiles


def _decode_problems(scene: Scene) -> list[Problem]:
    problems = []
    for scan in scene.scans:
        for frame in scan.frames:
            data = frame.image_path.read_bytes()
            # libjpeg decodes a truncated file into a grey-padded image without failing, so check the end marker.
            if data[:2] == b"\xff\xd8" and not data.rstrip(b"\x00").endswith(b"\xff\xd9"):
                problems.append(Problem(str(frame.image_path), None, "corrupt JPEG: truncated (no end-of-image marker)"))
                continue
            image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
            if image is None:
                problems.append(Problem(str(frame.image_path), None, "unreadable or corrupt image data"))
                continue
            height, width = image.shape[:2]
            if (width, height) != (frame.width, frame.height):
                problems.append(Problem(str(frame.image_path), None, f"decoded size {width}x{height} differs from "
                                                                     f"the header/calibration {frame.width}x{frame.height}"))
            if frame.depth_path is not None:
                if frame.depth_path.suffix == ".npy":
                    continue
                depth = cv2.imread(str(frame.depth_path), cv2.IMREAD_UNCHANGED)
                if depth is None or depth.ndim != 2:
                    problems.append(Problem(str(frame.depth_path), None, "unreadable depth map"))
                elif depth.shape != (frame.height, frame.width):
                    problems.append(Problem(str(frame.depth_path), None, f"depth map is {depth.shape[1]}x"
                                                                         f"{depth.shape[0]}, image is "
                                                                         f"{frame.width}x{frame.height}"))
    return problems


@dataclass
class SceneCheck:
    """What validating one scene read: valid frames per scan, the readers' notes, every problem."""

    scene: str
    frames: dict[str, int]
    notes: list[str]
    problems: list[Problem]


def check_scene(path: Path | str, layout: str | None = None, files: SceneFiles | None = None) -> SceneCheck:
    """Every problem of the scene at ``path``; ``files``: the frames read (default: all of them, see
    :class:`marepo.datasets.ListedFiles`)."""
    scene, problems = parse_scene(path, layout, files)
    return SceneCheck(scene.scene_id, {scan.name: len(scan.frames) for scan in scene.scans}, list(scene.notes),
                      problems + _decode_problems(scene))


def sample_files(layout: str, names, per_scan: int) -> tuple[list[str], list[str]]:
    """``(images, files)`` a sampled check of a scene listed as ``names`` reads (the layout's
    ``sample_files``): :func:`check_scene` with ``ListedFiles(folder, names, images)`` on a folder that
    holds at least ``files``."""
    return LAYOUTS[layout].sample_files(names, per_scan)


def validate_scene(path: Path | str, layout: str | None = None) -> list[Problem]:
    return check_scene(path, layout).problems


@dataclass
class ValidationReport:
    """Every problem (the root's first, then scene by scene) and the scenes checked per split (``""``:
    a root without splits, or one scene)."""

    problems: list[Problem] = field(default_factory=list)
    checked: dict[str, list[SceneCheck]] = field(default_factory=dict)

    def summary_lines(self) -> list[str]:
        """Per split: scenes and frames read (per scan), then every note."""
        lines = []
        for split, scenes in self.checked.items():
            per_scan: dict[str, int] = {}
            for check in scenes:
                for scan, n in check.frames.items():
                    per_scan[scan] = per_scan.get(scan, 0) + n
            frames = ", ".join(f"{n} {scan}" for scan, n in per_scan.items()) or "none"
            lines.append(f"{split or 'dataset'}: {len(scenes)} scene(s) checked, valid frames read: {frames}")
            lines += [f"  note: {note}" for check in scenes for note in check.notes]
        return lines

    def to_dict(self) -> dict:
        return {"ok": not self.problems, "problems": [p.to_dict() for p in self.problems],
                "checked": {split: [{"scene": c.scene, "frames": c.frames, "notes": c.notes,
                                     "problems": len(c.problems)} for c in scenes]
                            for split, scenes in self.checked.items()}}


def validate_dataset(path: Path | str, layout: str | None = None, split: str = "") -> list[Problem]:
    """Problems of a scene folder or of every scene under a dataset root (empty list = valid)."""
    return validation_report(path, layout, split).problems


def validation_report(path: Path | str, layout: str | None = None, split: str = "") -> ValidationReport:
    """:class:`ValidationReport` of a scene folder or of every scene under a dataset root. A Map-free
    extraction root is checked split by split, or only ``split`` when it is named."""
    path = Path(path)
    if layout is not None and layout not in LAYOUTS:
        raise ValueError(f"layout: expected one of {', '.join(LAYOUTS)}, got {layout!r}")
    if not path.is_dir():
        return ValidationReport([Problem(str(path), None, "does not exist or is not a folder")])
    names = local_names(path)
    scene_layout = discovery.scene_is_root(names, layout)
    if scene_layout is not None:
        check = check_scene(path, scene_layout)
        return ValidationReport(list(check.problems), {"": [check]})
    try:
        found = discovery.discover_splits(names, layout, str(path)) if not split else \
            [discovery.discover(names, layout, split, str(path))]
    except discovery.DiscoveryError as exc:
        return ValidationReport([Problem(exc.where, None, exc.reason)])
    # Empty folders are in no listing: the folder itself is looked at for those.
    used = set(found[0].splits) | {prefix.split("/")[0] for one in found for prefix in one.scenes.values()}
    report = ValidationReport()
    for folder in sorted(p.name for p in path.iterdir()
                         if p.is_dir() and not p.name.startswith((".", "_")) and p.name not in used):
        report.problems.append(Problem(str(path / folder), None, f"folder is not a {found[0].layout} scene "
                                                                 "(skipped by the readers)"))
    for one in found:
        checks = report.checked.setdefault(one.split, [])
        for prefix in one.scenes.values():
            checks.append(check_scene(path / prefix, one.layout))
            report.problems.extend(checks[-1].problems)
    return report
