"""``marepo mapfree score``: the leaderboard's numbers for a zip against a hand-built val split whose
answers follow from the official definitions, and malformed zips refused at the line that is wrong."""

from __future__ import annotations

import json
import zipfile

import cv2
import numpy as np
import pytest

from marepo.datasets.mapfree_submission import SubmissionError, read_submission
from marepo.geometry import invert_pose, make_pose, quat_t_from_pose_w2c, quat_wxyz_to_rotmat
from marepo.mapfree_metrics import (AVG_MEDIAN_R, AVG_MEDIAN_T, AVG_MEDIAN_VCRE, ESTIMATES_PCT, POSE_AUC,
                                    POSE_PRECISION, VCRE_AUC, VCRE_PRECISION)
from marepo.mapfree_score import score_submission
from orchestration.cli import main as cli_main
from pipelines.stages.pose_files import mapfree_submission_lines

W, H = 540, 720
INTRINSICS = f"100 100 270 360 {W} {H}"  # shifts up to 3.9 m keep every virtual point inside the image
MEAN_INV_Z = np.mean([1 / z for z in (1.8, 2.1, 2.4, 2.7, 3.0, 3.3, 3.6)])
Q = np.array([0.8, 0.2, -0.4, 0.4]) / np.linalg.norm([0.8, 0.2, -0.4, 0.4])
GT_C2W = invert_pose(make_pose(quat_wxyz_to_rotmat(Q), np.array([0.3, -0.2, 1.0])))


def _scene(root, query_numbers: list[int]) -> None:
    """A val-like scene: the identity reference frame and query frames ``query_numbers``, all at GT_C2W."""
    frames = ["seq0/frame_00000.jpg"] + [f"seq1/frame_{n:05d}.jpg" for n in query_numbers]
    image = cv2.imencode(".jpg", np.full((H, W, 3), 90, np.uint8))[1].tobytes()
    q, t = quat_t_from_pose_w2c(invert_pose(GT_C2W))
    gt_line = " ".join(repr(float(v)) for v in [*q, *t])
    for rel in frames:
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_bytes(image)
    (root / "seq1" / f"frame_{query_numbers[0]:05d}.dptnyu.png").write_bytes(b"estimated depth, not read")
    (root / "poses.txt").write_text("seq0/frame_00000.jpg 1 0 0 0 0 0 0\n" +
                                    "".join(f"{rel} {gt_line}\n" for rel in frames[1:]))
    (root / "intrinsics.txt").write_text("".join(f"{rel} {INTRINSICS}\n" for rel in frames))


@pytest.fixture(scope="module")
def val_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("mapfree")
    # Frame 3 is skipped: query lines 0, 5, 10 are frames 0, 6, 11 (not 0, 5, 10).
    _scene(root / "val" / "s00460", [n for n in range(13) if n != 3])
    _scene(root / "val" / "s00461", [0, 1, 2])  # scored: frame 0 only
    return root


def _moved(d_cam_x: float) -> np.ndarray:
    est = GT_C2W.copy()
    est[:3, 3] += GT_C2W[:3, 0] * d_cam_x
    return est


def _zip(path, files: dict[str, str]):
    with zipfile.ZipFile(path, "w") as z:
        for name, text in files.items():
            z.writestr(name, text)
    return path


@pytest.fixture
def submission(tmp_path):
    """s00460: frame 0 exact (confidence 5), frame 6 10 cm off (3), frame 11 missing, frame 1 not scored;
    no pose file for s00461."""
    text = mapfree_submission_lines(["seq1/frame_00000.jpg", "seq1/frame_00006.jpg", "seq1/frame_00001.jpg"],
                                    np.stack([_moved(0.0), _moved(0.1), _moved(2.0)]), np.array([5.0, 3.0, 9.0]))
    return _zip(tmp_path / "submission.zip", {"pose_s00460.txt": text}), text


