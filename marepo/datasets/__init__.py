"""Datasets: one scene model for the Map-free and DSAC*/ACE layouts, readers, writers, validation.

Conventions (the project's single statement of them; README refers here)

* A scene has two scans: ``scans[0]`` is the mapping scan (Map-free ``seq0``, DSAC* ``train``),
  ``scans[1]`` the query scan (``seq1`` / ``test``). Frames are in file-name order.
* ``frame.pose_c2w_44`` is camera-to-world (``X_w = R X_c + t``, the translation is the camera centre),
  float64, OpenCV camera axes: x right, y down, z forward. Units are metres.
* On disk, Map-free ``poses.txt`` stores world-to-camera ``qw qx qy qz tx ty tz`` (w-first unit
  quaternion, ``X_c = R(q) X_w + t``); the reader inverts it. DSAC* pose files store the 4x4 c2w
  matrix as text. Readers reject non-unit quaternions and non-orthonormal rotations (tolerance 1e-3).
* ``frame.K_33 = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` in pixels of the image as stored; pixel
  ``(u, v)`` is (column, row) with the centre of the top-left pixel at ``(0.5, 0.5)``. A DSAC*
  calibration file with a single focal gets the principal point ``(W/2, H/2)``.
* ``frame.depth_path`` (optional): z-depth (camera-frame z, not ray length) in metres, same size as the
  image; stored as 16-bit millimetre PNG (0 = no depth, e.g. sky; 7-Scenes' 65535 reads as no depth
  too). Load with :func:`load_depth`.
* Map-free frames are portrait 540x720 (W x H); the DSAC* layout is written landscape. Readers return
  frames as stored; the stages read them through :func:`marepo.image.orient_scene` (portrait turned to
  landscape as ``preprocess.orientation`` says, as the official marepo data).
* Which scenes a dataset root holds is decided from its listing alone
  (:func:`marepo.datasets.discovery.discover`): scene folders, a Map-free split folder, the official
  Map-free extraction root ``{train,val,test}/<scene>/`` (a split is chosen by name) or DSAC* scenes.
* Problems are reported as ``file:line: message`` (:class:`Problem`); :func:`read_scene` raises
  :class:`DatasetError` with every problem of the scene, the same list ``marepo datasets validate``
  prints.
"""

from __future__ import annotations

import os
from pathlib import Path

from marepo.datasets import discovery, dsac, mapfree
from marepo.datasets.names import name_problem
from marepo.datasets.scene import DatasetError, Frame, ListedFiles, Problem, Scan, Scene, SceneFiles, load_depth

__all__ = ["DatasetError", "Frame", "ListedFiles", "Problem", "Scan", "Scene", "SceneFiles",
           "LAYOUTS", "detect_layout", "discover_local",
           "list_scenes", "load_depth", "local_names", "parse_scene", "read_scene"]

LAYOUTS = {"mapfree": mapfree, "dsac": dsac}


def _layout_module(layout: str):
    if layout not in LAYOUTS:
        raise ValueError(f"layout: expected one of {', '.join(LAYOUTS)}, got {layout!r}")
    return LAYOUTS[layout]


def local_names(root: Path | str) -> list[str]:
    """Relative ``/``-separated names of every file under ``root`` (the listing scene discovery reads)."""
    root = Path(root)
    names = []
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = [d for d in dirnames if not d.startswith(".")]
        rel = Path(dirpath).relative_to(root).as_posix()
        names += [name if rel == "." else f"{rel}/{name}" for name in filenames]
    return sorted(names)


def _discovery_error(exc: discovery.DiscoveryError) -> DatasetError:
    return DatasetError([Problem(exc.where, None, exc.reason)])


def detect_layout(path: Path | str) -> str:
    """Layout of a scene folder, or of the scenes in a dataset root (an extraction root included)."""
    names = local_names(path) if Path(path).is_dir() else []
    layout = discovery.scene_is_root(names)
    if layout is not None:
        return layout
    try:
        return discovery.discover(names, where=str(path), split=_any_split(names)).layout
    except discovery.DiscoveryError as exc:
        raise _discovery_error(exc) from None


def _any_split(names: list[str]) -> str:
    """A split of an extraction root for detection only (all splits share the layout)."""
    tops = {n.split("/")[0] for n in names}
    return next((s for s in discovery.MAPFREE_SPLITS if s in tops), "")


def parse_scene(path: Path | str, layout: str | None = None,
                files: SceneFiles | None = None) -> tuple[Scene, list[Problem]]:
    """The valid part of a scene and every problem found (never raises for bad content); ``files``: see
    :class:`ListedFiles` (default: the folder's own files, every frame read)."""
    path = Path(path)
    if not path.is_dir():
        return Scene(scene_id=path.name, layout=layout or "", root=path), [
            Problem(str(path), None, "scene folder does not exist")]
    unsafe = name_problem(path.name)
    if unsafe:
        return Scene(scene_id=path.name, layout=layout or "", root=path), [
            Problem(str(path), None, f"scene id {unsafe}; refused (it names storage keys)")]
    layout = layout or detect_layout(path)
    return _layout_module(layout).parse_scene(path, files)


def read_scene(path: Path | str, layout: str | None = None) -> Scene:
    """Read one scene folder; raises :class:`DatasetError` listing every problem (file, line, message)."""
    scene, problems = parse_scene(path, layout)
    if problems:
        raise DatasetError(problems)
    return scene


def discover_local(dataset_root: Path | str, layout: str | None = None, split: str = "") -> discovery.Discovery:
    """:func:`marepo.datasets.discovery.discover` over a local folder's listing; DatasetError if no scenes."""
    root = Path(dataset_root)
    if not root.is_dir():
        raise DatasetError([Problem(str(root), None, "dataset folder does not exist")])
    try:
        return discovery.discover(local_names(root), layout, split, where=str(root))
    except discovery.DiscoveryError as exc:
        raise _discovery_error(exc) from None


def list_scenes(dataset_root: Path | str, layout: str | None = None, split: str = "") -> list[str]:
    """Sorted ids of the scenes under ``dataset_root`` (see :mod:`marepo.datasets.discovery`)."""
    return list(discover_local(dataset_root, layout, split).scenes)
