"""Scene discovery from listings, datasets on the real S3 server (SeaweedFS): the node cache, upload,
validation as Ray tasks, and map + generate with the dataset on S3 row-identical to the local run."""

from __future__ import annotations

import multiprocessing
import os
import shutil
from pathlib import Path

import pytest
import torch

from marepo.ace.encoder import Encoder
from marepo.checkpoints import save_ace_encoder
from marepo.datasets import DatasetError, detect_layout, list_scenes, read_scene
from marepo.datasets.discovery import DiscoveryError, discover, is_ignored, scan_names
from marepo.datasets.synth import SynthConfig, generate_dataset
from marepo.datasets.validate import validate_dataset
from orchestration import executor
from orchestration.cli import main
from pipelines.config import PipelineConfig, config_from_dict
from pipelines.stages import map_stage
from pipelines.store import dataset_source
from pipelines.store.dataset_source import RunDatasets, open_scene
from pipelines.store.listing import Listing, ObjectInfo
from pipelines.stages.dataset_upload import upload_dataset
from pipelines.store.storage import Storage
from pipelines.store.units import resolve_scenes
import pipeline_helpers
from spawn_workers import fetch_scene
from test_generate_pipeline import assert_same_rows, config_dict, dataset_rows

TINY = SynthConfig(scenes=2, frames_per_scan=4, width=48, height=64, objects=4)


def mapfree_names(scene: str, frames: int = 2, depth: bool = False) -> list[str]:
    names = [f"{scene}/poses.txt", f"{scene}/intrinsics.txt"]
    for seq in ("seq0", "seq1"):
        for i in range(frames):
            names.append(f"{scene}/{seq}/frame_{i:05d}.jpg")
            if depth:
                names.append(f"{scene}/{seq}/frame_{i:05d}.dptpro.png")
    return names


# --- discovery: one pure function over a listing -------------------------------------------------------

def test_scene_folders_split_folders_and_dsac_roots_are_found():
    names = mapfree_names("s00000") + mapfree_names("s00001") + ["README.txt", "_markers/x.json"]
    found = discover(names)
    assert (found.layout, found.scenes, found.split) == ("mapfree", {"s00000": "s00000", "s00001": "s00001"}, "")
    dsac = discover(["chess/train/rgb/a.png", "chess/train/poses/a.txt", "chess/test/rgb/b.png", "notes/x.txt"])
    assert (dsac.layout, dsac.scenes, dsac.other_folders) == ("dsac", {"chess": "chess"}, ("notes",))


def test_the_official_extraction_root_is_mapfree_and_its_split_is_chosen_by_name():
    names = [f"{split}/{n}" for split in ("train", "val", "test")
             for n in mapfree_names("s00000" if split == "train" else "s00460")]
    found = discover(names, split="train")
    assert (found.layout, found.scenes, found.split) == ("mapfree", {"s00000": "train/s00000"}, "train")
    assert found.splits == ("train", "val", "test") and found.other_folders == ()
    assert discover(names, split="val").scenes == {"s00460": "val/s00460"}
    with pytest.raises(DiscoveryError, match=r"/data/mapfree: a Map-free extraction root with the splits "
                                             r"train, val, test: name one with run\.split"):
        discover(names, where="/data/mapfree")
    # Never mistaken for a DSAC* scene because it has a train/ folder (the bug of the folder test).
    assert discover(names, layout="mapfree", split="test").layout == "mapfree"
    only_train = [n for n in names if n.startswith("train/")]
    assert discover(only_train).split == "train"  # one split: no need to name it
    with pytest.raises(DiscoveryError, match=r"run\.split='train' names a split"):
        discover(mapfree_names("s00000"), split="train")


def test_nothing_found_says_what_was_expected_and_what_is_there():
    with pytest.raises(DiscoveryError) as exc:
        discover(["images/a.jpg", "notes.txt"], where="s3://b/ds")
    message = str(exc.value)
    assert message.startswith("s3://b/ds: no scenes found. Expected Map-free scene folders")
    assert "{train,val,test}/<scene>" in message and "DSAC*" in message and "found top-level entries images" in message
    with pytest.raises(DiscoveryError, match=r"no dsac scenes found; it holds mapfree scenes \(s00000"):
        discover(mapfree_names("s00000"), layout="dsac")
    with pytest.raises(DiscoveryError, match=r"nothing \(empty or missing\)"):
        discover([])


