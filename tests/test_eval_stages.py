"""Stages ``finetune`` and ``evaluate`` and ``marepo localize`` on one tiny synthetic scene (no Ray):
a random-weight encoder, a briefly trained ``orig`` head and a small regressor stand in for a run."""

import dataclasses
import io
import json
import shutil
import zipfile
from pathlib import Path
from types import SimpleNamespace

import mlflow
import numpy as np
import pytest
import torch

from eval_helpers import SCENE, tiny_eval_run
from marepo.datasets import read_scene
from marepo.geometry import invert_pose, mean_pose_c2w, pose_w2c_from_quat_t
from marepo.mapfree_score import score_submission
from marepo.mapfree_metrics import AVG_MEDIAN_T, ESTIMATES_PCT, METRIC_NAMES, VCRE_AUC, VCRE_PRECISION
from marepo.metrics import THRESHOLDS, pose_errors
from marepo.regressor import MarepoRegressor
from marepo.regressor.checkpoint import load_marepo_regressor, save_marepo_regressor
from orchestration import registry, tracking
from orchestration.cli import main as cli_main
from orchestration.eval_runner import run_evaluate, run_finetune
from orchestration.run_status import pipeline_status
from pipelines.stages import evaluate, finetune
from pipelines.stages.train_init import init_key
from pipelines.store import shards, verify
from pipelines.store.storage import Storage


def _read_pose_file(text: str, n_fields: int) -> dict[str, np.ndarray]:
    """name -> c2w pose of an official-format pose file (w2c quaternion + translation per line)."""
    out = {}
    for line in text.strip().splitlines():
        fields = line.split()
        assert len(fields) == n_fields
        out[fields[0]] = invert_pose(pose_w2c_from_quat_t(np.array(fields[1:5], float), np.array(fields[5:8], float)))
    return out


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("evalworld")
    # Read as stored (orientation native, short side 48), not as localize's fallbacks would: localize
    # must take them from the run's config to reproduce the evaluated poses.
    cfg, scene, run_storage = tiny_eval_run(root, "e", {
        "preprocess": {"orientation": "native"},
        "generate": {"variants": 2},
        "regressor": {"optim": {"finetune_batch_size": 4, "finetune_epochs": 2, "finetune_lr": 1e-3}}})
    tracking_uri = f"sqlite:///{root / 'mlflow.db'}"
    parent = tracking.start_stage_run(tracking_uri, "eval-tests", None, "pipeline", {})
    run_finetune(cfg, parent, run_storage, tracking_uri)
    run_evaluate(cfg, parent, run_storage, tracking_uri)
    return SimpleNamespace(root=root, cfg=cfg, scene=scene, storage=run_storage, tracking_uri=tracking_uri,
                           parent=parent)


def test_finetune_trains_on_the_mapping_scan_only(world):
    storage = world.storage
    data = storage.child(f"finetune/{SCENE}/data")
    table = data.read_parquet(data.read_parquet("manifest.parquet").column("key").to_pylist())
    mapping_ids = [f.frame_id for f in world.scene.scans[0].frames]
    rows = shards.decode_batch(table)
    assert sorted(set(rows["frame"])) == sorted(mapping_ids)
    # Seen by the scene's own orig head, read in place (no copies of the head or encoder under data/).
    assert set(data.read_parquet("manifest.parquet").column("direction").to_pylist()) == {"orig"}
    assert not data.list("heads/") and not data.list("encoder/")
    assert len(rows["frame"]) == len(mapping_ids) * 3  # original + 2 variants each
    # The originals carry the mapping scan's poses (frame ids alone may repeat across scans).
    mapping_poses = {f.frame_id: f.pose_c2w_44 for f in world.scene.scans[0].frames}
    for i in np.flatnonzero(rows["variant"] == -1):
        pose = rows["pose_c2w_b44"][i].astype(np.float64)
        pose[:3, 3] += rows["mean_b3"][i]
        np.testing.assert_allclose(pose, mapping_poses[rows["frame"][i]], atol=1e-4)
    base = load_marepo_regressor(io.BytesIO(storage.read_bytes(evaluate.regressor_key("regressor"))))
    tuned = load_marepo_regressor(io.BytesIO(storage.read_bytes(finetune.model_key(SCENE))))
    changed = [k for k, v in base.state_dict().items() if not torch.equal(v, tuned.state_dict()[k])]
    assert "fc_t.weight" in changed and len(changed) > len(base.state_dict()) // 2
    assert storage.read_json("finetune/_SUCCESS")["scenes"][0]["frames"] == len(mapping_ids)


