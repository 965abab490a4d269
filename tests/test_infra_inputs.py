"""The shipped RayJobs reach their inputs: each overlay is rendered with ``kubectl kustomize``, and the
preflight of its RayJob's own entrypoint (``marepo preflight --plan-only`` with the entrypoint's
arguments) runs against objects uploaded to S3 (SeaweedFS) exactly as docs/cluster.md's upload commands
lay them out, and, for the dataset-volume overlay, copied onto "the volume" the way its fill Job copies
them. The objects are tiny, but real to the checks: the encoder is a real ACE encoder file (loaded), the
scenes are listed and counted, their text files parse and their images decode."""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np
import pytest
from botocore.exceptions import ClientError

from infra_checks_ray import _command, entrypoint_argv
from infra_model import REPO_ROOT, load, pods
from marepo.ace.encoder import EncoderConfig
from orchestration.cli import build_parser, main
from pipelines.config import load_config
from pipelines.store.dataset_cache import CACHE_ENV
from pipelines.store.dataset_source import list_objects
from pipelines.store.input_checks import InputReport, check_encoder
from pipelines.store.storage import Storage

pytestmark = pytest.mark.slow  # about 2,000 objects uploaded, six preflights

CLUSTER_DOC = REPO_ROOT / "docs" / "cluster.md"
PAPER = load_config("mapfree-paper")
DSAC_SPLITS = ("train", "test")


def _tiny_image(path: Path) -> None:
    """A real (decodable) 8 x 8 image: preflight decodes a sample of every scan's frames."""
    path.parent.mkdir(parents=True, exist_ok=True)
    ok, data = cv2.imencode(path.suffix, np.full((8, 8, 3), 127, np.uint8))
    assert ok
    path.write_bytes(data.tobytes())


def _fake_mapfree(root: Path):
    """The Map-free extraction root (``train/<scene>/...``) with the preset's training scenes, one frame
    per scan: the text files parse and the images decode, as preflight checks."""
    frames = ("seq0/frame_00000.jpg", "seq1/frame_00000.jpg")
    for scene in PAPER.run.train_scenes:
        folder = root / "train" / scene
        for frame in frames:
            _tiny_image(folder / frame)
        (folder / "poses.txt").write_text("".join(f"{f} 1 0 0 0 0 0 0\n" for f in frames))
        (folder / "intrinsics.txt").write_text("".join(f"{f} 10 10 4 4 8 8\n" for f in frames))


def _fake_weights(root: Path):
    root.mkdir(parents=True)
    (root / "ace_encoder_pretrained.pt").write_bytes(EncoderConfig().resolved_path().read_bytes())