def test_official_depth_files_are_ignored_and_scans_take_their_own_files():
    names = [n.removeprefix("s00000/") for n in mapfree_names("s00000", depth=True)]
    assert is_ignored("seq0/frame_00000.dptpro.png") and is_ignored(".synth.json")
    assert not is_ignored("seq0/frame_00000.depth.png") and not is_ignored("seq0/frame_00000.jpg")
    assert is_ignored("seq0/_tmp/frame_00000.jpg") and is_ignored("seq0/.DS_Store") and is_ignored("_x")
    assert not is_ignored("seq_0/frame_00000.jpg") and not is_ignored("seq0/a.b/frame.png")
    kept = [n for n in names if not is_ignored(n)]
    assert scan_names("mapfree", kept, 0) == ["intrinsics.txt", "poses.txt", "seq0/frame_00000.jpg",
                                              "seq0/frame_00001.jpg"]
    assert scan_names("dsac", ["train/rgb/a.png", "test/rgb/b.png"], 1) == ["test/rgb/b.png"]


def test_local_extraction_root_lists_detects_and_validates(tmp_path):
    root = tmp_path / "mapfree"
    generate_dataset(TINY, "mapfree", root / "train")
    generate_dataset(SynthConfig(scenes=1, frames_per_scan=4, width=48, height=64, objects=4), "mapfree", root / "val")
    assert detect_layout(root) == "mapfree"
    assert list_scenes(root, "mapfree", split="train") == ["s00000", "s00001"]
    assert list_scenes(root / "train", "mapfree") == ["s00000", "s00001"]
    with pytest.raises(DatasetError, match="name one with run.split"):
        list_scenes(root, "mapfree")
    assert validate_dataset(root) == []  # every split, scene by scene
    (root / "val" / "s00000" / "poses.txt").write_text("garbage\n")
    assert any(p.file.endswith("val/s00000/poses.txt") for p in validate_dataset(root))
    assert validate_dataset(root, split="train") == []


def test_the_planner_works_from_a_listing_alone(tmp_path):
    """No scene file is opened: a source whose listing is given plans a dataset that does not exist."""
    cfg = PipelineConfig()
    cfg.run.dataset, cfg.run.split = str(tmp_path / "nowhere"), "train"
    source = RunDatasets(cfg.run)
    listing = {f"train/{n}": ObjectInfo(100, "v1") for s in ("s00000", "s00001") for n in mapfree_names(s)}
    source.main.__dict__["listing"] = Listing.of(listing)
    train, evals = resolve_scenes(cfg.run, source)
    units = map_stage.plan(cfg, train, evals, "encoder-sha", source)
    assert [u.key for u in units] == ["map/s00000.orig", "map/s00000.flip", "map/s00001.orig", "map/s00001.flip"]
    assert units[0].payload["scene_prefix"] == "train/s00000"
    # A changed query-scan image changes the flip head's inputs only; poses.txt changes both.
    changed = RunDatasets(cfg.run)
    changed.main.__dict__["listing"] = Listing.of({**listing, "train/s00000/seq1/frame_00000.jpg": ObjectInfo(101, "v2")})
    again = {u.key: u.fingerprint.parts["inputs"] for u in map_stage.plan(cfg, train, evals, "encoder-sha", changed)}
    before = {u.key: u.fingerprint.parts["inputs"] for u in units}
    assert [k for k in before if before[k] != again[k]] == ["map/s00000.flip"]


