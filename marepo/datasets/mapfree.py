"""Map-free layout (official): reader and writer.

```
sXXXXX/seq0/frame_00000.jpg ...      scan 0 (mapping)      seqN/frame_XXXXX.depth.png: optional z-depth
sXXXXX/seq1/frame_00000.jpg ...      scan 1 (query)        (16-bit mm; the synthetic world writes it)
sXXXXX/poses.txt                     frame_path qw qx qy qz tx ty tz   (world-to-camera, w-first)
sXXXXX/intrinsics.txt                frame_path fx fy cx cy width height
```
``frame_path`` is relative to the scene folder (``seq0/frame_00000.jpg``). Lines starting with ``#`` and
blank lines are ignored.

The official extraction's val and test scenes differ from training scenes: ``seq0`` holds one reference
frame (identity pose), the test split's ``seq1`` poses are all-zero lines (ground truth withheld), and
estimated depth maps ``frame_XXXXX.<suffix>.png`` (millimetres; any suffix, e.g. ``dptnyu``) lie beside
the JPEGs. In a scene only ``frame_NNNNN.jpg`` is an image (:func:`is_image_file`); every
``frame_NNNNN.<suffix>.png`` is a depth map (:func:`is_depth_file`). An all-zero pose line of the query
scan is a query without ground truth: the frame is left out and counted in ``scene.notes``, not
reported as a problem.

The leaderboard scores every 5th query line of ``poses.txt`` in file order (linear index 0, 5, 10, ...;
not frame number / 5 where frames are skipped) and keys frames by their 5-digit number
(:func:`scored_query_frames`, :func:`frame_number`).
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from marepo.datasets.names import frame_path_problem
from marepo.datasets.scene import (Frame, Problem, Scan, Scene, SceneFiles, check_intrinsics, check_quaternion,
                                   image_size, parse_floats, spread)
from marepo.geometry import invert_pose, make_K, pose_w2c_from_quat_t, quat_t_from_pose_w2c

LAYOUT = "mapfree"
SCAN_NAMES = ("seq0", "seq1")
DEPTH_SUFFIX = ".depth.png"
SCORED_EVERY = 5  # the leaderboard scores query lines 0, 5, 10, ... of poses.txt
_FRAME_PATH = re.compile(r"^(seq\d+)/([^/]+)$")
_IMAGE = re.compile(r"^frame_(\d{5})\.jpg$")
_DEPTH = re.compile(r"^frame_\d{5}\.[^/]+\.png$")  # ours frame_00000.depth.png, Map-free's .dptnyu.png, ...


def is_image_file(name: str) -> bool:
    """Whether a file of a Map-free scan folder is one of its frames (``frame_NNNNN.jpg``)."""
    return bool(_IMAGE.match(name))


def is_depth_file(name: str) -> bool:
    """Whether a file name is a Map-free depth map ``frame_NNNNN.<any suffix>.png``, not an image."""
    return bool(_DEPTH.match(name))


def frame_number(frame_path: str) -> int | None:
    """The 5-digit number of ``seqN/frame_NNNNN.jpg`` (the key the leaderboard matches frames by)."""
    match = _IMAGE.match(Path(frame_path).name)
    return int(match.group(1)) if match else None


def scored_query_frames(scene_root: Path) -> list[str]:
    """The query frame paths the leaderboard scores: every :data:`SCORED_EVERY`-th ``seq1`` line of the
    scene's ``poses.txt`` in file order (comments and blank lines skipped)."""
    lines = [text.split()[0] for text in (Path(scene_root) / "poses.txt").read_text().splitlines()
             if text.strip() and not text.lstrip().startswith("#")]
    return [rel for rel in lines if rel.startswith(f"{SCAN_NAMES[1]}/")][::SCORED_EVERY]


def sample_files(names: Iterable[str], per_scan: int) -> tuple[list[str], list[str]]:
    """``(images, files)`` of a scene listed as ``names`` that a sampled check reads: ``per_scan`` images
    of each scan spread over its file order, and what to fetch for them (``poses.txt``,
    ``intrinsics.txt``, the images and their depth maps)."""
    names = set(names)
    images = []
    for scan in SCAN_NAMES:
        listed = sorted(n for n in names if n.startswith(f"{scan}/") and is_image_file(n[len(scan) + 1:]))
        images += [listed[i] for i in spread(len(listed), per_scan)]
    depths = [n for n in (str(Path(rel).with_name(Path(rel).stem + DEPTH_SUFFIX)) for rel in images) if n in names]
    return images, [n for n in ("poses.txt", "intrinsics.txt") if n in names] + images + depths


def is_scene(path: Path) -> bool:
    return path.is_dir() and any((path / name).exists() for name in ("poses.txt", "intrinsics.txt", "seq0"))