def test_evaluate_report_table_and_pose_files_agree(world):
    storage = world.storage
    report = storage.read_json("eval/report.json")
    assert sorted(report["methods"]) == ["ace", "constant", "marepo", "marepo_s"]
    # Pose files name the image files and hold the stored (portrait) cameras' poses.
    gt = {f.image_path.name: f.pose_c2w_44 for f in read_scene(world.root / "data" / SCENE, "mapfree").scans[1].frames}
    # The leaderboard's subset of the 6 query frames: query lines 0 and 5 of poses.txt.
    gt = {name: gt[name] for name in ("frame_00000.jpg", "frame_00005.jpg")}
    table = storage.read_bytes("eval/table.md").decode()
    for method, result in report["methods"].items():
        n_fields = 11 if method == "ace" else 10  # ACE's inlier count last
        poses = _read_pose_file(storage.read_bytes(f"eval/poses/{method}/{SCENE}.txt").decode(), n_fields)
        assert sorted(poses) == sorted(gt)
        names = sorted(gt)
        t_err, r_err = pose_errors(np.stack([poses[n] for n in names]), np.stack([gt[n] for n in names]))
        scene = result["scenes"][0]
        assert scene["median_t_m"] == pytest.approx(float(np.median(t_err)), abs=1e-6)
        assert scene["median_r_deg"] == pytest.approx(float(np.median(r_err)), abs=1e-4)
        # The constant pose computes nothing per frame: no fps (the table prints "-").
        assert (scene["fps"] is None) if method == "constant" else (scene["fps"] > 0)
        assert result["average"]["median_t_m"] == scene["median_t_m"]
        assert f"{scene['median_t_m'] * 100:.1f} / {scene['median_r_deg']:.2f}" in table
    for name in ("error_cdf.png", "trajectories_ace.png", "trajectories_marepo.png", "trajectories_marepo_s.png"):
        assert storage.read_bytes(f"eval/plots/{name}")[:4] == b"\x89PNG"
    # The world's regressor.pt was saved without a start record: the report and the table say so.
    assert report["marepo_started_from"].startswith("not recorded")
    assert f"- marepo's training started from: {report['marepo_started_from']}" in table.splitlines()


def _evaluate_with_start(world, root: Path, start_bytes: bytes, methods: list[str]) -> dict:
    """Evaluate ``methods`` on a copy of the world's run whose training started from ``start_bytes``
    (regressor.init)."""
    shutil.copytree(world.root / "runs" / "e", root / "runs" / "e")
    cfg = dataclasses.replace(world.cfg, run=dataclasses.replace(world.cfg.run, storage=str(root / "runs")),
                              regressor=dataclasses.replace(world.cfg.regressor, init="start.pt"),
                              evaluate=dataclasses.replace(world.cfg.evaluate, methods=methods))
    storage = Storage.from_uri(cfg.run.storage).child("e")
    storage.write_bytes(init_key(cfg.train), start_bytes)  # the train stage's copy of the init
    for key in storage.list("eval/"):
        storage.delete(key)
    return evaluate.run(cfg, storage)


def test_evaluate_scores_where_the_training_started_beside_marepo(world, tmp_path):
    # The start's own row (method marepo_init) says what the training on the run's scenes added: the
    # trained weights as the start give marepo's poses exactly; other weights give other poses.
    trained = world.storage.read_bytes(evaluate.regressor_key("regressor"))
    with_start = ["ace", "marepo", "marepo_s", "marepo_init", "constant"]
    same = _evaluate_with_start(world, tmp_path / "same", trained, with_start)
    assert list(same["methods"]) == ["ace", "marepo", "marepo_s", "marepo_init", "constant"]
    poses = tmp_path / "same" / "runs" / "e" / "eval" / "poses"
    assert (poses / "marepo_init" / f"{SCENE}.txt").read_text() == (poses / "marepo" / f"{SCENE}.txt").read_text()
    torch.manual_seed(7)
    buf = io.BytesIO()
    save_marepo_regressor(MarepoRegressor(world.cfg.regressor), buf)
    other = _evaluate_with_start(world, tmp_path / "other", buf.getvalue(), with_start)
    marepo, start = (other["methods"][m]["average"] for m in ("marepo", "marepo_init"))
    assert marepo["median_t_m"] == same["methods"]["marepo"]["average"]["median_t_m"]
    assert (start["median_t_m"], start["median_r_deg"]) != (marepo["median_t_m"], marepo["median_r_deg"])
    table = (tmp_path / "other" / "runs" / "e" / "eval" / "table.md").read_text()
    assert f"- {evaluate.METHOD_NAMES['marepo_init']}: {evaluate.METHOD_MEANINGS['marepo_init']}" in table.splitlines()
    # Not asked for (the default methods): no start row, though the training has one.
    default = _evaluate_with_start(world, tmp_path / "default", buf.getvalue(), evaluate.EvaluateConfig().methods)
    assert "marepo_init" not in default["methods"] and "marepo" in default["methods"]


