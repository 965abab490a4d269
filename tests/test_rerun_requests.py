"""What a rerun costs on S3: the checks before and between the stages read O(1) objects, not one or more
per unit, and still find what changed. On the real S3 server (SeaweedFS), every request of this process
counted by a hook on its boto3 client."""

from __future__ import annotations

import re
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager

from benchmarks.scale_probe import RequestCounter
from orchestration import executor, pipeline
from orchestration.preflight import NodeType, StageRequest, plan_lines
from pipelines.config import load_config
from pipelines.stages import map_stage
from pipelines.stages.dataset_upload import upload_dataset
from pipelines.store import markers
from pipelines.store.dataset_source import RunDatasets
from pipelines.store.input_checks import check_inputs
from pipelines.store.manifest import write_manifest
from pipelines.store.storage import Storage
from pipelines.store.units import resolve_scenes
from pipeline_helpers import TINY, tiny_world


def _config(tmp_path, s3_uri):
    dataset = f"{s3_uri}/world"
    upload_dataset(tiny_world(), dataset)
    return load_config("demo", [*TINY, f"run.dataset={dataset}", f"run.storage={s3_uri}/runs",
                                f"run.dataset_cache={tmp_path / 'cache'}"])


def _marker_gets(counter: RequestCounter, stage: str) -> int:
    return sum(n for what, n in counter.prefixes.items()
               if what.startswith("GetObject ") and what.endswith(f"/_markers/{stage}"))


def _finish_map(cfg) -> None:
    """``map/manifest.parquet`` and ``_SUCCESS`` as a finished map stage leaves them (one object per
    head: the input check reads the units and fingerprints only)."""
    source = RunDatasets(cfg.run)
    train, evals = resolve_scenes(cfg.run, source)
    sha = map_stage.ensure_run_encoder(cfg, Storage.from_uri(cfg.run.storage).child(cfg.run.name), force=False)
    units = map_stage.plan(cfg, train, evals, sha, source)
    found = {u.key: {"fingerprint": u.fingerprint.value,
                     "objects": [{"key": map_stage.head_key(u.scene, u.direction), "bytes": 1, "sha256": "-"}]}
             for u in units}
    write_manifest(Storage.from_uri(cfg.run.storage).child(cfg.run.name), "map", units, {}, found=found)


@contextmanager
def scene_gets(client) -> Iterator[Counter]:
    """The GETs of the dataset's files during the block, by scene."""
    gets: Counter = Counter()

    def count(request=None, event_name: str = "", **_) -> None:
        if event_name.endswith(".GetObject") and "/world/" in request.url:
            gets[request.url.split("/world/", 1)[1].split("/", 1)[0]] += 1

    client.meta.events.register("before-send.s3", count)
    try:
        yield gets
    finally:
        client.meta.events.unregister("before-send.s3", count)


def test_scenes_read_by_finished_heads_are_not_read_again_until_their_files_change(tmp_path, s3_uri):
    cfg = _config(tmp_path, s3_uri)
    client = Storage.from_uri(s3_uri).client
    with scene_gets(client) as first:
        assert check_inputs(cfg).problems == []
    assert first["s00000"] > 6 and first["s00001"] > 6  # nothing finished: text files and 3 images per scan

    _finish_map(cfg)
    with scene_gets(client) as rerun:
        report = check_inputs(cfg)
    assert report.problems == []
    # s00000 (training: both heads finished, both scans read) is vouched for by the manifest; s00001
    # is an evaluation scene (one head, one scan) and is parsed as before.
    assert "scenes: 1 parsed (text files in full, 3 images per scan decoded), 0 with problems; 1 read by " \
           "this run's finished heads, unchanged since" in report.lines
    assert rerun == {"s00001": first["s00001"]}, rerun

    # A changed file of the vouched scene changes its listing, so its heads' fingerprints: read and found.
    world = Storage.from_uri(cfg.run.dataset)
    image = "s00000/seq1/frame_00007.jpg"
    world.write_bytes(image, world.read_bytes(image)[:-200])
    problems = check_inputs(cfg).problems
    assert problems == [f"scene s00000: {cfg.run.dataset}/{image}: corrupt JPEG: truncated (no end-of-image "
                        "marker)"], problems