def frame_files(scene_root: Path, scan_index: int, frame_index: int) -> tuple[Path, Path]:
    """Image and depth paths the writer uses for frame ``frame_index`` of scan ``scan_index``."""
    stem = f"frame_{frame_index:05d}"
    folder = Path(scene_root) / SCAN_NAMES[scan_index]
    return folder / f"{stem}.jpg", folder / f"{stem}{DEPTH_SUFFIX}"


def _fmt(x: float) -> str:
    return repr(float(x))


def write_metadata(scene: Scene) -> None:
    """Write ``poses.txt`` (w2c quaternions) and ``intrinsics.txt`` for every frame of ``scene``."""
    pose_lines, intr_lines = [], []
    for scan in scene.scans:
        for frame in scan.frames:
            rel = frame.image_path.relative_to(scene.root).as_posix()
            q, t = quat_t_from_pose_w2c(invert_pose(frame.pose_c2w_44))
            pose_lines.append(" ".join([rel, *map(_fmt, q), *map(_fmt, t)]))
            K = frame.K_33
            intr_lines.append(" ".join([rel, *map(_fmt, (K[0, 0], K[1, 1], K[0, 2], K[1, 2])),
                                        str(frame.width), str(frame.height)]))
    (scene.root / "poses.txt").write_text("\n".join(pose_lines) + "\n")
    (scene.root / "intrinsics.txt").write_text("\n".join(intr_lines) + "\n")


def _records(path: Path, n_values: int, what: str, problems: list[Problem],
             rejected: set[str]) -> dict[str, tuple[int, np.ndarray]] | None:
    """``frame_path -> (line number, values)`` of a per-frame text file; problems for every bad line,
    whose frame path (when it has one) goes into ``rejected``: its problem is the root cause, the
    frame's missing record in this file is a follow-on that is not reported again. ``None`` (with one
    problem) for a file that is missing or has no record line: no frame of the scene can be read."""
    out: dict[str, tuple[int, np.ndarray]] = {}
    bad: set[str] = set()
    if not path.is_file():
        problems.append(Problem(str(path), None, f"missing {path.name}"))
        return None
    lines = [(lineno, raw.strip()) for lineno, raw in enumerate(path.read_text().splitlines(), start=1)
             if raw.strip() and not raw.strip().startswith("#")]
    if not lines:
        problems.append(Problem(str(path), None, "empty: expected one line "
                                                 f"'frame_path {what}' per frame, found none"))
        return None
    for lineno, text in lines:
        tokens = text.split()
        bad.add(tokens[0])  # taken back below if a valid line of this file has it
        if len(tokens) != n_values + 1:
            problems.append(Problem(str(path), lineno, f"expected 'frame_path {what}' ({n_values + 1} fields), "
                                                       f"got {len(tokens)} fields"))
            continue
        frame_path = tokens[0]
        escape = frame_path_problem(frame_path)
        if escape:
            problems.append(Problem(str(path), lineno, escape))
            continue
        if not _FRAME_PATH.match(frame_path):
            problems.append(Problem(str(path), lineno, f"frame path {frame_path!r} is not of the form seqN/<file>"))
            continue
        if frame_path in out:
            problems.append(Problem(str(path), lineno, f"duplicate frame id {frame_path!r} "
                                                       f"(first at line {out[frame_path][0]})"))
            continue
        values = parse_floats(" ".join(tokens[1:]), str(path), lineno, what, problems)
        if values is not None:
            out[frame_path] = (lineno, values)
    rejected.update(bad - set(out))
    return out