def test_a_run_saves_its_listing_and_the_next_names_the_scenes_that_changed(tmp_path):
    """The listing is saved with the run with its fingerprint and read back without listing the
    dataset; a later listing of a changed dataset names the changed, added and removed scenes."""
    cfg = PipelineConfig()
    cfg.run.dataset, cfg.run.split = str(tmp_path / "nowhere"), "train"
    run = Storage.from_uri(tmp_path / "run")
    listing = Listing.of({f"train/{n}": ObjectInfo(100, "v1")
                          for s in ("s00000", "s00001", "s00002") for n in mapfree_names(s)})
    first = RunDatasets(cfg.run)
    first.main.__dict__["listing"] = listing
    assert first.save(run) == []  # nothing saved before: nothing to compare
    saved = RunDatasets.saved(cfg.run, run)
    assert saved.main.listing == listing and saved.main.fingerprint == dataset_source.listing_fingerprint(listing)
    assert run.list("") == [dataset_source.LISTING_KEY, dataset_source.SCENES_KEY]
    assert RunDatasets(cfg.run).main.__dict__.get("listing") is None  # a new one lists again, lazily

    same = RunDatasets(cfg.run)
    same.main.__dict__["listing"] = Listing.of(dict(reversed(list(listing.items()))))  # order does not matter
    assert same.save(run) == []
    changed = {k: v for k, v in listing.items() if not k.startswith("train/s00002/")}
    changed["train/s00000/seq0/frame_00001.jpg"] = ObjectInfo(100, "v2")  # rewritten
    changed.update({f"train/{n}": ObjectInfo(1, "v1") for n in mapfree_names("s00003")})
    later = RunDatasets(cfg.run)
    later.main.__dict__["listing"] = Listing.of(changed)
    [line] = later.save(run)
    assert line.startswith(f"run.dataset: changed since the last run's listing (fingerprint "
                           f"{dataset_source.listing_fingerprint(listing)[:12]} -> ")
    assert "1 scene(s) changed (s00000), 1 added (s00003), 1 removed (s00002)" in line
    assert RunDatasets.saved(cfg.run, run).main.listing == changed
    cfg.run.dataset = str(tmp_path / "elsewhere")  # another dataset location: the saved listing is not its
    assert RunDatasets.saved(cfg.run, run) is None
    run.write_bytes(dataset_source.LISTING_KEY, b"not gzip")
    with pytest.raises(ValueError, match=r"_dataset/listing.json.gz: unreadable saved dataset listing"):
        dataset_source.read_saved_listing(run)


def test_synth_refuses_an_s3_dataset_and_names_the_upload_command(capsys):
    assert main(["synth", "demo", "--set", "run.dataset=s3://bucket/tiny"]) == 2
    assert "marepo datasets upload DIR s3://" in capsys.readouterr().err


# --- S3: cache, upload, missing objects ------------------------------------------------------------------

@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("dsworld")
    generate_dataset(TINY, "mapfree", root / "data")
    return root


@pytest.fixture
def s3_dataset(world, s3_uri):
    report = upload_dataset(world / "data", s3_uri, workers=4)
    assert report.sent and not report.skipped
    return s3_uri


def payload_of(uri: str, cache: Path, scene: str = "s00000") -> dict:
    return {"dataset": uri, "scene_prefix": scene, "layout": "mapfree", "dataset_cache": str(cache),
            "dataset_cache_gb": 1.0}


def test_two_workers_asking_for_one_scene_download_it_once(world, s3_dataset, tmp_path):
    ctx = multiprocessing.get_context("spawn")
    barrier, results = ctx.Barrier(2), ctx.Queue()
    payload = payload_of(s3_dataset, tmp_path / "cache")
    workers = [ctx.Process(target=fetch_scene, args=(payload, barrier, results)) for _ in range(2)]
    for w in workers:
        w.start()
    records = [results.get(timeout=120) for _ in workers]
    for w in workers:
        w.join(timeout=60)
        assert w.exitcode == 0
    n_objects = records[0]["objects"]
    assert sorted(r["fetched_objects"] for r in records) == [0, n_objects]
    assert all(r["frames"] == TINY.frames_per_scan for r in records)
    cached = tmp_path / "cache"
    local = world / "data" / "s00000"
    for record in records:
        folder = Path(record["cache"])
        assert folder.is_relative_to(cached)
        for path in local.rglob("*"):
            if path.is_file() and not path.name.startswith("."):
                assert (folder / path.relative_to(local)).read_bytes() == path.read_bytes()


