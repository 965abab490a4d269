"""The Map-free leaderboard's numbers for a submission zip against a split with ground truth
(``marepo mapfree score``).

Scored frames per scene: the leaderboard's subset (every 5th query line of ``poses.txt``,
:func:`marepo.datasets.mapfree.scored_query_frames`) or, with ``all_frames``, every query frame with a
ground-truth pose. A scored frame without a line in the zip is a failure, and so is every scored frame
of a scene that has no pose file (the leaderboard's pooling), unless ``scenes_in_zip`` limits the
scoring to the scenes the zip holds (e.g. a check of one scene); lines of frames that are not scored are
ignored (and counted). The numbers are :func:`marepo.mapfree_metrics.leaderboard`'s, the evaluate stage's own code.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from marepo.datasets import discover_local, read_scene
from marepo.datasets.discovery import MAPFREE_SPLITS
from marepo.datasets.mapfree import LAYOUT, SCAN_NAMES, frame_number, scored_query_frames
from marepo.datasets.mapfree_submission import Estimate, check_scenes, read_submission
from marepo.mapfree_metrics import MapfreeFrames, leaderboard, scene_frames


def _scene_frames(scene_dir: Path, estimates: dict[int, Estimate],
                  all_frames: bool) -> tuple[MapfreeFrames | None, int]:
    """The scene's scored frames against its estimates (None: no query frame with ground truth), and
    the count of estimates not scored."""
    scene = read_scene(scene_dir, LAYOUT)
    queries = scene.scans[SCAN_NAMES.index("seq1")].frames
    if not all_frames:
        scored = set(scored_query_frames(scene_dir))
        queries = [f for f in queries if f.image_path.relative_to(scene_dir).as_posix() in scored]
    numbers = [frame_number(f.image_path.name) for f in queries]
    if not queries:
        return None, len(estimates)
    missing = Estimate(np.full((4, 4), np.nan), 0.0, 0)
    chosen = [estimates.get(n, missing) for n in numbers]
    frames = scene_frames(scene.scene_id, np.stack([e.pose_c2w_44 for e in chosen]),
                          np.stack([f.pose_c2w_44 for f in queries]), np.stack([f.K_33 for f in queries]),
                          np.array([(f.width, f.height) for f in queries]), np.array([e.confidence for e in chosen]))
    return frames, len(set(estimates) - set(numbers))


def score_submission(zip_path: Path | str, dataset_dir: Path | str, split: str = "val",
                     all_frames: bool = False, scenes_in_zip: bool = False) -> dict:
    """The leaderboard's numbers (``metrics``, official names) and what was scored: scenes, scored
    frames, failures, scenes without a pose file (left out of the scoring with ``scenes_in_zip``),
    submitted lines not scored, and per-scene numbers."""
    root = Path(dataset_dir)
    extraction_root = any((root / name).is_dir() for name in MAPFREE_SPLITS)
    found = discover_local(root, LAYOUT, split if extraction_root else "")
    where = f"{root}/{found.split}" if found.split else str(root)
    submitted = read_submission(zip_path)
    check_scenes(zip_path, submitted, set(found.scenes), where)
    per_scene: list[MapfreeFrames] = []
    not_scored = 0
    scenes = {s: p for s, p in found.scenes.items() if s in submitted} if scenes_in_zip else found.scenes
    for scene_id, prefix in scenes.items():
        frames, extra = _scene_frames(root / prefix, submitted.get(scene_id, {}), all_frames)
        per_scene += [frames] if frames is not None else []
        not_scored += extra
    n_scored = sum(f.t_err_m.size + f.n_failures for f in per_scene)
    if not per_scene:
        raise ValueError(f"{where}: no query frame with a ground-truth pose (the test split's are withheld: "
                         f"score against val)")
    return {"metrics": leaderboard(per_scene), "dataset": where, "subset": "all" if all_frames else "every 5th",
            "scenes": len(per_scene), "scored_frames": n_scored,
            "failures": sum(f.n_failures for f in per_scene),
            "scenes_without_pose_file": sorted(set(found.scenes) - set(submitted)),
            "scenes_in_zip_only": scenes_in_zip,
            "lines_not_scored": not_scored,
            "per_scene": {f.scene: leaderboard([f]) for f in per_scene}}