def parse_scene(root: Path, files: SceneFiles | None = None) -> tuple[Scene, list[Problem]]:
    """Read a Map-free scene folder; returns the frames that are fully valid and every problem found.
    ``files`` (default: the folder's own) may read only some frames (:class:`ListedFiles`): the others
    are checked from ``poses.txt`` and ``intrinsics.txt`` alone and left out of the scans."""
    root, files = Path(root), files or SceneFiles()
    problems: list[Problem] = []
    scene = Scene(scene_id=root.name, layout=LAYOUT, root=root)
    poses_file, intr_file = root / "poses.txt", root / "intrinsics.txt"
    # Frames whose line was rejected: the rejection is their root problem, so "no pose line for ..."
    # (and the like) is not reported for them a second and third time.
    rejected: set[str] = set()
    poses = _records(poses_file, 7, "qw qx qy qz tx ty tz", problems, rejected)
    intrinsics = _records(intr_file, 6, "fx fy cx cy width height", problems, rejected)

    on_disk: set[str] = set()
    for name in SCAN_NAMES:
        folder = root / name
        if not files.is_dir(folder):
            problems.append(Problem(str(folder), None, f"missing scan folder {name}/"))
            continue
        on_disk |= {f"{name}/{p.name}" for p in files.files(folder) if is_image_file(p.name)}
    if poses is None or intrinsics is None:
        # The missing or empty file is the one problem: each frame without its line, and each scan
        # without frames, would only repeat it.
        scene.scans = [Scan(name=name, frames=[]) for name in SCAN_NAMES]
        return scene, problems
    listed = (on_disk | set(poses) | set(intrinsics)) - rejected
    _missing_lines(poses_file, poses, intr_file, intrinsics, listed, "pose", problems)
    _missing_lines(intr_file, intrinsics, poses_file, poses, listed, "intrinsics", problems)

    frames_by_scan: dict[str, list[Frame]] = {name: [] for name in SCAN_NAMES}
    text_only: set[str] = set()  # valid lines of frames that ``files`` does not read
    unposed = sorted(rel for rel in set(poses) & set(intrinsics)
                     if rel.startswith(f"{SCAN_NAMES[1]}/") and not np.any(poses[rel][1]))
    if unposed:
        scene.notes.append(f"{poses_file}: {len(unposed)} {SCAN_NAMES[1]} frames have all-zero poses (queries "
                           f"without ground truth, as in the Map-free test split): left out")
    for rel in sorted(set(poses) & set(intrinsics) - set(unposed)):
        frame = _frame(root, rel, poses_file, poses[rel], intr_file, intrinsics[rel], problems, files, text_only)
        scan_name = rel.split("/")[0]
        if frame is not None and scan_name in frames_by_scan:
            frames_by_scan[scan_name].append(frame)
        elif scan_name not in frames_by_scan:
            problems.append(Problem(str(poses_file), poses[rel][0],
                                    f"frame {rel} belongs to no scan of the layout ({', '.join(SCAN_NAMES)})"))
    for name in SCAN_NAMES:
        all_unposed = name == SCAN_NAMES[1] and unposed
        unread = any(rel.startswith(f"{name}/") for rel in text_only)
        if files.is_dir(root / name) and not frames_by_scan[name] and not all_unposed and not unread:
            problems.append(Problem(str(root / name), None, f"scan {name} is empty (no valid frames)"))
        scene.scans.append(Scan(name=name, frames=frames_by_scan[name]))
    return scene, problems


def _missing_lines(file: Path, records: dict, other_file: Path, other: dict, frames: set[str], what: str,
                   problems: list[Problem]) -> None:
    """One problem per frame of ``frames`` (images on disk and lines of either file) that ``file`` has no
    line for, naming the other file's line when it has one."""
    for rel in sorted(frames - set(records)):
        if rel in other:
            problems.append(Problem(str(file), None, f"no {what} line for {rel} "
                                                     f"(listed at {other_file.name}:{other[rel][0]})"))
        else:
            problems.append(Problem(str(file), None, f"no {what} line for image {rel}"))


def _frame(root: Path, rel: str, poses_file: Path, pose_rec, intr_file: Path, intr_rec,
           problems: list[Problem], files: SceneFiles, text_only: set[str]) -> Frame | None:
    """The frame ``rel`` (None: invalid, or its lines are valid and ``files`` does not read it, which
    adds it to ``text_only``)."""
    pose_line, pose_vals = pose_rec
    intr_line, intr_vals = intr_rec
    ok = check_quaternion(pose_vals[:4], str(poses_file), pose_line, problems)
    fx, fy, cx, cy, width, height = intr_vals
    ok &= check_intrinsics(fx, fy, str(intr_file), intr_line, problems)
    if width != int(width) or height != int(height) or width <= 0 or height <= 0:
        problems.append(Problem(str(intr_file), intr_line,
                                f"width/height must be positive integers, got {width:g} {height:g}"))
        return None
    image_path = root / rel
    if not files.is_file(image_path):
        problems.append(Problem(str(image_path), None, f"missing image (listed at {poses_file.name}:{pose_line})"))
        return None
    if not files.read(image_path):
        if ok:
            text_only.add(rel)
        return None
    try:
        size = image_size(image_path)
    except (OSError, ValueError) as exc:
        problems.append(Problem(str(image_path), None, f"unreadable image: {exc}"))
        return None
    if size != (int(width), int(height)):
        problems.append(Problem(str(intr_file), intr_line, f"image {rel} is {size[0]}x{size[1]} (WxH) but the "
                                                           f"intrinsics say {int(width)}x{int(height)}"))
        ok = False
    if not ok:
        return None
    pose_w2c = pose_w2c_from_quat_t(pose_vals[:4], pose_vals[4:])
    depth_path = image_path.with_name(image_path.stem + DEPTH_SUFFIX)
    return Frame(frame_id=image_path.stem, image_path=image_path, width=int(width), height=int(height),
                 K_33=make_K(fx, fy, cx, cy), pose_c2w_44=invert_pose(pose_w2c),
                 depth_path=depth_path if depth_path.is_file() else None)
