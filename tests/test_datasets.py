"""Readers and validation of both layouts: one test per bad-input kind, naming the right file and line."""

from __future__ import annotations

import json
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest

from marepo.datasets import DatasetError, Problem, list_scenes, local_names, read_scene
from marepo.datasets.synth import SynthConfig, generate_dataset
from marepo.datasets.validate import validate_dataset
from marepo.geometry import invert_pose, quat_t_from_pose_w2c, quat_wxyz_to_rotmat
from orchestration.cli import main
from pipelines.stages.dataset_validation import check_scene_sample

TINY = SynthConfig(scenes=1, frames_per_scan=3, width=24, height=32, objects=4)


@pytest.fixture(scope="module")
def pristine(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("pristine")
    return {layout: generate_dataset(TINY, layout, root / layout) / "s00000" for layout in ("mapfree", "dsac")}


@pytest.fixture
def mapfree_scene(pristine, tmp_path) -> Path:
    return Path(shutil.copytree(pristine["mapfree"], tmp_path / "s00000"))


@pytest.fixture
def dsac_scene(pristine, tmp_path) -> Path:
    return Path(shutil.copytree(pristine["dsac"], tmp_path / "s00000"))


def problems_of(scene: Path):
    """Reader and validator must agree on the problems of a scene (the validator may find more)."""
    with pytest.raises(DatasetError) as info:
        read_scene(scene)
    from_validate = validate_dataset(scene)
    assert set(info.value.problems) <= set(from_validate)
    return from_validate


def assert_problem(problems, file: Path, line: int | None, text: str) -> None:
    hits = [p for p in problems if p.file == str(file) and p.line == line and text in p.message]
    assert hits, f"no problem '{text}' at {file}:{line}; got:\n" + "\n".join(map(str, problems))


def edit_line(path: Path, lineno: int, fn) -> None:
    lines = path.read_text().splitlines()
    lines[lineno - 1] = fn(lines[lineno - 1])
    path.write_text("\n".join(lines) + "\n")


def replace_field(index: int, value: str):
    def fn(line: str) -> str:
        tokens = line.split()
        tokens[index] = value
        return " ".join(tokens)
    return fn


# ---- valid data --------------------------------------------------------------------------------------

def test_valid_scenes_read_in_both_layouts(pristine):
    for layout, scene_dir in pristine.items():
        assert validate_dataset(scene_dir.parent) == []
        assert list_scenes(scene_dir.parent) == ["s00000"]
        scene = read_scene(scene_dir)
        assert scene.layout == layout and [len(s.frames) for s in scene.scans] == [3, 3]
        frame = scene.scans[0].frames[1]
        assert frame.K_33.shape == (3, 3) and frame.depth_path is not None and frame.depth_path.is_file()
        R = frame.pose_c2w_44[:3, :3]
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-9)
        assert (frame.width, frame.height) == ((24, 32) if layout == "mapfree" else (32, 24))
    # The first mapping frame is the world origin (Map-free's reference-frame convention).
    assert np.allclose(read_scene(pristine["mapfree"]).scans[0].frames[0].pose_c2w_44, np.eye(4), atol=1e-9)


def test_mapfree_poses_are_world_to_camera_quaternions(pristine):
    scene = read_scene(pristine["mapfree"])
    frame = scene.scans[1].frames[2]
    line = next(l for l in (pristine["mapfree"] / "poses.txt").read_text().splitlines()
                if l.startswith("seq1/frame_00002.jpg"))
    values = np.array(line.split()[1:], dtype=float)
    q, t = quat_t_from_pose_w2c(invert_pose(frame.pose_c2w_44))
    assert np.allclose(values[:4], q, atol=1e-12) and np.allclose(values[4:], t, atol=1e-12)
    # Camera centre c = -R^T t, as the Map-free documentation states.
    centre = -quat_wxyz_to_rotmat(values[:4]).T @ values[4:]
    assert np.allclose(centre, frame.pose_c2w_44[:3, 3], atol=1e-9)


def test_dsac_calibration_as_focal_or_3x3(dsac_scene):
    calib = dsac_scene / "train" / "calibration" / "frame_00001.calibration.txt"
    focal = float(calib.read_text())
    assert read_scene(dsac_scene).scans[0].frames[1].K_33[0, 2] == 32 / 2  # default principal point W/2
    calib.write_text(f"{focal} 0 15.25\n0 {focal * 1.01} 11.5\n0 0 1\n")
    K = read_scene(dsac_scene).scans[0].frames[1].K_33
    assert np.allclose(K, [[focal, 0, 15.25], [0, focal * 1.01, 11.5], [0, 0, 1]])


# ---- Map-free bad inputs -----------------------------------------------------------------------------