def test_score_gives_the_leaderboard_numbers_on_the_scored_subset(val_root, submission):
    result = score_submission(submission[0], val_root, "val")
    assert (result["scenes"], result["scored_frames"], result["failures"]) == (2, 4, 2)
    assert result["scenes_without_pose_file"] == ["s00461"] and result["lines_not_scored"] == 1
    m = result["metrics"]
    # Medians over the one scene with estimates (errors 0 and 0.1 m; VCRE 0 and 100 * 0.1 * mean(1/z) px).
    assert abs(m[AVG_MEDIAN_T] - 0.05) < 1e-9 and abs(m[AVG_MEDIAN_R]) < 1e-6
    assert abs(m[AVG_MEDIAN_VCRE] - 100 * 0.1 * MEAN_INV_Z / 2) < 1e-9
    # Both estimates correct; 4 scored frames: precision 2/4, AUC 1 * 1/4 + 1 * 1/4.
    for name in (POSE_PRECISION, POSE_AUC, VCRE_PRECISION, VCRE_AUC):
        assert m[name] == pytest.approx(0.5, abs=1e-12)
    assert m[ESTIMATES_PCT] == pytest.approx(50.0)
    every = score_submission(submission[0], val_root / "val", all_frames=True)  # a split folder works too
    assert (every["scored_frames"], every["failures"], every["lines_not_scored"]) == (15, 12, 0)


def test_score_cli_prints_the_table_and_json(val_root, submission, capsys):
    assert cli_main(["mapfree", "score", str(submission[0]), "--dataset", str(val_root)]) == 0
    out = capsys.readouterr().out
    assert f"| {VCRE_PRECISION} | 0.5000 |" in out and "4 scored frames" in out and "s00461" in out
    assert cli_main(["mapfree", "score", str(submission[0]), "--dataset", str(val_root), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["metrics"][ESTIMATES_PCT] == 50.0 and result["failures"] == 2


def test_scenes_in_zip_scores_only_the_zips_scenes(val_root, submission, capsys):
    """A one-scene check: s00461 (no pose file) is left out instead of counting its scored frame as failed."""
    result = score_submission(submission[0], val_root, "val", scenes_in_zip=True)
    assert (result["scenes"], result["scored_frames"], result["failures"]) == (1, 3, 1)
    assert result["metrics"][ESTIMATES_PCT] == pytest.approx(200 / 3)
    assert result["scenes_without_pose_file"] == ["s00461"] and list(result["per_scene"]) == ["s00460"]
    assert cli_main(["mapfree", "score", str(submission[0]), "--dataset", str(val_root), "--scenes-in-zip",
                     "--all-frames"]) == 0
    out = capsys.readouterr().out
    assert "1 scenes, 12 scored frames (all query frames)" in out and "(left out: --scenes-in-zip)" in out


@pytest.mark.parametrize("edit, message", [
    (lambda lines: lines[:1] + [lines[1] + " 7"] + lines[2:], r"pose_s00460\.txt:2: expected 9 fields"),
    (lambda lines: [lines[0].replace("seq1/frame_00000.jpg", "seq1/img_0.jpg")] + lines[1:],
     r"pose_s00460\.txt:1: frame path 'seq1/img_0\.jpg'"),
    (lambda lines: lines[:2] + [" ".join(["seq1/frame_00009.jpg", "2", "0", "0", "0", "0", "0", "0", "1"])],
     r"pose_s00460\.txt:3: quaternion .* norm 2\.0"),
    (lambda lines: lines + [lines[0].replace(" 5.000000", " 1.000000")],
     r"pose_s00460\.txt:4: duplicate frame seq1/frame_00000\.jpg \(first at line 1\)"),
    (lambda lines: lines[:1] + [" ".join(lines[1].split()[:4] + ["nan"] + lines[1].split()[5:])] + lines[2:],
     r"pose_s00460\.txt:2: fields 2-9 must be finite"),
])
def test_a_malformed_line_is_refused_with_its_file_and_line(tmp_path, val_root, submission, edit, message, capsys):
    lines = submission[1].splitlines()
    bad = _zip(tmp_path / "bad.zip", {"pose_s00460.txt": "\n".join(edit(lines)) + "\n"})
    with pytest.raises(SubmissionError, match=message):
        read_submission(bad)
    assert cli_main(["mapfree", "score", str(bad), "--dataset", str(val_root)]) == 2
    assert "pose_s00460.txt:" in capsys.readouterr().err


def test_unknown_scenes_and_stray_files_are_refused(tmp_path, val_root, submission):
    unknown = _zip(tmp_path / "unknown.zip", {"pose_s00460.txt": submission[1], "pose_s09999.txt": submission[1]})
    with pytest.raises(SubmissionError, match=r"pose_s09999\.txt: scene s09999 is not in .*val"):
        score_submission(unknown, val_root, "val")
    stray = _zip(tmp_path / "stray.zip", {"pose_s00460.txt": submission[1], "notes.txt": "hi"})
    with pytest.raises(SubmissionError, match=r"notes\.txt: not a pose file"):
        read_submission(stray)
    with pytest.raises(SubmissionError, match="not a readable zip"):
        read_submission(tmp_path / "missing.zip")
