"""Released-data details: Map-free val/test scenes, localize's intrinsics matching, pose file formats."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from marepo.datasets import DatasetError, load_depth, read_scene
from marepo.datasets.mapfree import is_depth_file, is_image_file
from marepo.geometry import invert_pose, make_pose, pose_w2c_from_quat_t, quat_wxyz_to_rotmat
from pipelines.stages.localize import list_images, read_intrinsics
from pipelines.stages.pose_files import ace_pose_lines, mapfree_submission_lines, marepo_pose_lines

# The published field lists, written out here independently of pipelines.stages.pose_files.
ACE_PUBLISHED = ["name", "qw", "qx", "qy", "qz", "tx", "ty", "tz", "rot_err_deg", "tr_err_m", "inlier_count"]
MAREPO_PUBLISHED = ["name", "qw", "qx", "qy", "qz", "tx", "ty", "tz", "r_err", "t_err"]


def _jpeg(path, width=8, height=12):
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.full((height, width, 3), 100, np.uint8))


def _mapfree_scene(root, query_poses: str, extra=()):
    """A scene with seq0/frame_00000 (identity) and two seq1 frames; ``query_poses`` for both."""
    for rel in ("seq0/frame_00000.jpg", "seq1/frame_00000.jpg", "seq1/frame_00001.jpg", *extra):
        _jpeg(root / rel)
    (root / "seq1" / "frame_00000.dptnyu.png").write_bytes(b"not an image listed anywhere")
    (root / "seq1" / "frame_00001.dptkitti.png").write_bytes(b"")
    _jpeg(root / "seq1" / "frame_00001.zoedepth_metric.png")  # any suffix is a depth map, even a decodable one
    (root / "poses.txt").write_text("seq0/frame_00000.jpg 1 0 0 0 0 0 0\n"
                                    f"seq1/frame_00000.jpg {query_poses}\nseq1/frame_00001.jpg {query_poses}\n")
    (root / "intrinsics.txt").write_text("seq0/frame_00000.jpg 500 500 4 6 8 12\n"
                                         "seq1/frame_00000.jpg 600 600 4 6 8 12\n"
                                         "seq1/frame_00001.jpg 600 600 4 6 8 12\n")
    return root


def test_depth_files_are_not_images():
    assert is_depth_file("frame_00000.dptnyu.png") and is_depth_file("frame_00000.dptkitti.png")
    assert is_depth_file("frame_00000.depth.png") and is_depth_file("frame_00012.zoedepth_metric.png")
    assert not is_depth_file("frame_00000.jpg") and not is_depth_file("frame_00000.png")
    assert is_image_file("frame_00000.jpg") and not is_image_file("frame_0000.jpg")
    assert not is_image_file("frame_00000.png") and not is_image_file("frame_00000.dptnyu.png")


def test_test_split_queries_without_poses_are_counted_not_problems(tmp_path):
    scene = read_scene(_mapfree_scene(tmp_path / "s00600", "0 0 0 0 0 0 0"), "mapfree")
    assert [len(s.frames) for s in scene.scans] == [1, 0]
    assert len(scene.notes) == 1 and "2 seq1 frames have all-zero poses" in scene.notes[0]


def test_val_split_scene_reads_with_its_depth_files(tmp_path):
    root = _mapfree_scene(tmp_path / "s00460", "0.9 0.1 0.3 0.3 1 2 3")
    scene = read_scene(root, "mapfree")
    assert [len(s.frames) for s in scene.scans] == [1, 2] and not scene.notes
    assert [p.name for p in list_images(root / "seq1")] == ["frame_00000.jpg", "frame_00001.jpg"]


def test_a_zero_pose_of_the_mapping_scan_is_still_a_problem(tmp_path):
    root = _mapfree_scene(tmp_path / "s00000", "1 0 0 0 0 0 0")
    text = (root / "poses.txt").read_text().replace("seq0/frame_00000.jpg 1 0 0 0", "seq0/frame_00000.jpg 0 0 0 0")
    (root / "poses.txt").write_text(text)
    with pytest.raises(DatasetError, match=r"poses.txt:1: quaternion"):
        read_scene(root, "mapfree")


def test_localize_intrinsics_match_the_path_within_the_scene(tmp_path):
    root = _mapfree_scene(tmp_path / "s00000", "1 0 0 0 0 0 0")
    seq0, seq1 = list_images(root / "seq0"), list_images(root / "seq1")
    assert [p.name for p in seq1] == ["frame_00000.jpg", "frame_00001.jpg"]  # depth files left out
    assert read_intrinsics(root / "intrinsics.txt", seq0)[0][0, 0] == 500.0  # not seq1's 600
    assert [K[0, 0] for K in read_intrinsics(root / "intrinsics.txt", seq1)] == [600.0, 600.0]


def test_localize_refuses_an_ambiguous_bare_name(tmp_path):
    root = _mapfree_scene(tmp_path / "s00000", "1 0 0 0 0 0 0")
    elsewhere = tmp_path / "copies" / "frame_00000.jpg"
    _jpeg(elsewhere)
    with pytest.raises(ValueError, match=r"line 1 \(seq0/frame_00000.jpg\) and line 2 \(seq1/frame_00000.jpg\)"):
        read_intrinsics(root / "intrinsics.txt", [elsewhere])


def _poses(n: int) -> np.ndarray:
    rng = np.random.default_rng(0)
    poses = []
    for _ in range(n):
        q = rng.normal(size=4)
        poses.append(make_pose(quat_wxyz_to_rotmat(q / np.linalg.norm(q)), rng.normal(size=3)))
    return np.stack(poses)


def _parse(line: str, fields: list[str]) -> dict:
    values = line.split()
    assert len(values) == len(fields)
    return dict(zip(fields, values))


def test_ace_and_marepo_pose_files_follow_the_published_field_lists():
    poses = _poses(2)
    names = ["frame_00000.jpg", "seq-01-frame-000001.color.png"]
    t_err, r_err = np.array([0.01, 0.2]), np.array([1.5, 7.0])
    ace = ace_pose_lines(names, poses, np.array([812, 0]), (t_err, r_err)).splitlines()
    marepo = marepo_pose_lines(names, poses, (t_err, r_err)).splitlines()
    for i, (a, m) in enumerate(zip(ace, marepo)):
        a, m = _parse(a, ACE_PUBLISHED), _parse(m, MAREPO_PUBLISHED)
        assert a["name"] == m["name"] == names[i]  # the file name with its extension
        w2c = pose_w2c_from_quat_t(np.array([a[k] for k in ("qw", "qx", "qy", "qz")], float),
                                   np.array([a[k] for k in ("tx", "ty", "tz")], float))
        np.testing.assert_allclose(invert_pose(w2c), poses[i], atol=1e-8)  # written world-to-camera
        assert float(a["rot_err_deg"]) == float(m["r_err"]) == r_err[i]
        assert float(a["tr_err_m"]) == float(m["t_err"]) == t_err[i]
    assert [_parse(a, ACE_PUBLISHED)["inlier_count"] for a in ace] == ["812", "0"]
    unknown = marepo_pose_lines(names, poses).splitlines()[0].split()
    assert unknown[-2:] == ["nan", "nan"]  # no ground truth: errors unknown, never invented


def test_a_failed_pose_has_no_submission_line():
    poses = _poses(3)
    poses[1] = np.nan
    lines = mapfree_submission_lines(["seq1/frame_00000.jpg", "seq1/frame_00001.jpg", "seq1/frame_00002.jpg"],
                                     poses, np.array([0.7, 0.9, 0.8])).splitlines()
    assert [line.split()[0] for line in lines] == ["seq1/frame_00000.jpg", "seq1/frame_00002.jpg"]
    assert [line.split()[-1] for line in lines] == ["0.700000", "0.800000"]
    with pytest.raises(ValueError, match="confidence_n: expected 3 values"):
        mapfree_submission_lines(["a", "b", "c"], poses, np.array([1.0]))


def test_seven_scenes_missing_depth_65535_reads_as_no_depth(tmp_path):
    path = tmp_path / "frame-000000.depth.png"
    cv2.imwrite(str(path), np.array([[65535, 1500, 0, 65534]], np.uint16))
    assert load_depth(path).tolist() == [[0.0, 1.5, 0.0, np.float32(65.534)]]