def test_missing_image(mapfree_scene):
    (mapfree_scene / "seq0" / "frame_00001.jpg").unlink()
    assert_problem(problems_of(mapfree_scene), mapfree_scene / "seq0" / "frame_00001.jpg", None, "missing image")


def test_unreadable_image(mapfree_scene):
    (mapfree_scene / "seq1" / "frame_00000.jpg").write_bytes(b"this is not an image")
    assert_problem(problems_of(mapfree_scene), mapfree_scene / "seq1" / "frame_00000.jpg", None, "unreadable image")


def test_corrupt_truncated_image_found_by_validation(mapfree_scene):
    image = mapfree_scene / "seq0" / "frame_00002.jpg"
    image.write_bytes(image.read_bytes()[:-200])  # the header still parses; the pixel data is cut
    read_scene(mapfree_scene)  # the fast reader does not decode pixels
    assert_problem(validate_dataset(mapfree_scene), image, None, "truncated")


def test_missing_pose_line(mapfree_scene):
    poses = mapfree_scene / "poses.txt"
    lines = poses.read_text().splitlines()
    poses.write_text("\n".join(l for l in lines if not l.startswith("seq0/frame_00001.jpg")) + "\n")
    assert_problem(problems_of(mapfree_scene), poses, None, "no pose line for seq0/frame_00001.jpg")


def test_missing_intrinsics_line(mapfree_scene):
    intrinsics = mapfree_scene / "intrinsics.txt"
    lines = intrinsics.read_text().splitlines()
    intrinsics.write_text("\n".join(lines[:-1]) + "\n")
    problems = problems_of(mapfree_scene)
    assert_problem(problems, intrinsics, None, "no intrinsics line for seq1/frame_00002.jpg (listed at poses.txt:")
    # One problem for the one missing line (not one for the image on disk and another for the pose line).
    assert len(problems) == 1, "\n".join(map(str, problems))


def test_malformed_number(mapfree_scene):
    edit_line(mapfree_scene / "poses.txt", 2, replace_field(5, "1.2.3"))
    assert_problem(problems_of(mapfree_scene), mapfree_scene / "poses.txt", 2, "malformed number '1.2.3'")


def test_wrong_field_count(mapfree_scene):
    edit_line(mapfree_scene / "intrinsics.txt", 4, lambda l: l + " 7")
    assert_problem(problems_of(mapfree_scene), mapfree_scene / "intrinsics.txt", 4, "got 8 fields")


def test_nan_and_inf(mapfree_scene):
    edit_line(mapfree_scene / "intrinsics.txt", 3, replace_field(3, "nan"))
    edit_line(mapfree_scene / "poses.txt", 5, replace_field(7, "inf"))
    problems = problems_of(mapfree_scene)
    assert_problem(problems, mapfree_scene / "intrinsics.txt", 3, "NaN or Inf")
    assert_problem(problems, mapfree_scene / "poses.txt", 5, "NaN or Inf")
    # One problem per cause: the rejected lines' frames are not reported again as "no pose line".
    assert len(problems) == 2, "\n".join(map(str, problems))
    with pytest.raises(DatasetError) as info:
        read_scene(mapfree_scene)
    assert str(info.value).splitlines()[0] == str(problems[0])  # the root problem comes first


@pytest.mark.parametrize("name, why", [("seq0/..", "'..' would leave its folder"),
                                       ("/etc/passwd", "is absolute"),
                                       ("seq0/a\\b.jpg", "contains a path separator")])
def test_frame_paths_that_escape_the_scene_folder_are_refused(mapfree_scene, name, why):
    for file in ("poses.txt", "intrinsics.txt"):
        edit_line(mapfree_scene / file, 2, replace_field(0, name))
    problems = problems_of(mapfree_scene)
    for file in ("poses.txt", "intrinsics.txt"):
        assert_problem(problems, mapfree_scene / file, 2, why)


def test_scene_and_frame_names_with_separators_are_refused(pristine, tmp_path):
    dataset = tmp_path / "data"
    bad_scene = Path(shutil.copytree(pristine["mapfree"], dataset / "bad\\scene"))
    with pytest.raises(DatasetError, match=r"scene id 'bad\\\\scene' contains a path separator"):
        list_scenes(dataset, "mapfree")
    assert_problem(validate_dataset(dataset), bad_scene, None, "contains a path separator")
    with pytest.raises(DatasetError, match="refused"):
        read_scene(bad_scene)
    dsac = Path(shutil.copytree(pristine["dsac"], tmp_path / "s00000"))
    image = sorted((dsac / "train" / "rgb").iterdir())[0]
    image.rename(image.with_name("a\\" + image.name))
    assert_problem(problems_of(dsac), image.with_name("a\\" + image.name), None, "frame id")


def test_non_unit_quaternion(mapfree_scene):
    edit_line(mapfree_scene / "poses.txt", 4, replace_field(1, "0.5"))
    assert_problem(problems_of(mapfree_scene), mapfree_scene / "poses.txt", 4, "not unit-norm")