def test_constant_pose_is_the_mean_mapping_pose_for_every_frame(world):
    scene = read_scene(world.root / "data" / SCENE, "mapfree")
    expected_c2w = mean_pose_c2w(np.stack([f.pose_c2w_44 for f in scene.scans[0].frames]))
    poses = _read_pose_file(world.storage.read_bytes(f"eval/poses/constant/{SCENE}.txt").decode(), 10)
    assert len(poses) == 2  # the leaderboard's subset: every 5th of the 6 query frames
    for pose in poses.values():
        np.testing.assert_allclose(pose, expected_c2w, atol=1e-5)
    table = world.storage.read_bytes("eval/table.md").decode()
    rows = [line for line in table.splitlines() if line.startswith("| constant pose |")]
    assert len(rows) == 3 and rows[1].endswith("| - |")  # no throughput: it computes nothing per frame
    assert f"- constant pose: {evaluate.METHOD_MEANINGS['constant']}" in table


def test_evaluate_is_tracked_in_mlflow(world):
    mlc = tracking.client(world.tracking_uri)
    runs = mlc.search_runs([mlc.get_run(world.parent).info.experiment_id],
                           f"tags.mlflow.parentRunId = '{world.parent}'")
    by_stage = {r.data.tags[tracking.STAGE_TAG]: r for r in runs}
    assert set(by_stage) == {"finetune", "evaluate"}
    run = by_stage["evaluate"]
    report = world.storage.read_json("eval/report.json")
    assert run.data.metrics["marepo/median_t_m"] == pytest.approx(report["methods"]["marepo"]["average"]["median_t_m"])
    assert f"marepo_s/{SCENE}/pct_10cm5deg" in run.data.metrics
    assert {a.path for a in mlc.list_artifacts(run.info.run_id)} >= {"report.json", "table.md", "plots"}


REGRESSOR_OF_METHOD = {"marepo": "train/regressor/regressor.pt", "marepo_s": f"finetune/{SCENE}/regressor.pt"}


@pytest.mark.parametrize("method", ["ace", "marepo", "marepo_s"])
def test_localize_takes_the_runs_settings_and_reproduces_the_evaluated_poses(world, tmp_path, capsys, method):
    scene_dir = world.root / "data" / SCENE
    run_dir = world.root / "runs" / "e"
    out = tmp_path / "out"
    how = ["--method", "ace"] if method == "ace" else ["--regressor", str(run_dir / REGRESSOR_OF_METHOD[method])]
    rc = cli_main(["localize", "--images", str(scene_dir / "seq1"), "--head", str(run_dir / "heads" / SCENE / "orig.pt"),
                   *how, "--intrinsics", str(scene_dir / "intrinsics.txt"), "--out", str(out)])
    assert rc == 0
    printed = capsys.readouterr().out.splitlines()
    config = str((run_dir / "config.yaml").resolve())
    assert printed[:5] == [f"short_side: 48 ({config})", f"orientation: native ({config})",
                           f"precision: auto ({config})",
                           f"encoder: {(run_dir / 'encoder' / 'encoder.pt').resolve()} (the run's encoder)",
                           f"ransac: the run's, {config}"]
    n_fields = 11 if method == "ace" else 10
    localized = _read_pose_file((out / "poses.txt").read_text(), n_fields)
    evaluated = _read_pose_file(world.storage.read_bytes(f"eval/poses/{method}/{SCENE}.txt").decode(), n_fields)
    assert len(localized) == 6 and len(evaluated) == 2  # evaluate scores the leaderboard's subset
    for name, pose in evaluated.items():
        np.testing.assert_allclose(pose, localized[name], atol=1e-4)
    lines = (out / "submission.txt").read_text().splitlines()
    # Confidence: ACE's inliers, or the cells consistent with the regressed pose (an integer count).
    assert len(lines) == 6 and all(line.startswith("seq1/") and float(line.split()[-1]).is_integer() for line in lines)


