"""The one scene model every layout is read into, the problem record, and the shared checks.

See :mod:`marepo.datasets` for the conventions. Readers never raise on the first bad line: they collect
every :class:`Problem` of a scene and :class:`DatasetError` carries the whole list, so ``marepo datasets
validate`` and a failing ``read_scene`` report exactly the same things.
"""

from __future__ import annotations

import struct
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

# Tolerances for "this is a rotation / unit quaternion". Text files with 6+ significant digits pass
# easily; anything looser is a broken pose, not rounding.
QUAT_NORM_TOL = 1e-3
ROT_ORTHO_TOL = 1e-3


@dataclass(frozen=True)
class Problem:
    """One thing wrong with a dataset: the file, the 1-based line (None: the whole file) and what."""

    file: str
    line: int | None
    message: str

    def __str__(self) -> str:
        where = self.file if self.line is None else f"{self.file}:{self.line}"
        return f"{where}: {self.message}"

    def to_dict(self) -> dict:
        return {"file": self.file, "line": self.line, "message": self.message}


class DatasetError(ValueError):
    """A scene cannot be read; ``problems`` lists every problem found (file, line, message)."""

    def __init__(self, problems: list[Problem]):
        self.problems = list(problems)
        shown = "\n".join(str(p) for p in self.problems[:20])
        more = f"\n... and {len(self.problems) - 20} more" if len(self.problems) > 20 else ""
        super().__init__(shown + more)

    def __reduce__(self):  # keep the problem list when pickled (Ray ships exceptions between processes)
        return (DatasetError, (self.problems,))


def spread(count: int, k: int) -> list[int]:
    """``k`` indices of ``range(count)`` spread evenly, first and last included (all when ``count <= k``)."""
    if count <= k:
        return list(range(count))
    if k == 1:
        return [0]
    return sorted({round(i * (count - 1) / (k - 1)) for i in range(k)})


class SceneFiles:
    """What the readers ask of a scene folder: by default its own files, all of them read."""

    def is_dir(self, path: Path) -> bool:
        return path.is_dir()

    def is_file(self, path: Path) -> bool:
        return path.is_file()

    def files(self, folder: Path) -> list[Path]:
        """The files directly in ``folder``, sorted."""
        return sorted(p for p in folder.iterdir() if p.is_file())

    def read(self, path: Path) -> bool:
        """Whether the frame whose image is ``path`` is read (its image, per-frame files and depth);
        every frame is, here."""
        return True


class ListedFiles(SceneFiles):
    """A scene known by its listing (``names``, relative to ``root``) of which only the frames whose
    images are in ``read`` are read: their files lie under ``root``, the other frames are checked from the
    scene's text files alone (preflight's sample; ``root`` may hold only the sampled files)."""

    def __init__(self, root: Path, names: Iterable[str], read: Iterable[str]):
        self.root, self.names, self.sampled = Path(root), set(names), set(read)
        self.folders = {"/".join(n.split("/")[:i]) for n in self.names for i in range(1, n.count("/") + 1)}

    def _rel(self, path: Path) -> str:
        return Path(path).relative_to(self.root).as_posix()

    def is_dir(self, path: Path) -> bool:
        return self._rel(path) in self.folders or Path(path) == self.root

    def is_file(self, path: Path) -> bool:
        return self._rel(path) in self.names

    def files(self, folder: Path) -> list[Path]:
        rel = self._rel(folder)
        start = "" if rel == "." else f"{rel}/"
        return sorted(self.root / n for n in self.names if n.startswith(start) and "/" not in n[len(start):])

    def read(self, path: Path) -> bool:
        return self._rel(path) in self.sampled


@dataclass
class Frame:
    """One image with its calibration and pose (see the conventions in :mod:`marepo.datasets`)."""

    frame_id: str
    image_path: Path
    width: int
    height: int
    K_33: np.ndarray          # float64, pixels of the image as loaded (as stored unless turned)
    pose_c2w_44: np.ndarray   # float64, camera-to-world, OpenCV camera axes
    depth_path: Path | None = None
    # Clockwise quarter turns applied to the stored image (and depth) when loaded; width, height, K_33
    # and pose_c2w_44 describe the turned image (marepo.image.orient_scene sets it).
    quarter_turns: int = 0


@dataclass
class Scan:
    name: str
    frames: list[Frame] = field(default_factory=list)


@dataclass
class Scene:
    scene_id: str
    layout: str
    root: Path
    scans: list[Scan] = field(default_factory=list)
    # What the reader left out on purpose, counted (e.g. Map-free test queries without poses): not problems.
    notes: list[str] = field(default_factory=list)


