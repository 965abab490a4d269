"""Reader of a Map-free leaderboard submission zip, with every check the leaderboard's format implies.

A submission holds one ``pose_sXXXXX.txt`` per scene at the top of the zip; each line is
``seq1/frame_XXXXX.jpg qw qx qy qz tx ty tz confidence``: the query camera's pose world-to-camera
(quaternion w first) and a confidence (higher = more trusted). A frame without an estimate has no line.
Lines are keyed by the 5-digit frame number, as the leaderboard matches them to its ground truth.

Refused, with the zip member and line: a line without 9 fields, a field that is not a finite number, a
quaternion whose norm is not 1 (within :data:`QUATERNION_TOLERANCE`), a frame path that is not
``seq1/frame_NNNNN.jpg``, the same frame twice, and a pose file of a scene the split does not have
(checked by :func:`check_scenes`). Other members of the zip than pose files are refused too, except
folders and archiver metadata (``__MACOSX/``, hidden files).
"""

from __future__ import annotations

import re
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from marepo.datasets.mapfree import SCAN_NAMES, frame_number
from marepo.geometry import invert_pose, pose_w2c_from_quat_t

POSE_FILE = re.compile(r"^pose_(s\d{5})\.txt$")
QUATERNION_TOLERANCE = 1e-3  # | |q| - 1 |; the lines carry about 6-9 decimals
N_FIELDS = 9


class SubmissionError(ValueError):
    """A malformed submission; the message names the zip member and line, root cause first."""


@dataclass(frozen=True)
class Estimate:
    """One submitted frame: camera-to-world pose (stored camera), confidence, and where it was read."""

    pose_c2w_44: np.ndarray
    confidence: float
    line: int


def _ignored(name: str) -> bool:
    return name.endswith("/") or name.startswith("__MACOSX/") or Path(name).name.startswith(".")


def read_submission(zip_path: Path | str) -> dict[str, dict[int, Estimate]]:
    """``scene -> frame number -> Estimate`` of every pose file of the zip; raises SubmissionError."""
    zip_path = Path(zip_path)
    try:
        archive = zipfile.ZipFile(zip_path)
    except (OSError, zipfile.BadZipFile) as exc:
        raise SubmissionError(f"{zip_path}: not a readable zip file ({exc})") from None
    scenes: dict[str, dict[int, Estimate]] = {}
    with archive:
        for name in archive.namelist():
            if _ignored(name):
                continue
            match = POSE_FILE.match(name)
            if not match:
                raise SubmissionError(f"{zip_path}:{name}: not a pose file (expected pose_sXXXXX.txt at the top "
                                      f"of the zip)")
            text = archive.read(name).decode("utf-8", errors="replace")
            scenes[match.group(1)] = _parse_pose_file(f"{zip_path}:{name}", text)
    if not scenes:
        raise SubmissionError(f"{zip_path}: no pose_sXXXXX.txt in the zip")
    return scenes


def _parse_pose_file(where: str, text: str) -> dict[int, Estimate]:
    estimates: dict[int, Estimate] = {}
    for lineno, raw in enumerate(text.splitlines(), start=1):
        if not raw.strip():
            continue
        fields = raw.split()
        at = f"{where}:{lineno}"
        if len(fields) != N_FIELDS:
            raise SubmissionError(f"{at}: expected {N_FIELDS} fields 'seq1/frame_XXXXX.jpg qw qx qy qz tx ty tz "
                                  f"confidence', got {len(fields)}")
        number = frame_number(fields[0])
        if number is None or not fields[0].startswith(f"{SCAN_NAMES[1]}/") or fields[0].count("/") != 1:
            raise SubmissionError(f"{at}: frame path {fields[0]!r} is not of the form seq1/frame_XXXXX.jpg")
        try:
            values = np.array([float(v) for v in fields[1:]])
        except ValueError:
            raise SubmissionError(f"{at}: fields 2-9 must be numbers, got {' '.join(fields[1:])!r}") from None
        if not np.isfinite(values).all():
            raise SubmissionError(f"{at}: fields 2-9 must be finite numbers, got {' '.join(fields[1:])!r}")
        norm = float(np.linalg.norm(values[:4]))
        if abs(norm - 1.0) > QUATERNION_TOLERANCE:
            raise SubmissionError(f"{at}: quaternion qw qx qy qz has norm {norm:.6f}, expected 1 "
                                  f"(within {QUATERNION_TOLERANCE:g})")
        if number in estimates:
            raise SubmissionError(f"{at}: duplicate frame {fields[0]} (first at line {estimates[number].line})")
        pose_w2c = pose_w2c_from_quat_t(values[:4] / norm, values[4:7])
        estimates[number] = Estimate(invert_pose(pose_w2c), float(values[7]), lineno)
    return estimates


def check_scenes(zip_path: Path | str, submitted: dict[str, dict[int, Estimate]], split_scenes: set[str],
                 where: str) -> None:
    """Refuse pose files of scenes that ``where`` (the split scored against) does not hold."""
    unknown = sorted(set(submitted) - split_scenes)
    if unknown:
        raise SubmissionError(f"{zip_path}:pose_{unknown[0]}.txt: scene {unknown[0]} is not in {where} "
                              f"({len(unknown)} unknown scene(s): {', '.join(unknown[:5])})")
