"""``marepo localize`` errors name the file at fault and what to pass instead; a ``models:/`` regressor
from a folder without a store leaves nothing behind. Small real files, no inference: every error comes
before the networks run."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
import yaml

from marepo.ace.encoder import FEATURE_DIM, Encoder
from marepo.ace.head import Head, HeadConfig
from marepo.checkpoints import CheckpointError, load_ace_head, save_ace_encoder, save_ace_head
from marepo.regressor import MarepoRegressor
from marepo.regressor.checkpoint import save_marepo_regressor
from marepo.regressor.model import RegressorConfig
from marepo.config import to_dict
from orchestration.cli import main
from pipelines.config import load_config

SMALL_REGRESSOR = {"d_model": 32, "nhead": 4, "nlayers": 3, "groups": 3}


@pytest.fixture
def files(tmp_path):
    """A run folder (``runs/r/config.yaml``, ``runs/r/heads/s00000/orig.pt``, ``runs/r/encoder/encoder.pt``),
    a loose copy of the head, a regressor checkpoint and a folder of two images."""
    head = Head(HeadConfig(width=16), in_channels=FEATURE_DIM)
    (tmp_path / "runs" / "r").mkdir(parents=True)
    (tmp_path / "runs" / "r" / "config.yaml").write_text(yaml.safe_dump(to_dict(load_config("demo"))))
    run_head = tmp_path / "runs" / "r" / "heads" / "s00000" / "orig.pt"
    save_ace_head(head, run_head)
    save_ace_encoder(Encoder(), tmp_path / "runs" / "r" / "encoder" / "encoder.pt")
    loose = tmp_path / "elsewhere" / "orig.pt"
    save_ace_head(head, loose)
    regressor = tmp_path / "regressor.pt"
    save_marepo_regressor(MarepoRegressor(RegressorConfig(**SMALL_REGRESSOR)), regressor)
    images = tmp_path / "images"
    images.mkdir()
    for i in range(2):
        cv2.imwrite(str(images / f"frame_{i:05d}.jpg"), np.full((32, 24, 3), 128, np.uint8))
    return {"run_head": run_head, "loose_head": loose, "regressor": regressor, "images": images,
            "out": tmp_path / "out", "tmp": tmp_path}


def _localize(files, head, *extra) -> list[str]:
    return ["localize", "--images", str(files["images"]), "--head", str(head), "--focal", "30",
            "--out", str(files["out"]), *extra]


def _error(capsys, argv) -> str:
    assert main(argv) == 2
    return capsys.readouterr().err


def test_a_head_outside_a_run_asks_for_the_encoder(files, capsys):
    err = _error(capsys, _localize(files, files["loose_head"], "--method", "ace"))
    assert f"{files['loose_head']}: not in a run folder" in err and "--encoder" in err
    assert "no such encoder file" not in err


def test_a_run_without_its_encoder_names_it_and_asks_for_one(files, capsys):
    encoder = files["tmp"] / "runs" / "r" / "encoder" / "encoder.pt"
    encoder.unlink()
    err = _error(capsys, _localize(files, files["run_head"], "--method", "ace"))
    assert f"{encoder}: no such encoder file (the encoder of the run of {files['run_head']})" in err
    assert "pass --encoder" in err


def test_a_missing_head_is_named_not_the_encoder(files, capsys):
    missing = files["tmp"] / "runs" / "r" / "heads" / "s00009" / "orig.pt"
    err = _error(capsys, _localize(files, missing, "--method", "ace"))
    assert f"{missing}: no such head file" in err and "encoder" not in err


def test_a_regressor_given_as_the_head_is_recognised(files, capsys):
    err = _error(capsys, _localize(files, files["regressor"], "--method", "ace", "--short-side", "24",
                                   "--orientation", "native", "--precision", "fp32",
                                   "--encoder", str(files["tmp"] / "runs" / "r" / "encoder" / "encoder.pt")))
    assert f"{files['regressor']}: not an ACE head file: it looks like a marepo regressor checkpoint" in err
    assert "--regressor" in err and "got dict" not in err
    bad = files["tmp"] / "bad.pt"
    torch.save({"weights": {"a": torch.zeros(1)}, "epoch": 3}, bad)
    with pytest.raises(CheckpointError, match=r"entries that are not tensors \(weights, epoch\)"):
        load_ace_head(bad)


def test_a_registered_regressor_without_a_store_here_writes_nothing(files, capsys, monkeypatch):
    cwd = files["tmp"] / "somewhere"
    cwd.mkdir()
    monkeypatch.chdir(cwd)
    err = _error(capsys, _localize(files, files["run_head"], "--regressor", "models:/marepo-regressor@champion"))
    assert f"no MLflow store at {cwd / 'runs' / 'mlflow.db'}" in err and "--mlflow-uri" in err
    assert list(cwd.iterdir()) == []
