"""`marepo preflight` and the checks `marepo run`/`submit` do first: inputs (also on S3), storage, MLflow and
whether the node types can place every stage's request; bad input fails in seconds with nothing written."""

from __future__ import annotations

import io
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from marepo.ace.encoder import EncoderConfig
from marepo.regressor import MarepoRegressor
from marepo.regressor.checkpoint import save_marepo_regressor
from orchestration.cli import main
from orchestration.preflight import NodeType, check_mlflow, cluster_node_types, placement_problems, stage_requests
from pipelines.config import load_config
from pipelines.stages.dataset_upload import upload_dataset
from pipelines.stages.map_stage import ensure_run_encoder
from pipelines.store.input_checks import check_inputs
from pipelines.store.input_files import InputFileError, open_input_file
from pipelines.store.run_config import RunConfigMismatch, check_and_write_config
from pipelines.store.storage import Storage
from pipeline_helpers import TINY, set_args, tiny_world

REPO_ROOT = Path(__file__).resolve().parents[1]
SYNTH_ENCODER = EncoderConfig().resolved_path()


def _tiny(tmp_path, *more: str) -> list[str]:
    return [*TINY, f"run.dataset={tiny_world()}", f"run.storage={tmp_path / 'runs'}",
            f"run.dataset_cache={tmp_path / 'cache'}", *more]


def test_paper_preset_names_the_missing_encoder(capsys):
    assert not (REPO_ROOT / "weights" / "ace_encoder_pretrained.pt").exists(), "this test needs it absent"
    assert main(["preflight", "mapfree-paper", "--set", "ray.address=''"]) == 1
    out = capsys.readouterr().out
    assert "encoder.path: " in out and "ace_encoder_pretrained.pt: no such file" in out
    assert "run.dataset: s3://marepo/datasets/mapfree/train" in out  # the preset reads the bucket
    assert "run.eval_datasets 7scenes: s3://marepo/datasets/ace" in out  # so do the evaluation datasets


def test_each_bad_input_is_named_and_nothing_is_written(tmp_path):
    (tmp_path / "empty").mkdir()
    (tmp_path / "garbage.pt").write_bytes(b"not a torch file")
    cfg = load_config("demo", _tiny(tmp_path, f"encoder.path={tmp_path / 'garbage.pt'}",
                                    "run.eval_datasets=[{name: extra, path: " + str(tmp_path / "empty") +
                                    ", scenes: [x1]}]"))
    report = check_inputs(cfg)
    text = "\n".join(report.problems)
    assert "encoder.path: " in text and "garbage.pt: cannot read as a ACE encoder file" in text
    assert f"run.eval_datasets extra: {tmp_path / 'empty'}: no " in text
    assert len(report.problems) == 2, report.problems
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty", "garbage.pt"]  # no runs/, no cache/
    cfg.run.storage = "gs://bucket/runs"
    assert any("unsupported scheme" in p for p in check_inputs(cfg).problems)


def test_good_inputs_list_scene_counts(tmp_path):
    cfg = load_config("demo", _tiny(tmp_path))
    report = check_inputs(cfg)
    assert report.problems == []
    assert any(line.startswith("run.dataset: ") and line.endswith(": 2 scenes") for line in report.lines)
    assert report.train_scenes == ["s00000"] and report.eval_scenes == ["s00001"]
    assert any(line.startswith("encoder.path: ") and "ACE encoder" in line for line in report.lines)
    cfg.train.val_scenes = ["s00005"]  # the demo's validation room, not rendered in the tiny world
    assert check_inputs(cfg).problems == [f"train.val_scenes: ['s00005'] are not training scenes of "
                                          f"{cfg.run.dataset} (its training scenes: s00000); render them "
                                          "(marepo synth) or name others"]
    cfg.run.train_scenes = ["s00099"]
    assert any("['s00099'] not found" in p for p in check_inputs(cfg).problems)


def _broken_world(tmp_path) -> Path:
    """The tiny world with what `marepo datasets validate` rejects: a truncated JPEG (the last query frame
    of s00000: sampled) and a 7-field poses.txt line (s00001, of a frame whose image is not sampled)."""
    world = tmp_path / "world"
    shutil.copytree(tiny_world(), world)
    image = world / "s00000" / "seq1" / "frame_00007.jpg"
    image.write_bytes(image.read_bytes()[:-200])  # the header still parses: only a decode finds it
    poses = world / "s00001" / "poses.txt"
    lines = poses.read_text().splitlines()
    row = next(i for i, line in enumerate(lines) if line.startswith("seq0/frame_00005.jpg"))
    lines[row] = " ".join(lines[row].split()[:-1])
    poses.write_text("\n".join(lines) + "\n")
    return world