def test_localize_flags_override_the_run_and_a_head_without_a_run_needs_them(world, tmp_path, capsys):
    scene_dir = world.root / "data" / SCENE
    run_dir = world.root / "runs" / "e"
    common = ["localize", "--images", str(scene_dir / "seq1"), "--method", "ace",
              "--intrinsics", str(scene_dir / "intrinsics.txt")]
    assert cli_main([*common, "--head", str(run_dir / "heads" / SCENE / "orig.pt"), "--out", str(tmp_path / "o"),
                     "--short-side", "40", "--orientation", "landscape_ccw"]) == 0
    printed = capsys.readouterr().out.splitlines()
    assert printed[:2] == ["short_side: 40 (--short-side)", "orientation: landscape_ccw (--orientation)"]
    assert printed[2] == f"precision: auto ({(run_dir / 'config.yaml').resolve()})"

    loose = tmp_path / "orig.pt"  # the same head, outside any run folder
    loose.write_bytes((run_dir / "heads" / SCENE / "orig.pt").read_bytes())
    out = tmp_path / "loose"
    assert cli_main([*common, "--head", str(loose), "--out", str(out), "--orientation", "native"]) == 2
    err = capsys.readouterr().err
    assert f"{loose}: not in a run folder" in err and "must be passed: --short-side, --precision, --encoder" in err
    assert not out.exists()
    explicit = ["--short-side", "48", "--orientation", "native", "--precision", "auto",
                "--encoder", str(run_dir / "encoder" / "encoder.pt")]
    assert cli_main([*common, "--head", str(loose), "--out", str(out), *explicit]) == 0
    evaluated = _read_pose_file(world.storage.read_bytes(f"eval/poses/ace/{SCENE}.txt").decode(), 11)
    localized = _read_pose_file((out / "poses.txt").read_text(), 11)
    for name, pose in evaluated.items():  # the leaderboard's subset of the frames localised
        np.testing.assert_allclose(pose, localized[name], atol=1e-4)


def test_localize_names_a_bad_intrinsics_line(world, tmp_path):
    bad = tmp_path / "intrinsics.txt"
    bad.write_text("seq1/frame_00000.jpg 100 100 24\n")
    rc = cli_main(["localize", "--images", str(world.root / "data" / SCENE / "seq1"),
                   "--head", str(world.root / "runs/e/heads" / SCENE / "orig.pt"),
                   "--regressor", str(world.root / "runs/e/train/regressor/regressor.pt"),
                   "--intrinsics", str(bad), "--out", str(tmp_path / "o")])
    assert rc == 2


def test_table_explains_each_row_and_names_the_doc_that_interprets_it():
    pct = {name: 50.0 for name, _, _ in THRESHOLDS}
    one = {"scene": "s00001", "median_t_m": 0.5, "median_r_deg": 3.0}
    average = {"median_t_m": 0.5, "median_r_deg": 3.0, "pct": pct, "fps": 2.0}
    mapfree = {"leaderboard": {name: 0.25 for name in METRIC_NAMES}}
    report = {"scenes": ["s00001"], "methods": {m: {"scenes": [one], "average": average, "mapfree": mapfree}
                                                for m in ("ace", "marepo")}}
    lines = evaluate.table_markdown(report).splitlines()
    assert f"| ACE + RANSAC | {' | '.join(['0.250'] * len(METRIC_NAMES))} |" in lines
    assert [l for l in lines if l.startswith("- ") and ":" in l][:2] == [
        f"- ACE + RANSAC: {evaluate.METHOD_MEANINGS['ace']}", f"- marepo: {evaluate.METHOD_MEANINGS['marepo']}"]
    assert not any(l.startswith("- marepo_S") for l in lines)  # only the rows the table has
    assert lines[-1].endswith(evaluate.INTERPRETING_DOC)
    assert (Path(__file__).resolve().parents[1] / evaluate.INTERPRETING_DOC).is_file()


