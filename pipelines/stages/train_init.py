"""Where a training of the train stage starts (``regressor.init``) and what identifies it.

A training (``train/<train.name>/``) is identified by its fingerprint: the output-determining settings of
the ``regressor`` and ``train`` sections and the sha256 of the init weights. The fingerprint is recorded
in the training's folder before it starts (``settings.json``, create-only), in its checkpoints' state and
in the stage's ``_SUCCESS``, so that a changed init (or a changed setting under ``--force``) is neither
skipped as done nor resumed from another training's checkpoints. The init's bytes are copied into the
training's folder (``init.pt``), where every worker reads them and the provenance stays.
"""

from __future__ import annotations

import hashlib
import io
import json
import time
from dataclasses import asdict, dataclass

from marepo.regressor.checkpoint import init_state_dict
from marepo.weights_path import weights_location
from pipelines.store.input_files import InputFileError, open_input_file
from pipelines.store.run_config import STAGE_FOLDER, output_config, train_prefix

SUCCESS_KEY = f"{STAGE_FOLDER['train']}/_SUCCESS"


class TrainingSettingsChanged(RuntimeError):
    """``train/<name>/`` holds a training made with other settings (the message says which and what to do)."""


@dataclass(frozen=True)
class TrainingStart:
    """What a training starts from and its fingerprint."""

    init: str  # regressor.init as configured ('' = fresh)
    init_sha256: str  # '' for a fresh start
    started_from: str  # one line for reports: "<init> sha256 <...>" or "a fresh initialisation (...)"
    fingerprint: str

    def record(self) -> dict:
        return asdict(self)


def init_key(train_cfg) -> str:
    return f"{train_prefix(train_cfg)}/init.pt"


def settings_key(train_cfg) -> str:
    return f"{train_prefix(train_cfg)}/settings.json"


def read_init_bytes(init: str, cfg) -> bytes:
    """The bytes of ``regressor.init`` given as a file path or an ``s3://`` object (a ``models:/`` URI is
    resolved by the caller, which has the registry)."""
    try:
        with open_input_file(weights_location(init), cfg.run.dataset_cache, cfg.run.dataset_cache_gb) as path:
            return path.read_bytes()
    except InputFileError as exc:
        raise InputFileError(f"regressor.init: {exc}") from None


def training_start(cfg, init_bytes: bytes | None) -> TrainingStart:
    """The start of ``cfg``'s training from ``init_bytes`` (the weights of ``regressor.init``; None for a
    fresh start), checked against the configured architecture (ValueError naming the file)."""
    sha = ""
    started = f"a fresh initialisation (train.seed {cfg.train.seed})"
    if init_bytes is not None:
        buf = io.BytesIO(init_bytes)
        buf.name = cfg.regressor.init  # errors name the configured file
        init_state_dict(buf, cfg.regressor)
        sha = hashlib.sha256(init_bytes).hexdigest()
        started = f"{cfg.regressor.init} sha256 {sha}"
    settings = output_config(cfg)
    if not settings["train"].get("scenes"):  # every training scene, as before the field: fingerprints unchanged
        settings["train"].pop("scenes", None)
    canonical = json.dumps({"regressor": settings["regressor"], "train": settings["train"], "init_sha256": sha},
                           sort_keys=True, separators=(",", ":"))
    return TrainingStart(cfg.regressor.init, sha, started, hashlib.sha256(canonical.encode()).hexdigest()[:12])


def is_trained(run_storage, cfg, start: TrainingStart) -> bool:
    """Whether the stage's ``_SUCCESS`` is this training's. One written before fingerprints were recorded
    counts for a training of the same name without ``regressor.init`` (as such folders were made)."""
    if not run_storage.exists(SUCCESS_KEY):
        return False
    done = run_storage.read_json(SUCCESS_KEY)
    if "fingerprint" not in done:
        return done.get("name", cfg.train.name) == cfg.train.name and not start.init
    return done["fingerprint"] == start.fingerprint


def claim_training(run_storage, cfg, start: TrainingStart, init_bytes: bytes | None) -> None:
    """Record ``start`` as what ``train/<name>/`` trains (create-only) and copy the init there; refuse
    (:class:`TrainingSettingsChanged`) if the folder holds a training with another fingerprint. A stale
    ``_SUCCESS`` (another training's) is removed first: this training is not done."""
    key = settings_key(cfg.train)
    folder = run_storage.uri_of(train_prefix(cfg.train))
    if not run_storage.exists(key) and run_storage.list(f"{train_prefix(cfg.train)}/checkpoint_") and start.init:
        raise TrainingSettingsChanged(
            f"{folder}: holds checkpoints of a training from a fresh initialisation (made before trainings "
            f"recorded their start), but regressor.init is {start.init}; " + _remedy(folder))
    run_storage.create_json(key, {**start.record(), "created": time.time()})
    saved = run_storage.read_json(key)
    if saved.get("fingerprint") != start.fingerprint:
        raise TrainingSettingsChanged(
            f"{folder}: training '{cfg.train.name}' was started with other settings (fingerprint "
            f"{saved.get('fingerprint')}, started from {saved.get('started_from')}); this config gives "
            f"{start.fingerprint}, started from {start.started_from}; " + _remedy(folder))
    if run_storage.exists(SUCCESS_KEY) and not is_trained(run_storage, cfg, start):
        run_storage.delete(SUCCESS_KEY)
    if init_bytes is not None and not run_storage.exists(init_key(cfg.train)):
        run_storage.write_bytes(init_key(cfg.train), init_bytes)


def _remedy(folder: str) -> str:
    return (f"train under a new name (--set train.name=...; {folder} and its checkpoints are kept), or "
            f"delete {folder} to train again under this name")


def load_init(run_storage, cfg) -> dict | None:
    """The init weights (a state dict) from the training's copy, or None for a fresh start."""
    if not cfg.regressor.init:
        return None
    buf = io.BytesIO(run_storage.read_bytes(init_key(cfg.train)))
    buf.name = run_storage.uri_of(init_key(cfg.train))
    return init_state_dict(buf, cfg.regressor)