@pytest.mark.parametrize("where", ["local", "s3"])
def test_preflight_parses_what_the_stages_parse(tmp_path, request, where):
    """Preflight rejects what `marepo datasets validate` rejects, naming the file (the object on S3) and
    line: each scene's text files are parsed in full and a sample of its images is decoded."""
    world = _broken_world(tmp_path)
    dataset = str(world)
    if where == "s3":
        dataset = f"{request.getfixturevalue('s3_uri')}/world"
        upload_dataset(world, dataset)
    cfg = load_config("demo", _tiny(tmp_path, f"run.dataset={dataset}"))
    report = check_inputs(cfg)
    assert report.problems == [
        f"scene s00000: {dataset}/s00000/seq1/frame_00007.jpg: corrupt JPEG: truncated (no end-of-image marker)",
        f"scene s00001: {dataset}/s00001/poses.txt:{row_of(world, 's00001', 'seq0/frame_00005.jpg')}: "
        "expected 'frame_path qw qx qy qz tx ty tz' (8 fields), got 7 fields"], report.problems
    assert "scenes: 2 parsed (text files in full, 3 images per scan decoded), 2 with problems" in report.lines
    if where == "s3":
        assert not list((tmp_path / "cache").glob("**/*.jpg"))  # the sample is not kept in the scene cache


def row_of(world: Path, scene: str, frame: str) -> int:
    lines = (world / scene / "poses.txt").read_text().splitlines()
    return next(i for i, line in enumerate(lines, start=1) if line.startswith(frame))


def test_regressor_init_must_exist_and_fit_the_configured_architecture(tmp_path):
    cfg = load_config("demo", _tiny(tmp_path, f"regressor.init={tmp_path / 'missing.pt'}"))
    assert check_inputs(cfg).problems == [f"regressor.init: {tmp_path / 'missing.pt'}: no such file"]
    for d_model, problems in ((cfg.regressor.d_model, 0), (2 * cfg.regressor.d_model, 1)):
        buf = io.BytesIO()
        save_marepo_regressor(MarepoRegressor(load_config("demo", [f"regressor.d_model={d_model}"]).regressor), buf)
        (tmp_path / "init.pt").write_bytes(buf.getvalue())
        cfg.regressor.init = str(tmp_path / "init.pt")
        report = check_inputs(cfg)
        assert len(report.problems) == problems, report.problems
    assert "init.pt: regressor.init was trained with d_model=" in report.problems[0]
    cfg.regressor.init = "models:/marepo-regressor@candidate"  # the train stage's to fetch, with MLflow
    assert check_inputs(cfg).problems == []


def test_placement_by_node_type():
    cfg = load_config("mapfree-paper")
    requests = stage_requests(cfg, train_scenes=460, eval_scenes=17, stages=("map", "generate", "train"))
    assert [(r.stage, r.units) for r in requests] == [("map", 937), ("generate", 920), ("train", 1)]
    map_group = NodeType("map", {"CPU": 7, "GPU": 1, "marepo_map": 1000}, count=16)
    train_group = NodeType("train", {"CPU": 90, "GPU": 8, "marepo_train": 1000}, count=1)
    assert placement_problems(requests, [map_group, train_group]) == []
    # Without the map group nothing may run map or generate: the train node lacks their resource.
    problems = placement_problems(requests, [train_group])
    assert [p.split(":")[0] for p in problems] == ["map", "generate"]
    # Two 4-GPU nodes hold 8 workers, but not on one node (STRICT_PACK).
    halves = NodeType("train-half", {"CPU": 48, "GPU": 4, "marepo_train": 1000}, count=2)
    problems = placement_problems(requests, [map_group, halves])
    assert len(problems) == 1 and problems[0].startswith("train: no node type can hold 8 workers x")
    cfg.train.placement_strategy = "PACK"
    spread = stage_requests(cfg, 460, 17, ("train",))
    assert placement_problems(spread, [halves]) == []


def test_placement_on_a_live_cluster(ray_cluster):
    """The session's local Ray (2 CPUs, no GPU): a request of 3 CPUs per map unit cannot be placed."""
    nodes, _ = cluster_node_types()
    assert nodes and all(n.resources.get("CPU") == 2 for n in nodes)
    cfg = load_config("demo", ["map.num_cpus=3"])
    problems = placement_problems(stage_requests(cfg, 1, 1, ("map", "generate")), nodes)
    assert len(problems) == 1 and problems[0].startswith("map: no node type can hold 3 CPU")


def test_mlflow_must_answer(mlflow_server):
    cfg = load_config("demo", [f"mlflow.tracking_uri={mlflow_server.tracking_uri}"])
    assert check_mlflow(cfg)[0] == []
    cfg.mlflow.tracking_uri, cfg.mlflow.wait_s = "http://127.0.0.1:9", 0  # no waiting: tests/test_mlflow_check.py
    problems, _ = check_mlflow(cfg)
    assert problems and "http://127.0.0.1:9 does not answer" in problems[0]


