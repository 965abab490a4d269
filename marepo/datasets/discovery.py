"""Scene discovery from a listing of relative object names: which scenes a dataset holds, and where.

One pure function, :func:`discover`, serves a local folder (its files listed) and an object-store prefix
(its objects listed) alike, so a planner never opens a scene file. Accepted dataset roots:

```
<root>/<scene>/poses.txt | intrinsics.txt | seq0/...        Map-free scenes (or one split folder of the
                                                            official extraction, e.g. mapfree/train)
<root>/{train,val,test}/<scene>/poses.txt ...               the official Map-free extraction root; the
                                                            split is chosen by name (``run.split``)
<root>/<scene>/{train,test}/{rgb,poses,calibration}/...    DSAC*/ACE-layout scenes
```
Hidden and ``_``-prefixed names are not scenes. The official Map-free extraction keeps estimated depth
maps as ``frame_NNNNN.<any suffix>.png`` beside the JPEGs: :func:`is_ignored` drops them (and hidden
files) from a scene's files, so they are neither fetched nor part of a scan's inputs; only this
project's ``frame_NNNNN.depth.png`` (rendered ground truth of the synthetic world) is read.
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from dataclasses import dataclass

from marepo.datasets.names import name_problem

MAPFREE_SPLITS = ("train", "val", "test")
_MAPFREE_FILES = ("poses.txt", "intrinsics.txt")
_DSAC_SCANS = ("train", "test")
_DSAC_FOLDERS = ("rgb", "poses", "calibration")
_OFFICIAL_DEPTH = re.compile(r"(^|/)frame_\d{5}\.(?!depth\.png$)[^/]+\.png$")
EXPECTED = ("Map-free scene folders (<scene>/poses.txt, <scene>/intrinsics.txt, <scene>/seq0/...), "
            "the Map-free extraction root ({train,val,test}/<scene>/...) or DSAC*-layout scenes "
            "(<scene>/{train,test}/{rgb,poses,calibration}/...)")


class DiscoveryError(ValueError):
    """No scenes (or no unambiguous set of scenes) in a listing; ``reason`` says what was expected."""

    def __init__(self, where: str, reason: str):
        self.where, self.reason = where, reason
        super().__init__(f"{where}: {reason}" if where else reason)

    def __reduce__(self):
        return (DiscoveryError, (self.where, self.reason))


@dataclass(frozen=True)
class Discovery:
    """What a dataset root holds: its layout, its scenes (id -> prefix relative to the root, no trailing
    ``/``), the split used (``""`` unless the root is a Map-free extraction) and the splits it has."""

    layout: str
    scenes: dict[str, str]
    split: str = ""
    splits: tuple[str, ...] = ()
    # Top-level folders that are no scene of the layout (reported by validation, skipped by runs).
    other_folders: tuple[str, ...] = ()


def is_ignored(name: str) -> bool:
    """Files a scene's readers never use: hidden/``_``-prefixed names and the official depth maps."""
    # Asked for each of a scene's ~2,200 files by every planner: string tests first, the regex last.
    if name.startswith((".", "_")) or "/." in name or "/_" in name:
        return True
    return name.endswith(".png") and bool(_OFFICIAL_DEPTH.search(name))


def _shallow(names: Iterable[str]) -> list[str]:
    """The names cut after their third component (``a/b/c/`` for deeper ones), deduplicated: every
    layout is recognised within three levels of the root, and a Map-free-sized listing shrinks from
    about a million names to a few thousand."""
    out = set()
    for name in names:
        if name.count("/") >= 3:
            name = name[: _nth_slash(name, 3) + 1]
        if name:
            out.add(name)
    return sorted(out)


def _nth_slash(text: str, n: int) -> int:
    index = -1
    for _ in range(n):
        index = text.index("/", index + 1)
    return index


def _folders(names: list[str]) -> dict[str, set[str]]:
    """First path component -> the set of the rest of each name below it."""
    out: dict[str, set[str]] = {}
    for name in names:
        head, sep, rest = name.partition("/")
        if sep and rest and not head.startswith((".", "_")):
            out.setdefault(head, set()).add(rest)
    return out


def _is_mapfree_scene(rest: set[str]) -> bool:
    return any(r in _MAPFREE_FILES or r.startswith("seq0/") for r in rest)


def _is_dsac_scene(rest: set[str]) -> bool:
    for name in rest:
        parts = name.split("/")
        if len(parts) >= 3 and parts[0] in _DSAC_SCANS and parts[1] in _DSAC_FOLDERS:
            return True
    return False


def _mapfree_splits(folders: dict[str, set[str]]) -> dict[str, dict[str, str]]:
    splits = {}
    for split in MAPFREE_SPLITS:
        inner = _folders(sorted(folders.get(split, ())))
        scenes = {scene: f"{split}/{scene}" for scene, rest in inner.items() if _is_mapfree_scene(rest)}
        if scenes:
            splits[split] = scenes
    return splits