def test_non_positive_focal(mapfree_scene):
    edit_line(mapfree_scene / "intrinsics.txt", 6, replace_field(2, "-10"))
    assert_problem(problems_of(mapfree_scene), mapfree_scene / "intrinsics.txt", 6, "focal length must be positive")


def test_image_size_differs_from_intrinsics(mapfree_scene):
    edit_line(mapfree_scene / "intrinsics.txt", 1, replace_field(5, "25"))
    assert_problem(problems_of(mapfree_scene), mapfree_scene / "intrinsics.txt", 1, "is 24x32 (WxH) but the "
                                                                                     "intrinsics say 25x32")


def test_duplicate_frame_id(mapfree_scene):
    poses = mapfree_scene / "poses.txt"
    lines = poses.read_text().splitlines()
    poses.write_text("\n".join(lines + [lines[1]]) + "\n")
    assert_problem(problems_of(mapfree_scene), poses, len(lines) + 1, "duplicate frame id 'seq0/frame_00001.jpg' "
                                                                      "(first at line 2)")


def test_empty_scan(mapfree_scene):
    for image in (mapfree_scene / "seq1").iterdir():
        image.unlink()
    for name in ("poses.txt", "intrinsics.txt"):
        path = mapfree_scene / name
        path.write_text("\n".join(l for l in path.read_text().splitlines() if not l.startswith("seq1/")) + "\n")
    assert_problem(problems_of(mapfree_scene), mapfree_scene / "seq1", None, "scan seq1 is empty")


def test_validation_reports_folders_that_are_not_scenes(mapfree_scene):
    (mapfree_scene.parent / "s00001").mkdir()
    (mapfree_scene.parent / "_markers").mkdir()  # underscore and hidden folders are not scenes by convention
    assert validate_dataset(mapfree_scene.parent) == [
        Problem(str(mapfree_scene.parent / "s00001"), None, "folder is not a mapfree scene (skipped by the readers)")]


def test_dataset_error_survives_pickling(mapfree_scene):
    (mapfree_scene / "intrinsics.txt").unlink()
    with pytest.raises(DatasetError) as info:
        read_scene(mapfree_scene)
    copy = pickle.loads(pickle.dumps(info.value))
    assert copy.problems == info.value.problems and str(copy) == str(info.value)


def test_missing_poses_file(mapfree_scene):
    (mapfree_scene / "poses.txt").unlink()
    problems = problems_of(mapfree_scene)
    assert_problem(problems, mapfree_scene / "poses.txt", None, "missing poses.txt")
    assert len(problems) == 1, "\n".join(map(str, problems))  # no frame or scan repeats it


@pytest.mark.parametrize("content", ["", "# frame_path qw qx qy qz tx ty tz\n\n"])
def test_empty_poses_file_is_one_problem(mapfree_scene, content):
    (mapfree_scene / "poses.txt").write_text(content)
    problems = problems_of(mapfree_scene)
    assert_problem(problems, mapfree_scene / "poses.txt", None, "empty: expected one line 'frame_path qw")
    assert len(problems) == 1, "\n".join(map(str, problems))  # not one line per frame and scan


# ---- DSAC* bad inputs --------------------------------------------------------------------------------

def test_dsac_mismatched_file_counts(dsac_scene):
    (dsac_scene / "test" / "poses" / "frame_00001.pose.txt").unlink()
    assert_problem(problems_of(dsac_scene), dsac_scene / "test", None, "rgb: 3, poses: 2, calibration: 3")


def test_dsac_non_orthonormal_rotation(dsac_scene):
    pose_file = dsac_scene / "train" / "poses" / "frame_00002.pose.txt"
    pose = np.loadtxt(pose_file)
    pose[:3, :3] *= 1.1
    np.savetxt(pose_file, pose)
    assert_problem(problems_of(dsac_scene), pose_file, None, "not orthonormal")


def test_dsac_malformed_number_names_line(dsac_scene):
    pose_file = dsac_scene / "train" / "poses" / "frame_00000.pose.txt"
    edit_line(pose_file, 3, replace_field(1, "x0.5"))
    assert_problem(problems_of(dsac_scene), pose_file, 3, "malformed number 'x0.5'")


def test_dsac_nan_in_pose(dsac_scene):
    pose_file = dsac_scene / "test" / "poses" / "frame_00002.pose.txt"
    edit_line(pose_file, 2, replace_field(3, "NaN"))
    assert_problem(problems_of(dsac_scene), pose_file, 2, "NaN or Inf")


def test_dsac_non_positive_focal(dsac_scene):
    calib = dsac_scene / "test" / "calibration" / "frame_00000.calibration.txt"
    calib.write_text("0\n")
    assert_problem(problems_of(dsac_scene), calib, None, "focal length must be positive")