def _fake_ace(root: Path):
    """ACE's datasets/ folder (DSAC* layout) with every evaluation scene of the preset, one frame per split."""
    for dataset in PAPER.run.eval_datasets:
        for scene in dataset.scenes:
            for split in DSAC_SPLITS:
                folder = root / scene / split
                _tiny_image(folder / "rgb" / "frame-000000.color.png")
                (folder / "poses").mkdir(parents=True)
                (folder / "poses" / "frame-000000.pose.txt").write_text(
                    "1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
                (folder / "calibration").mkdir(parents=True)
                (folder / "calibration" / "frame-000000.calibration.txt").write_text("10\n")


# docs/cluster.md's placeholders for the operator's folders, and what stands in for each.
SOURCES = {"/path/to/mapfree": _fake_mapfree, "/path/to/ace-weights": _fake_weights,
           "/path/to/ace/datasets": _fake_ace}


def kubernetes_uploads() -> list[tuple[str, str]]:
    """``(local folder, s3 destination)`` of every ``marepo datasets upload`` in the Kubernetes section."""
    section = CLUSTER_DOC.read_text().split("\n## Kubernetes", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"^marepo datasets upload (\S+) (s3://\S+)", section, flags=re.MULTILINE)


@pytest.fixture(scope="module")
def uploaded(s3_server, tmp_path_factory):
    """The bucket ``marepo`` on the SeaweedFS server, filled by the docs' own upload commands."""
    try:
        s3_server.client().create_bucket(Bucket="marepo")
    except ClientError as exc:
        if exc.response["Error"]["Code"] not in ("BucketAlreadyOwnedByYou", "BucketAlreadyExists"):
            raise
    uploads = kubernetes_uploads()
    assert sorted(src for src, _ in uploads) == sorted(SOURCES), uploads
    local = tmp_path_factory.mktemp("operator")
    for source, destination in uploads:
        folder = local / source.strip("/").replace("/", "_")
        SOURCES[source](folder)
        assert main(["datasets", "upload", str(folder), destination, "--quiet"]) == 0
    return uploads


def _fill_volume(docs: list[dict], volume: Path) -> str:
    """Copy what the fill Job's ``aws s3 sync SRC DEST`` copies, into ``volume`` standing for its mount;
    the mount path it replaces is returned."""
    fill = next(p for p in pods(docs) if p.role == "Job")
    mount = fill.spec["containers"][0]["volumeMounts"][0]["mountPath"]
    source, destination = re.search(r"aws s3 sync (?:--\S+ )*(s3://\S+) (\S+)", _command(fill.spec["containers"][0])).groups()
    assert destination.rstrip("/") == mount.rstrip("/"), (destination, mount)
    bucket = Storage.from_uri(source)
    target = Storage.from_uri(str(volume))
    for key in list_objects(bucket):
        target.write_bytes(key, bucket.read_bytes(key))
    return mount


def _preflight(argv: list[str], capsys) -> tuple[int, str]:
    assert argv[:2] == ["marepo", "run"], argv
    code = main(["preflight", *argv[2:], "--plan-only"])
    return code, capsys.readouterr().out


@pytest.mark.parametrize("where", ["infra/k8s", "infra/overlays/dataset-volume", "infra/overlays/gcs-ft"])
def test_the_rayjob_entrypoint_finds_every_input_where_the_docs_put_it(where, uploaded, tmp_path, monkeypatch, capsys):
    docs = load().sets()[where]
    job = next(d for d in docs if d["kind"] == "RayJob")
    argv = entrypoint_argv(job)
    if any(p.role == "Job" for p in pods(docs)):  # the dataset on a volume, filled from the bucket
        mount = _fill_volume(docs, tmp_path / "volume")
        argv = [a.replace(f"={mount.rstrip('/')}/", f"={tmp_path / 'volume'}/") for a in argv]
    monkeypatch.setenv(CACHE_ENV, str(tmp_path / "cache"))  # as the pods set it (raycluster.yaml)
    code, out = _preflight(argv, capsys)
    assert code == 0 and out.rstrip().endswith("preflight: OK"), out
    assert "encoder.path: s3://marepo/weights/ace_encoder_pretrained.pt: ACE encoder" in out, out
    assert re.search(rf"run\.dataset: \S+ \(mapfree\): {len(PAPER.run.train_scenes)} scenes", out), out
    for dataset in PAPER.run.eval_datasets:
        assert re.search(rf"run\.eval_datasets {dataset.name}: \S+ \(dsac\): \d+ scenes", out), out
    eval_scenes = len(PAPER.run.all_eval_scenes())
    assert f"map: {2 * len(PAPER.run.train_scenes) + eval_scenes} unit(s)" in out, out
    # The entrypoint's own arguments are what makes it work: without its encoder the preset's
    # weights/ace_encoder_pretrained.pt (not in the image) is missing. (The encoder's check alone: the
    # scene files the preflight above read are the same, ~20 s.)
    encoder = argv.index(next(a for a in argv if a.startswith("encoder.path=")))
    args = build_parser().parse_args(["preflight", *(argv[:encoder - 1] + argv[encoder + 1:])[2:]])
    report = InputReport()
    check_encoder(load_config(args.config, args.overrides), report)
    assert [p for p in report.problems if p.startswith("encoder.path: ")
            and "ace_encoder_pretrained.pt: no such file" in p], report.problems