def parse_floats(text: str, file: str, line: int | None, what: str, problems: list[Problem]
                 ) -> np.ndarray | None:
    """Parse whitespace-separated numbers; record malformed or non-finite values as problems."""
    try:
        values = np.array([float(tok) for tok in text.split()], dtype=np.float64)
    except ValueError:
        bad = next(tok for tok in text.split() if not _is_float(tok))
        problems.append(Problem(file, line, f"{what}: malformed number {bad!r}"))
        return None
    if not np.all(np.isfinite(values)):
        problems.append(Problem(file, line, f"{what}: NaN or Inf value"))
        return None
    return values


def _is_float(tok: str) -> bool:
    try:
        float(tok)
    except ValueError:
        return False
    return True


def check_quaternion(q_wxyz_4: np.ndarray, file: str, line: int | None, problems: list[Problem]) -> bool:
    norm = float(np.linalg.norm(q_wxyz_4))
    if abs(norm - 1.0) > QUAT_NORM_TOL:
        problems.append(Problem(file, line, f"quaternion (qw qx qy qz) is not unit-norm: |q| = {norm:.6g}"))
        return False
    return True


def check_rotation(R_33: np.ndarray, file: str, line: int | None, problems: list[Problem]) -> bool:
    err = float(np.abs(R_33 @ R_33.T - np.eye(3)).max())
    det = float(np.linalg.det(R_33))
    if err > ROT_ORTHO_TOL or abs(det - 1.0) > ROT_ORTHO_TOL:
        problems.append(Problem(file, line, f"rotation is not orthonormal with det +1 "
                                            f"(max |R R^T - I| = {err:.3g}, det = {det:.6g})"))
        return False
    return True


def check_pose_c2w(pose_44: np.ndarray, file: str, line: int | None, problems: list[Problem]) -> bool:
    if not np.allclose(pose_44[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
        problems.append(Problem(file, line, f"last row of the 4x4 pose must be 0 0 0 1, got {pose_44[3].tolist()}"))
        return False
    return check_rotation(pose_44[:3, :3], file, line, problems)


def check_intrinsics(fx: float, fy: float, file: str, line: int | None, problems: list[Problem]) -> bool:
    if fx <= 0 or fy <= 0:
        problems.append(Problem(file, line, f"focal length must be positive, got fx={fx:g} fy={fy:g}"))
        return False
    return True


def image_size(path: Path) -> tuple[int, int]:
    """``(width, height)`` from a PNG or JPEG header without decoding the pixels.

    Raises ``ValueError`` when the header is missing or truncated (the file is corrupt).
    """
    with open(path, "rb") as fh:
        head = fh.read(32)
        if head[:8] == b"\x89PNG\r\n\x1a\n":
            if len(head) < 24 or head[12:16] != b"IHDR":
                raise ValueError("truncated PNG header")
            width, height = struct.unpack(">II", head[16:24])
            return int(width), int(height)
        if head[:2] == b"\xff\xd8":
            return _jpeg_size(fh)
    raise ValueError("not a PNG or JPEG file")


# JPEG start-of-frame markers carry the size; C4 (DHT), C8 (JPG) and CC (DAC) share the range but don't.
_SOF_MARKERS = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def _jpeg_size(fh) -> tuple[int, int]:
    fh.seek(2)
    while True:
        byte = fh.read(1)
        while byte and byte != b"\xff":
            byte = fh.read(1)
        while byte == b"\xff":
            byte = fh.read(1)
        if not byte:
            raise ValueError("truncated JPEG: no frame header")
        marker = byte[0]
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            continue
        length_bytes = fh.read(2)
        if len(length_bytes) < 2:
            raise ValueError("truncated JPEG segment")
        length = struct.unpack(">H", length_bytes)[0]
        if marker in _SOF_MARKERS:
            data = fh.read(5)
            if len(data) < 5:
                raise ValueError("truncated JPEG frame header")
            height, width = struct.unpack(">HH", data[1:5])
            return int(width), int(height)
        fh.seek(length - 2, 1)


NO_DEPTH_MM = 65535  # 7-Scenes' missing-depth value


def load_depth(path: Path | str) -> np.ndarray:
    """Z-depth map in metres, float32 ``(H, W)``; 0 marks pixels without depth (sky, invalid).

    ``.png``: 16-bit millimetres (the 7-Scenes convention); 0 and 65535 (7-Scenes' mark for a pixel
    without a measurement, not 65.5 m) are no depth. ``.npy``: float metres.
    """
    path = Path(path)
    if path.suffix == ".npy":
        return np.load(path, allow_pickle=False).astype(np.float32)
    depth_mm = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if depth_mm is None or depth_mm.dtype != np.uint16 or depth_mm.ndim != 2:
        raise DatasetError([Problem(str(path), None, "depth map is not a readable 16-bit single-channel PNG")])
    depth_m = depth_mm.astype(np.float32) / 1000.0
    depth_m[depth_mm == NO_DEPTH_MM] = 0.0
    return depth_m