def test_localize_ace_writes_ace_poses_and_a_mapfree_submission_zip(world, tmp_path):
    scene_dir = world.root / "data" / SCENE
    run_dir = world.root / "runs" / "e"
    out, archive = tmp_path / "out", tmp_path / "submission.zip"
    common = ["localize", "--images", str(scene_dir / "seq1"), "--head", str(run_dir / "heads" / SCENE / "orig.pt"),
              "--intrinsics", str(scene_dir / "intrinsics.txt"), "--out", str(out),
              "--mapfree-submission", str(archive)]
    assert cli_main(common + ["--method", "ace"]) == 0
    localized = _read_pose_file((out / "poses.txt").read_text(), 11)
    evaluated = _read_pose_file(world.storage.read_bytes(f"eval/poses/ace/{SCENE}.txt").decode(), 11)
    assert sorted(evaluated) == ["frame_00000.jpg", "frame_00005.jpg"] and set(evaluated) < set(localized)
    for name, pose in evaluated.items():  # the same RANSAC on the same coordinates
        np.testing.assert_allclose(pose, localized[name], atol=1e-4)
    inliers = {line.split()[0]: line.split()[-1] for line in (out / "poses.txt").read_text().splitlines()}
    with zipfile.ZipFile(archive) as z:
        assert z.namelist() == [f"pose_{SCENE}.txt"]
        lines = z.read(f"pose_{SCENE}.txt").decode().splitlines()
    assert len(lines) == sum(count != "0" for count in inliers.values())  # failures have no line
    for line in lines:  # frame path within the scene, w2c pose, confidence = ACE's inlier count
        fields = line.split()
        assert len(fields) == 9 and fields[0].startswith("seq1/")
        assert float(fields[-1]) == float(inliers[fields[0].split("/")[1]])
    assert cli_main(common + ["--regressor", str(run_dir / "heads" / SCENE / "orig.pt")]) == 2  # not a regressor
    with zipfile.ZipFile(archive) as z:  # a failed run leaves the archive as it was
        assert z.read(f"pose_{SCENE}.txt").decode().splitlines() == lines
    # The zip scores as the evaluate stage reported ACE on the same frames (one code path, same poses).
    scored = score_submission(archive, world.root / "data", "val")
    assert scored["scored_frames"] == 2 and scored["lines_not_scored"] == len(lines) - 2 + scored["failures"]
    reported = world.storage.read_json("eval/report.json")["methods"]["ace"]["mapfree"]["leaderboard"]
    assert scored["metrics"] == pytest.approx(reported, rel=1e-3, abs=1e-3, nan_ok=True)


def test_evaluate_reports_mapfree_metrics_and_per_dataset_means(world):
    report = world.storage.read_json("eval/report.json")
    assert report["datasets"] == {"data": [SCENE]}
    for method, result in report["methods"].items():
        mf = result["mapfree"]["scenes"][SCENE]
        assert mf == result["mapfree"]["leaderboard"]  # one scene: pooled = the scene's own
        assert 0.0 <= mf[VCRE_PRECISION] <= 1.0 and 0.0 <= mf[VCRE_AUC] <= 1.0
        if mf[ESTIMATES_PCT] == 100.0:  # every scored frame has an estimate: the same median
            assert mf[AVG_MEDIAN_T] == pytest.approx(result["scenes"][0]["median_t_m"])
        assert result["by_dataset"]["data"]["median_t_m"] == pytest.approx(result["average"]["median_t_m"])