def test_dsac_bad_calibration_shape(dsac_scene):
    calib = dsac_scene / "test" / "calibration" / "frame_00000.calibration.txt"
    calib.write_text("500 500\n")
    assert_problem(problems_of(dsac_scene), calib, None, "one focal length or a 3x3 K")


def test_dsac_duplicate_frame_id(dsac_scene):
    rgb = dsac_scene / "train" / "rgb"
    shutil.copy(rgb / "frame_00001.jpg", rgb / "frame_00001.color.png")  # same id, second extension
    for sub, name in (("poses", "frame_00001b.pose.txt"), ("calibration", "frame_00001b.calibration.txt")):
        shutil.copy(next((dsac_scene / "train" / sub).iterdir()), dsac_scene / "train" / sub / name)
    assert_problem(problems_of(dsac_scene), rgb / "frame_00001.jpg", None, "duplicate frame id 'frame_00001'")


def test_dsac_empty_scan(dsac_scene):
    for sub in ("rgb", "poses", "calibration", "depth"):
        for f in (dsac_scene / "test" / sub).iterdir():
            f.unlink()
    assert_problem(problems_of(dsac_scene), dsac_scene / "test", None, "scan test is empty")


def test_dsac_image_size_differs_from_depth_found_by_validation(dsac_scene, pristine):
    depth = dsac_scene / "train" / "depth" / "frame_00000.depth.png"
    shutil.copy(pristine["mapfree"] / "seq0" / "frame_00000.depth.png", depth)  # portrait 24x32
    assert_problem(validate_dataset(dsac_scene), depth, None, "depth map is 24x32, image is 32x24")


# ---- CLI ---------------------------------------------------------------------------------------------

def test_validate_cli_exit_codes_and_output(mapfree_scene, capsys):
    assert main(["datasets", "validate", str(mapfree_scene.parent)]) == 0
    scene = read_scene(mapfree_scene)
    frames = [len(scan.frames) for scan in scene.scans]
    assert capsys.readouterr().err.splitlines() == [
        f"dataset: 1 scene(s) checked, valid frames read: {frames[0]} seq0, {frames[1]} seq1",
        f"{mapfree_scene.parent}: OK"]
    edit_line(mapfree_scene / "poses.txt", 2, replace_field(1, "2.0"))
    assert main(["datasets", "validate", str(mapfree_scene.parent)]) == 1
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1 and out[0].startswith(f"{mapfree_scene / 'poses.txt'}:2: quaternion (qw qx qy qz) is not")
    assert main(["datasets", "validate", str(mapfree_scene), "--json"]) == 1
    report = json.loads(capsys.readouterr().out)
    assert report["ok"] is False and report["problems"][0]["line"] == 2
    assert report["checked"][""][0]["scene"] == mapfree_scene.name and report["checked"][""][0]["problems"] == 1


def _sampled_problems(scene: Path, layout: str, per_scan: int = 1) -> list[Problem]:
    """Preflight's check of a local scene: its text files, ``per_scan`` frames per scan read."""
    names = local_names(scene)
    payload = {"dataset": str(scene.parent), "scene_prefix": scene.name, "layout": layout}
    return check_scene_sample(payload, names, per_scan)


def test_a_sampled_check_parses_every_text_line_and_reads_only_the_sample(mapfree_scene, pristine, tmp_path):
    dsac_scene = Path(shutil.copytree(pristine["dsac"], tmp_path / "dsac" / "s00000"))
    assert _sampled_problems(mapfree_scene, "mapfree") == []  # unread frames are not "missing" or "empty"
    assert _sampled_problems(dsac_scene, "dsac") == []
    poses = mapfree_scene / "poses.txt"  # a bad line of a frame whose image is not read is still found
    lines = poses.read_text().splitlines()
    lines[2] = " ".join(lines[2].split()[:1] + ["2"] + lines[2].split()[2:])
    poses.write_text("\n".join(lines) + "\n")
    assert [(p.file, p.line) for p in _sampled_problems(mapfree_scene, "mapfree")] == [(str(poses), 3)]
    # DSAC*: per-frame files are read for the sampled frames (the first of each scan, here) only ...
    calibration = sorted((dsac_scene / "train" / "calibration").iterdir())
    calibration[-1].write_text("not a number\n")
    assert _sampled_problems(dsac_scene, "dsac") == []
    calibration[0].write_text("not a number\n")
    assert [p.file for p in _sampled_problems(dsac_scene, "dsac")] == [str(calibration[0])]
    # ... and the file counts from the listing alone.
    sorted((dsac_scene / "test" / "poses").iterdir())[1].unlink()
    assert any("file counts differ" in p.message for p in _sampled_problems(dsac_scene, "dsac"))