def _found(layout: str, scenes: dict[str, str], folders: dict, split: str = "", splits=(),
           where: str = "") -> Discovery:
    # A scene id names storage keys (heads/<scene>/..., shards/<scene>/...): it must be a plain name.
    for scene_id, prefix in sorted(scenes.items()):
        why = name_problem(scene_id)
        if why:
            raise DiscoveryError(f"{where}/{prefix}" if where else prefix,
                                 f"scene id {why}; refused (it names storage keys)")
    used = set(splits) or {p.split("/")[0] for p in scenes.values()}
    other = tuple(sorted(f for f in folders if f not in used))
    return Discovery(layout, dict(sorted(scenes.items())), split, tuple(splits), other)


def discover(names: Iterable[str], layout: str | None = None, split: str = "", where: str = "") -> Discovery:
    """Scenes of the dataset whose object names (relative to its root, ``/``-separated) are ``names``.

    ``layout`` restricts the search (None: detect). ``split`` picks a split of a Map-free extraction
    root (required when it has several). ``where`` names the root in errors. Raises
    :class:`DiscoveryError` saying what was expected and what was found.
    """
    names = _shallow(names)
    folders = _folders(names)
    mapfree = {f: f for f, rest in folders.items() if _is_mapfree_scene(rest)}
    dsac = {f: f for f, rest in folders.items() if _is_dsac_scene(rest)}
    splits = _mapfree_splits(folders) if layout in (None, "mapfree") else {}
    if split and not splits:
        raise DiscoveryError(where, f"run.split={split!r} names a split of the Map-free extraction root "
                             f"({'/'.join(MAPFREE_SPLITS)}/<scene>/...), but this is no extraction root; "
                             f"drop run.split or point run.dataset at the extraction root")
    if splits:
        if split not in splits:
            if split or len(splits) > 1:
                want = f"run.split={split!r} is not one of them" if split else "name one with run.split"
                raise DiscoveryError(where, f"a Map-free extraction root with the splits {', '.join(splits)}: "
                                     f"{want} (or point run.dataset at <root>/<split>)")
            split = next(iter(splits))
        return _found("mapfree", splits[split], folders, split, splits, where)
    candidates = {"mapfree": mapfree, "dsac": dsac}
    if layout is not None:
        if layout not in candidates:
            raise ValueError(f"layout: expected one of {', '.join(candidates)}, got {layout!r}")
        if candidates[layout]:
            return _found(layout, candidates[layout], folders, where=where)
        other = next((name for name, scenes in candidates.items() if scenes and name != layout), None)
        hint = f"; it holds {other} scenes ({', '.join(sorted(candidates[other])[:3])}...)" if other else ""
        raise DiscoveryError(where, f"no {layout} scenes found{hint}. Expected {EXPECTED}; "
                             f"found {_shown(folders, names)}")
    found = [name for name, scenes in candidates.items() if scenes]
    if len(found) == 1:
        return _found(found[0], candidates[found[0]], folders, where=where)
    if found:
        raise DiscoveryError(where, f"holds both Map-free scenes ({', '.join(sorted(mapfree)[:3])}) and DSAC* "
                             f"scenes ({', '.join(sorted(dsac)[:3])}); name the layout (run.layout / --layout)")
    raise DiscoveryError(where, f"no scenes found. Expected {EXPECTED}; found {_shown(folders, names)}")


def discover_splits(names: Iterable[str], layout: str | None = None, where: str = "") -> list[Discovery]:
    """Every split of a Map-free extraction root (one :class:`Discovery` each), else ``[discover(...)]``:
    what validation checks when no split is named."""
    names = _shallow(names)
    splits = _mapfree_splits(_folders(names)) if layout in (None, "mapfree") else {}
    if len(splits) > 1:
        return [discover(names, layout, split, where) for split in splits]
    return [discover(names, layout, "", where)]


def _shown(folders: dict, names: list[str]) -> str:
    if not names:
        return "nothing (empty or missing)"
    tops = sorted(folders) or sorted(names)
    more = f" and {len(tops) - 8} more" if len(tops) > 8 else ""
    return "top-level entries " + ", ".join(tops[:8]) + more


def scene_is_root(names: Iterable[str], layout: str | None = None) -> str | None:
    """The layout of a listing that is itself one scene (its names relative to the scene folder), else None."""
    rest = {n for n in names if n}
    for name, check in (("mapfree", _is_mapfree_scene), ("dsac", _is_dsac_scene)):
        if layout in (None, name) and check(rest):
            return name
    return None


def scan_names(layout: str, scene_names: Iterable[str], scan_index: int) -> list[str]:
    """The names (relative to the scene folder) that a scan's frames are read from: its folder and the
    scene-level metadata (Map-free ``poses.txt`` and ``intrinsics.txt`` describe both scans)."""
    if layout == "mapfree":
        folder = f"seq{scan_index}/"
        return sorted(n for n in scene_names if n.startswith(folder) or "/" not in n)
    if layout == "dsac":
        folder = f"{_DSAC_SCANS[scan_index]}/"
        return sorted(n for n in scene_names if n.startswith(folder))
    raise ValueError(f"layout: expected 'mapfree' or 'dsac', got {layout!r}")