def test_registered_regressor_has_a_signature_aliases_and_localizes_by_alias(world, tmp_path, monkeypatch):
    mlc = tracking.client(world.tracking_uri)
    data = world.storage.child(f"finetune/{SCENE}/data")
    batch = shards.decode_batch(data.read_parquet(data.read_parquet("manifest.parquet").column("key")[0].as_py()))
    example = registry.input_example(batch)
    checkpoint = world.root / "runs" / "e" / "train" / "regressor" / "regressor.pt"
    name = "reg-registry-test"
    train_run = tracking.start_stage_run(world.tracking_uri, "eval-tests", world.parent, "train", {})
    first = registry.register_regressor(world.tracking_uri, train_run, checkpoint, example, name, {"marepo.run": "e"})
    second = registry.register_regressor(world.tracking_uri, train_run, checkpoint, example, name, {"marepo.run": "e"})
    assert str(mlc.get_model_version_by_alias(name, registry.CANDIDATE).version) == second != first
    assert mlc.get_model_version(name, first).tags["marepo.run"] == "e"

    # Signature and input example in the registry; the model loads (no pickled objects) and agrees
    # with the checkpoint it wraps. The version's artifacts are at an ``mlflow-artifacts:`` location,
    # resolved against the tracking URI in effect, as MLflow resolves them.
    monkeypatch.setenv("MLFLOW_TRACKING_URI", world.tracking_uri)
    model = mlflow.pyfunc.load_model(mlc.get_model_version_download_uri(name, first))
    inputs = [spec.name for spec in model.metadata.get_input_schema().inputs]
    assert inputs == ["sc_b3hw", "K_b33", "mask_b1hw", "map_mean_b3"]
    assert [s.name for s in model.metadata.get_output_schema().inputs] == ["pose_c2w_b44"]
    assert model.metadata.saved_input_example_info is not None
    regressor = load_marepo_regressor(checkpoint).eval()
    with torch.no_grad():
        direct = regressor(*(torch.as_tensor(example[k]) for k in inputs)).numpy()
    np.testing.assert_allclose(model.predict(example), direct, atol=1e-6)

    # champion: the first evaluated version; a worse one or one evaluated elsewhere leaves it; a better
    # one on the same scenes takes it.
    assert "new champion" in registry.promote_if_better(world.tracking_uri, name, first, [SCENE], 0.5)
    assert "kept" in registry.promote_if_better(world.tracking_uri, name, second, [SCENE], 0.5)
    assert "other scenes" in registry.promote_if_better(world.tracking_uri, name, second, ["s9"], 0.1)
    assert str(mlc.get_model_version_by_alias(name, registry.CHAMPION).version) == first
    assert "new champion" in registry.promote_if_better(world.tracking_uri, name, second, [SCENE], 0.4)
    assert str(mlc.get_model_version_by_alias(name, registry.CHAMPION).version) == second

    scene_dir = world.root / "data" / SCENE
    head = str(world.root / "runs" / "e" / "heads" / SCENE / "orig.pt")
    common = ["--images", str(scene_dir / "seq1"), "--head", head, "--intrinsics", str(scene_dir / "intrinsics.txt")]
    assert cli_main(["localize", *common, "--regressor", str(checkpoint), "--out", str(tmp_path / "file")]) == 0
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    assert cli_main(["localize", *common, "--regressor", f"models:/{name}@{registry.CHAMPION}",
                     "--mlflow-uri", world.tracking_uri, "--out", str(tmp_path / "alias")]) == 0
    assert (tmp_path / "alias" / "poses.txt").read_text() == (tmp_path / "file" / "poses.txt").read_text()
    assert cli_main(["localize", *common, "--regressor", f"models:/{name}@nosuch",
                     "--mlflow-uri", world.tracking_uri, "--out", str(tmp_path / "x")]) == 2


def test_missing_or_damaged_finetune_and_evaluate_outputs_are_found_and_redone(world, tmp_path):
    # On a copy of the run: deleting or truncating what the stages' manifests list makes them pending
    # (verify, status), and the rerun's check reopens them so that they redo exactly that.
    shutil.copytree(world.root / "runs" / "e", tmp_path / "runs" / "e")
    cfg = dataclasses.replace(world.cfg, run=dataclasses.replace(world.cfg.run, storage=str(tmp_path / "runs")))
    storage = Storage.from_uri(cfg.run.storage).child("e")
    assert all(c.ok and c.claimed for c in verify.check_run(storage) if c.stage in ("finetune", "evaluate"))
    model, pose_file = finetune.model_key(SCENE), f"eval/poses/ace/{SCENE}.txt"
    original = {key: storage.read_bytes(key) for key in (model, pose_file, "eval/report.json")}
    storage.delete(model)
    storage.delete("eval/report.json")
    storage.write_bytes(pose_file, original[pose_file][:10])

    checks = {c.stage: c for c in verify.check_run(storage)}
    assert [str(d) for d in checks["finetune"].damage] == [f"{model}: missing (unit finetune/{SCENE})"]
    assert sorted(d.key for d in checks["evaluate"].damage) == [pose_file, "eval/report.json"]
    stages = {st["stage"]: st for st in pipeline_status(cfg, storage)["stages"]}
    for stage in ("finetune", "evaluate"):
        assert not stages[stage]["success"] and stages[stage]["counts"]["pending"] == 1 and stages[stage]["damaged"]

    assert not verify.stage_intact(storage, "finetune") and not storage.exists("finetune/_SUCCESS")
    assert not verify.stage_intact(storage, "evaluate") and not storage.exists("eval/_SUCCESS")
    assert not storage.exists(pose_file)  # the damaged object is withdrawn with the claim
    finetune.run(cfg, storage, evaluate.regressor_key(cfg.train.name))
    evaluate.run(cfg, storage)
    assert {key: storage.read_bytes(key) for key in original if key != "eval/report.json"} == \
        {key: value for key, value in original.items() if key != "eval/report.json"}
    assert storage.read_json("eval/report.json")["methods"].keys() == json.loads(original["eval/report.json"])["methods"].keys()
    assert all(c.ok for c in verify.check_run(storage) if c.stage in ("finetune", "evaluate"))