def test_encoder_and_eval_dataset_on_s3(tmp_path, s3_uri):
    """Uploaded with `marepo datasets upload`, the encoder is fetched once into the node's cache
    (checksum checked) and copied into the run; an S3 evaluation dataset is listed like a local one."""
    weights = tmp_path / "weights"
    weights.mkdir()
    (weights / "enc.pt").write_bytes(SYNTH_ENCODER.read_bytes())
    upload_dataset(weights, f"{s3_uri}/weights")
    upload_dataset(tiny_world(), f"{s3_uri}/extra")
    cfg = load_config("demo", _tiny(tmp_path, f"encoder.path={s3_uri}/weights/enc.pt",
                                    "run.eval_scenes=[]",
                                    "run.eval_datasets=[{name: extra, path: " + f"{s3_uri}/extra" +
                                    ", layout: mapfree, scenes: [s00001]}]"))
    report = check_inputs(cfg)
    assert report.problems == [], report.problems
    assert any(line.startswith(f"run.eval_datasets extra: {s3_uri}/extra") and line.endswith("2 scenes")
               for line in report.lines)
    cached = list((tmp_path / "cache").rglob("enc.pt"))
    assert len(cached) == 1 and cached[0].read_bytes() == SYNTH_ENCODER.read_bytes()
    stamp = cached[0].stat().st_mtime_ns
    run = Storage.from_uri(str(tmp_path / "run"))
    ensure_run_encoder(cfg, run, force=False)
    assert run.read_bytes("encoder/encoder.pt") == SYNTH_ENCODER.read_bytes()
    assert cached[0].stat().st_mtime_ns == stamp  # fetched once, then used from the cache


def test_s3_input_with_a_wrong_checksum_is_never_cached(tmp_path, s3_uri, s3_server):
    storage = Storage.from_uri(s3_uri)
    key = storage._key("enc.pt")
    storage.client.put_object(Bucket=storage.bucket, Key=key, Body=b"tampered", Metadata={"sha256": "0" * 64})
    with pytest.raises(InputFileError, match=r"enc\.pt: downloaded copy has sha256 .* metadata says 0000"):
        with open_input_file(f"{s3_uri}/enc.pt", str(tmp_path / "cache")):
            pass
    assert not list((tmp_path / "cache").rglob("enc.pt"))
    with pytest.raises(InputFileError, match=r"absent\.pt: no such object"):
        with open_input_file(f"{s3_uri}/absent.pt", str(tmp_path / "cache")):
            pass


def test_a_run_that_produced_nothing_takes_a_corrected_config(tmp_path):
    run = Storage.from_uri(str(tmp_path / "run"))
    check_and_write_config(run, load_config("demo", ["run.dataset=/does/not/exist"]), force=False)
    run.write_json("_pipeline/mlflow_run.json", {"run_id": "x"})
    corrected = load_config("demo", ["run.dataset=/data/demo2"])
    assert check_and_write_config(run, corrected, force=False) == ["run.dataset: '/does/not/exist' -> '/data/demo2'"]
    run.write_bytes("_markers/map/s00000_orig.json", b"{}")  # now the run has output: refused
    with pytest.raises(RunConfigMismatch, match="pass --force"):
        check_and_write_config(run, load_config("demo", ["run.dataset=/data/demo3"]), force=False)


@pytest.mark.slow
def test_run_with_a_missing_dataset_fails_fast_then_the_fix_runs_without_force(tmp_path, ray_cluster):
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT)}
    argv = [sys.executable, "-m", "orchestration.cli", "run", "demo", *set_args([*TINY, "run.storage=runs"])]
    bad = subprocess.run([*argv, "--set", "run.dataset=/does/not/exist", "--stages", "map"], cwd=tmp_path,
                         env=env, capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2, bad.stderr[-2000:]
    assert "run.dataset: /does/not/exist: no such folder" in bad.stderr
    assert "Traceback" not in bad.stderr + bad.stdout
    assert list(tmp_path.iterdir()) == []  # no run folder, no config.yaml, no MLflow store
    # The fix joins the session's Ray (the bad run fails before any Ray is used): no second local Ray to start.
    joined = ["--ray-address", ray_cluster.get_runtime_context().gcs_address]
    good = subprocess.run([*argv, "--set", f"run.dataset={tiny_world()}", "--stages", "map", *joined], cwd=tmp_path,
                          env=env, capture_output=True, text=True, timeout=300)
    assert good.returncode == 0, good.stderr[-3000:]
    assert Storage.from_uri(str(tmp_path / "runs" / "demo")).exists("map/_SUCCESS")