def test_truncated_or_changed_cached_files_are_fetched_again(world, s3_dataset, tmp_path):
    payload = payload_of(s3_dataset, tmp_path / "cache")
    Storage.from_uri(s3_dataset).write_bytes("s00000/seq0/frame_00000.dptpro.png", b"official depth map")
    with open_scene(payload) as (folder, first):
        assert first["fetched_objects"] == first["objects"] > 0 and first["fetch_s"] >= 0
        assert not (folder / "seq0" / "frame_00000.dptpro.png").exists()  # the readers never use it
    image = folder / "seq0" / "frame_00001.jpg"
    original = image.read_bytes()
    image.write_bytes(original[: len(original) // 2])  # a crash mid-copy, a full disk
    with open_scene(payload) as (folder, second):
        assert (second["fetched_objects"], second["fetched_bytes"]) == (1, len(original))
        assert image.read_bytes() == original
    with open_scene(payload) as (_, third):
        assert third["fetched_objects"] == 0
    # A changed object on storage (new ETag, same size) is fetched again.
    poses = (world / "data" / "s00000" / "poses.txt").read_bytes()
    changed = poses.replace(b"seq0/frame_00000.jpg", b"seq0/frame_00000.JPG", 1)
    assert len(changed) == len(poses) and changed != poses
    Storage.from_uri(s3_dataset).write_bytes("s00000/poses.txt", changed)
    with open_scene(payload) as (folder, fourth):
        assert fourth["fetched_objects"] == 1 and (folder / "poses.txt").read_bytes() == changed


def test_a_missing_object_names_the_scene_and_the_key(world, s3_dataset, tmp_path, monkeypatch):
    storage = Storage.from_uri(s3_dataset)
    storage.delete("s00000/seq1/frame_00002.jpg")
    payload = payload_of(s3_dataset, tmp_path / "cache")
    with pytest.raises(DatasetError) as exc:  # listed in poses.txt, not on storage: the reader's problem
        with open_scene(payload) as (folder, _):
            read_scene(folder, "mapfree")
    assert f"{s3_dataset}/s00000/seq1/frame_00002.jpg: missing image" in str(exc.value)
    assert str(tmp_path) not in str(exc.value)  # the object on storage, not its cached copy
    # Listed, then gone before the download (deleted meanwhile): the scene and the key are named.
    real = dataset_source.list_objects
    monkeypatch.setattr(dataset_source, "list_objects", lambda st, prefix="": Listing.of({
        **real(st, prefix), "s00000/seq0/frame_00099.jpg": ObjectInfo(10, "gone")}))
    with pytest.raises(DatasetError, match=rf"{s3_dataset}/s00000/seq0/frame_00099\.jpg: scene s00000: "
                                           r"object s00000/seq0/frame_00099\.jpg was listed but is missing"):
        with open_scene(payload_of(s3_dataset, tmp_path / "cache2")):
            pass


def test_least_recently_used_scenes_are_evicted_but_not_while_in_use(s3_dataset, tmp_path):
    cache = tmp_path / "cache"
    small = {**payload_of(s3_dataset, cache), "dataset_cache_gb": 1e-9}  # below one scene
    with open_scene(small) as (folder_0, _):
        with open_scene({**small, "scene_prefix": "s00001"}) as (folder_1, _):
            assert folder_0.is_dir() and folder_1.is_dir()  # both in use: neither evicted
        assert folder_1.is_dir()
    with open_scene({**small, "scene_prefix": "s00001"}) as (_, again):
        assert not folder_0.exists()  # no longer in use: evicted to make room
        assert again["fetched_objects"] == 0


def test_upload_is_resumable_and_says_what_it_skipped_and_sent(world, s3_uri, tmp_path, capsys, monkeypatch):
    data = tmp_path / "data"
    shutil.copytree(world / "data", data)
    assert main(["datasets", "upload", str(data), s3_uri, "--workers", "4"]) == 0
    out = capsys.readouterr().out
    assert "sent     s00000/poses.txt" in out and not any(line.startswith("skipped") for line in out.splitlines())
    (data / "s00001" / "poses.txt").write_text((data / "s00001" / "poses.txt").read_text() + "# edited\n")
    # A multipart object (no MD5 ETag) is compared by the sha256 stored in its metadata.
    (data / "big.bin").write_bytes(os.urandom(6 * 2**20))
    monkeypatch.setattr("pipelines.stages.dataset_upload.MULTIPART_BYTES", 5 * 2**20)
    report = upload_dataset(data, s3_uri, workers=4)
    assert sorted(report.sent) == ["big.bin", "s00001/poses.txt"] and len(report.skipped) > 10
    assert "-" in dataset_source.list_objects(Storage.from_uri(s3_uri))["big.bin"].version
    again = upload_dataset(data, s3_uri, workers=4)
    assert again.sent == [] and "big.bin" in again.skipped
    assert Storage.from_uri(s3_uri).read_bytes("s00001/poses.txt").endswith(b"# edited\n")


# --- Ray: validation tasks, and the pipeline with its dataset on S3 --------------------------------------

@pytest.mark.slow
def test_validation_of_an_s3_dataset_runs_as_ray_tasks(s3_dataset, ray_cluster, capsys):
    storage = Storage.from_uri(s3_dataset)
    storage.write_bytes("s00001/seq0/frame_00001.jpg", b"\xff\xd8 not a jpeg")
    storage.write_bytes("notes/readme.txt", b"not a scene")
    assert main(["datasets", "validate", s3_dataset]) == 1
    out = capsys.readouterr().out.splitlines()
    assert out[0] == f"{s3_dataset}/notes: folder is not a mapfree scene (skipped by the readers)"
    assert any(line.startswith(f"{s3_dataset}/s00001/seq0/frame_00001.jpg: unreadable image") for line in out)
    assert not any("s00000" in line for line in out)


@pytest.mark.slow
def test_map_and_generate_with_the_dataset_on_s3_equal_the_local_run(world, s3_dataset, ray_cluster, tmp_path):
    torch.manual_seed(0)
    with open(world / "encoder.pt", "wb") as f:
        save_ace_encoder(Encoder(), f)
    rows, fetches = {}, {}
    for name, dataset in (("local", str(world / "data")), ("s3", s3_dataset)):
        data = config_dict(world, str(tmp_path / "runs"), name)
        data["run"].update(dataset=dataset, dataset_cache=str(tmp_path / "cache"))
        cfg = config_from_dict(data)
        executor.run_map(cfg)
        executor.run_generate(cfg)
        storage = Storage.from_uri(tmp_path / "runs").child(name)
        rows[name] = dataset_rows(storage)
        fetches[name] = {key: storage.read_json(key)["info"]["dataset_fetch"]
                         for key in storage.list("_markers/") if "/s00000." in key}
    assert_same_rows(rows["local"], rows["s3"])
    assert all(f["in_place"] and f["fetched_objects"] == 0 for f in fetches["local"].values())
    # Each unit says what it fetched and how long it took; the scene crossed the network once per node.
    s3_map = [f for key, f in fetches["s3"].items() if key.startswith("_markers/map/")]
    assert len(s3_map) == 2 and sum(f["fetched_objects"] for f in s3_map) == s3_map[0]["objects"]
    assert all(f["dataset"] == s3_dataset and f["fetch_s"] >= 0 for f in fetches["s3"].values())


@pytest.mark.slow
def test_marepo_run_lists_the_dataset_once_and_a_changed_scene_has_its_units_redone(tmp_path, ray_cluster,
                                                                                   monkeypatch, capsys):
    """Preflight, map and generate of one ``marepo run`` share one listing of the dataset. After one query
    image of s00000 changes, the next run names that scene as changed and refuses its stale head; with
    --force it redoes that head alone (the scan's own fingerprint), keeping the other units."""
    world = tmp_path / "world"
    shutil.copytree(pipeline_helpers.tiny_world(), world)
    listed = []
    real = dataset_source.list_objects

    def counted(storage, prefix=""):
        if storage.uri == Storage.from_uri(world).uri:  # not the run folder's listings (of its markers)
            listed.append(prefix)
        return real(storage, prefix)

    monkeypatch.setattr(dataset_source, "list_objects", counted)
    argv = ["run", "demo", *pipeline_helpers.set_args([*pipeline_helpers.TINY, f"run.dataset={world}",
                                                        f"run.storage={tmp_path / 'runs'}"])]
    assert main([*argv, "--stages", "map,generate"]) == 0, capsys.readouterr().err[-3000:]
    assert listed == [""]  # one listing of the whole dataset for preflight and both stages
    run = Storage.from_uri(tmp_path / "runs" / "demo")
    assert run.exists(dataset_source.LISTING_KEY)
    kept = {key: run.read_bytes(key) for key in run.list("_markers/map/")}
    assert sorted(kept) == [f"_markers/map/{u}.json" for u in ("s00000.flip", "s00000.orig", "s00001.orig")]

    query = sorted((world / "s00000" / "seq1").iterdir())[0]
    os.utime(query, ns=(query.stat().st_atime_ns, query.stat().st_mtime_ns + 10**9))
    capsys.readouterr()
    assert main([*argv, "--stages", "map"]) == 1
    out = capsys.readouterr().out
    assert "dataset run.dataset: changed since the last run's listing" in out
    assert "1 scene(s) changed (s00000), 0 added, 0 removed" in out
    assert "map/s00000.flip: changed inputs" in out and "s00000.orig" not in out.split("FingerprintMismatch")[1]
    assert main([*argv, "--stages", "map", "--force"]) == 0
    after = {key: run.read_bytes(key) for key in run.list("_markers/map/")}
    assert [k for k in kept if after[k] != kept[k]] == ["_markers/map/s00000.flip.json"]
