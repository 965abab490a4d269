"""DSAC*/ACE layout (7-Scenes, 12-Scenes, Wayspots, Cambridge, converted Map-free): reader and writer.

```
<scene>/train/rgb/<frame>.{png,jpg}         scan 0 (mapping)
<scene>/train/poses/<frame>.txt             4x4 camera-to-world, 4 rows of 4 numbers
<scene>/train/calibration/<frame>.txt       one number (focal, principal point = image centre) or a 3x3 K
<scene>/train/depth/<frame>.depth.png       optional z-depth, 16-bit mm
<scene>/test/...                            scan 1 (query), same structure
```
As in the reference loader, each folder is sorted on its own and the i-th files belong together, so the
file counts must match. The frame id is the rgb file name without its extension (and without a
7-Scenes ``.color`` suffix).
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np

from marepo.datasets.names import name_problem
from marepo.datasets.scene import (Frame, ListedFiles, Problem, Scan, Scene, SceneFiles, check_intrinsics,
                                   check_pose_c2w, image_size, parse_floats, spread)
from marepo.geometry import make_K

LAYOUT = "dsac"
SCAN_NAMES = ("train", "test")
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
# Each scan's per-frame folders and the files of each that are read (paired by sorted order).
FRAME_FOLDERS = (("rgb", IMAGE_SUFFIXES), ("poses", (".txt",)), ("calibration", (".txt",)),
                 ("depth", (".png", ".npy")))


def is_scene(path: Path) -> bool:
    return path.is_dir() and any((path / split).is_dir() for split in SCAN_NAMES)


def frame_files(scene_root: Path, scan_index: int, frame_index: int) -> tuple[Path, Path]:
    """Image and depth paths the writer uses for frame ``frame_index`` of scan ``scan_index``."""
    split = Path(scene_root) / SCAN_NAMES[scan_index]
    stem = f"frame_{frame_index:05d}"
    return split / "rgb" / f"{stem}.jpg", split / "depth" / f"{stem}.depth.png"


def write_metadata(scene: Scene, calibration: str = "focal") -> None:
    """Write one c2w pose file and one calibration file per frame.

    ``calibration="focal"`` writes the single focal (requires ``fx == fy`` and the principal point at the
    image centre, as 7-Scenes); ``"K"`` writes the full 3x3 matrix.
    """
    for scan in scene.scans:
        split = scene.root / scan.name
        (split / "poses").mkdir(parents=True, exist_ok=True)
        (split / "calibration").mkdir(parents=True, exist_ok=True)
        for frame in scan.frames:
            stem = frame.image_path.stem
            rows = "\n".join(" ".join(repr(float(x)) for x in row) for row in frame.pose_c2w_44)
            (split / "poses" / f"{stem}.pose.txt").write_text(rows + "\n")
            K = frame.K_33
            if calibration == "focal":
                centred = np.allclose(K[:2, 2], [frame.width / 2, frame.height / 2]) and K[0, 0] == K[1, 1]
                if not centred:
                    raise ValueError(f"{stem}: a single-focal calibration needs fx == fy and the principal point "
                                     f"at the image centre; write calibration='K' instead")
                text = repr(float(K[0, 0]))
            elif calibration == "K":
                text = "\n".join(" ".join(repr(float(x)) for x in row) for row in K)
            else:
                raise ValueError(f"calibration: expected 'focal' or 'K', got {calibration!r}")
            (split / "calibration" / f"{stem}.calibration.txt").write_text(text + "\n")


def sample_files(names: Iterable[str], per_scan: int) -> tuple[list[str], list[str]]:
    """``(images, files)`` of a scene listed as ``names`` that a sampled check reads: ``per_scan`` rgb
    images of each scan spread over their sorted order, and what to fetch for them (each one's pose,
    calibration and depth file: the files of the same index in their folders)."""
    root = Path("/scene")  # any root: the names are relative to it
    files = ListedFiles(root, names, ())
    images, fetch = [], []
    for split in SCAN_NAMES:
        folders = [_listing(files, root / split / sub, suffixes) if files.is_dir(root / split / sub) else []
                   for sub, suffixes in FRAME_FOLDERS]
        for i in spread(len(folders[0]), per_scan):
            images.append(folders[0][i].relative_to(root).as_posix())
            fetch += [folder[i].relative_to(root).as_posix() for folder in folders if i < len(folder)]
    return images, fetch


def _frame_id(path: Path) -> str:
    stem = path.stem
    return stem[: -len(".color")] if stem.endswith(".color") else stem


def _numbers(path: Path, problems: list[Problem]) -> np.ndarray | None:
    """All numbers of a small text file, with the line of a malformed one in the problem."""
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        problems.append(Problem(str(path), None, f"unreadable: {exc}"))
        return None
    values = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        parsed = parse_floats(line, str(path), lineno, "numbers", problems)
        if parsed is None:
            return None
        values.extend(parsed)
    return np.array(values, dtype=np.float64)


def _read_pose(path: Path, problems: list[Problem]) -> np.ndarray | None:
    values = _numbers(path, problems)
    if values is None:
        return None
    if values.size != 16:
        problems.append(Problem(str(path), None, f"expected a 4x4 camera-to-world matrix (16 numbers), "
                                                 f"got {values.size} numbers"))
        return None
    pose = values.reshape(4, 4)
    return pose if check_pose_c2w(pose, str(path), None, problems) else None


def _read_K(path: Path, width: int, height: int, problems: list[Problem]) -> np.ndarray | None:
    values = _numbers(path, problems)
    if values is None:
        return None
    if values.size == 1:
        K = make_K(values[0], values[0], width / 2.0, height / 2.0)
    elif values.size == 9:
        K = values.reshape(3, 3)
        if not np.allclose(K[2], [0.0, 0.0, 1.0]) or K[0, 1] != 0 or K[1, 0] != 0:
            problems.append(Problem(str(path), None, "3x3 K must have the form [[fx 0 cx] [0 fy cy] [0 0 1]]"))
            return None
    else:
        problems.append(Problem(str(path), None, f"expected one focal length or a 3x3 K (9 numbers), "
                                                 f"got {values.size} numbers"))
        return None
    return K if check_intrinsics(K[0, 0], K[1, 1], str(path), None, problems) else None


def _listing(files: SceneFiles, folder: Path, suffixes: tuple[str, ...]) -> list[Path]:
    return [p for p in files.files(folder) if p.suffix.lower() in suffixes]


def _parse_split(root: Path, split: str, problems: list[Problem], files: SceneFiles) -> Scan:
    scan = Scan(name=split)
    base = root / split
    if not files.is_dir(base):
        problems.append(Problem(str(base), None, f"missing scan folder {split}/"))
        return scan
    folders = {}
    for sub in ("rgb", "poses", "calibration"):
        if not files.is_dir(base / sub):
            problems.append(Problem(str(base / sub), None, f"missing folder {split}/{sub}/"))
            return scan
    folders["rgb"] = _listing(files, base / "rgb", IMAGE_SUFFIXES)
    folders["poses"] = _listing(files, base / "poses", (".txt",))
    folders["calibration"] = _listing(files, base / "calibration", (".txt",))
    depth_dir = base / "depth"
    depths = _listing(files, depth_dir, (".png", ".npy")) if files.is_dir(depth_dir) else None

    counts = {name: len(files) for name, files in folders.items()}
    if len(set(counts.values())) != 1:
        problems.append(Problem(str(base), None, "file counts differ between rgb/, poses/ and calibration/ "
                                                 f"({', '.join(f'{k}: {v}' for k, v in counts.items())}); "
                                                 "files are paired by sorted order, so they must match"))
        return scan
    if depths is not None and len(depths) != counts["rgb"]:
        problems.append(Problem(str(depth_dir), None, f"{len(depths)} depth files for {counts['rgb']} images"))
        depths = None
    if counts["rgb"] == 0:
        problems.append(Problem(str(base), None, f"scan {split} is empty (no images in rgb/)"))
        return scan

    seen: dict[str, Path] = {}
    unread = 0  # frames ``files`` does not read (their per-frame files are not at hand either)
    for i, (image_path, pose_path, calib_path) in enumerate(zip(folders["rgb"], folders["poses"],
                                                               folders["calibration"])):
        frame_id = _frame_id(image_path)
        unsafe = name_problem(frame_id)
        if unsafe:
            problems.append(Problem(str(image_path), None, f"frame id {unsafe}; refused"))
            continue
        if frame_id in seen:
            problems.append(Problem(str(image_path), None, f"duplicate frame id {frame_id!r} "
                                                           f"(also {seen[frame_id].name})"))
            continue
        seen[frame_id] = image_path
        if not files.read(image_path):
            unread += 1
            continue
        try:
            width, height = image_size(image_path)
        except (OSError, ValueError) as exc:
            problems.append(Problem(str(image_path), None, f"unreadable image: {exc}"))
            continue
        pose = _read_pose(pose_path, problems)
        K = _read_K(calib_path, width, height, problems)
        if pose is None or K is None:
            continue
        scan.frames.append(Frame(frame_id=frame_id, image_path=image_path, width=width, height=height, K_33=K,
                                 pose_c2w_44=pose, depth_path=depths[i] if depths is not None else None))
    if not scan.frames and not unread:
        problems.append(Problem(str(base), None, f"scan {split} is empty (no valid frames)"))
    return scan


def parse_scene(root: Path, files: SceneFiles | None = None) -> tuple[Scene, list[Problem]]:
    """Read a DSAC*-layout scene folder; returns the fully valid frames and every problem found.
    ``files`` (default: the folder's own) may read only some frames (:class:`ListedFiles`): the others
    are checked by their names and counts alone and left out of the scans."""
    root, files = Path(root), files or SceneFiles()
    problems: list[Problem] = []
    scene = Scene(scene_id=root.name, layout=LAYOUT, root=root)
    scene.scans = [_parse_split(root, split, problems, files) for split in SCAN_NAMES]
    return scene, problems