def test_generate_plans_from_the_map_manifest_and_reads_only_the_markers_it_does_not_settle(tmp_path, s3_uri):
    cfg = _config(tmp_path, s3_uri)
    run = Storage.from_uri(cfg.run.storage).child(cfg.run.name)
    source = RunDatasets(cfg.run)
    train, _ = resolve_scenes(cfg.run, source)
    units = map_stage.plan(cfg, train, [], map_stage.ensure_run_encoder(cfg, run, force=False), source)
    found = {}
    for unit in units:  # finished heads, as map_stage.run_map_unit and markers.run_unit leave them
        objects = [markers.put(run, map_stage.head_key(unit.scene, unit.direction), b"head " + unit.name.encode())]
        found[unit.key] = {"fingerprint": unit.fingerprint.value, "parts": unit.fingerprint.parts, "rows": 1,
                           "objects": objects}
        run.create_json(markers.marker_key("map", unit.name), found[unit.key])
    write_manifest(run, "map", units, {}, found=found)
    with RequestCounter().watching(run.client) as counter:
        done = executor.finished_map_markers(cfg, run, source)
    assert {name: (m["fingerprint"], m["objects"]) for name, m in done.items()} == \
        {u.name: (u.fingerprint.value, found[u.key]["objects"]) for u in units}
    assert _marker_gets(counter, "map") == 0, counter.prefixes

    # A head that lost its object is not settled by the manifest: its marker is read, and it is not done.
    lost = units[0]
    run.delete(map_stage.head_key(lost.scene, lost.direction))
    with RequestCounter().watching(run.client) as counter:
        done = executor.finished_map_markers(cfg, run, source)
    assert sorted(done) == [u.name for u in units[1:]]
    assert _marker_gets(counter, "map") == 1, counter.prefixes



def test_the_plan_estimates_a_stage_from_a_sample_of_its_markers(tmp_path, s3_uri):
    cfg = load_config("demo", [f"run.storage={s3_uri}/runs"])
    run = Storage.from_uri(cfg.run.storage).child(cfg.run.name)
    for i in range(100):  # finished units of 1 s and 3 s, alternating
        run.write_json(markers.marker_key("map", f"s{i // 2:05d}.{'orig' if i % 2 == 0 else 'flip'}"),
                       {"fingerprint": "f", "parts": {}, "objects": [], "rows": 1,
                        "timings": {"seconds": 1.0 + 2 * (i % 2)}})
    request = StageRequest("map", 100, {"CPU": 1.0})
    counter = RequestCounter()
    with counter.watching(run.client):
        lines = plan_lines(cfg, [request], [NodeType("node", {"CPU": 10.0})])
    measured = re.match(r"map: 100 unit\(s\) of 1 CPU; measured ([0-9.]+) s per unit", lines[0])
    assert measured and 1.5 <= float(measured.group(1)) <= 2.5, lines  # the mean of 1 s and 3 s units
    # One listing and a sample of 32 markers read, not all 100 (one GET each, one after the other).
    assert dict(counter.counts) == {"LIST": 1, "GET": markers.MEASURED_SAMPLE}, counter.operations



def test_a_called_stage_tells_new_work_from_two_listings_not_a_read_per_marker(s3_uri):
    run = Storage.from_uri(s3_uri).child("run")
    for i in range(50):
        run.create_json(markers.marker_key("generate", f"s{i:05d}.orig"), {"unit": i, "timings": {"finished": 1.0}})
    run.write_json("generate/_SUCCESS", {"created": 1.0})
    counter = RequestCounter()
    with counter.watching(run.client):
        before = pipeline._completion_records(run, "generate")
        assert not pipeline._did_work(before, pipeline._completion_records(run, "generate"))
    # Two listings of the markers, the _SUCCESS read twice (it was 2 x (50 GETs + HEAD + GET)).
    assert dict(counter.counts) == {"LIST": 2, "HEAD": 2, "GET": 2}, counter.operations
    # A redone unit: its marker written again (other timings), the stage's _SUCCESS too.
    redone = markers.marker_key("generate", "s00007.orig")
    run.delete(redone)
    run.create_json(redone, {"unit": 7, "timings": {"finished": 2.0}})
    assert pipeline._did_work(before, pipeline._completion_records(run, "generate"))
    # A stage that had only its manifest and _SUCCESS left to write did work too.
    run.delete("generate/_SUCCESS")
    gone = pipeline._completion_records(run, "generate")
    run.write_json("generate/_SUCCESS", {"created": 3.0})
    assert pipeline._did_work(gone, pipeline._completion_records(run, "generate"))
