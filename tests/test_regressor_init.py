"""``regressor.init``: a training that starts from a checkpoint's weights (a released ``marepo.pt`` or a
project ``regressor.pt``), the architecture check, the training's fingerprint and its record on storage,
and that a resumed training continues from its own checkpoint, not from the init. Without Ray: the
stage's pieces (``pipelines.stages.train_init``, ``pipelines.stages.train._start``) as ``run_train`` and
its workers call them."""

import io

import numpy as np
import pytest
import torch

from marepo.regressor import MarepoRegressor, build_optimizer, build_scheduler
from marepo.regressor.checkpoint import checkpoint_meta, init_state_dict, save_marepo_regressor
from marepo.regressor.synthetic import random_correspondences
from marepo.weights_path import resolve_weights_path
from pipelines.config import load_config
from pipelines.stages import train, train_init
from pipelines.store.storage import Storage

SMALL = ["regressor.init=''", "regressor.d_model=32", "regressor.nhead=4", "regressor.nlayers=3",
         "regressor.groups=3"]


def config(tmp_path, *extra):
    return load_config("demo", [*SMALL, f"run.storage={tmp_path}", *extra])


def trained_bytes(cfg, seed: int, released: bool = False) -> bytes:
    """A regressor of ``cfg.regressor``'s architecture with seeded random weights, saved as a project
    checkpoint or in the released layout."""
    torch.manual_seed(seed)
    model = MarepoRegressor(cfg.regressor)
    buf = io.BytesIO()
    if released:
        torch.save({"training_epoch": 149, "aceformer_head": model.state_dict()}, buf)
    else:
        save_marepo_regressor(model, buf, meta={"global_step": 7})
    return buf.getvalue()


def poses(model, data):
    model.eval()
    with torch.no_grad():
        return model(torch.from_numpy(data["sc_b3hw"]), torch.from_numpy(data["K_b33"]),
                     torch.from_numpy(data["mask_b1hw"]), torch.zeros(len(data["K_b33"]), 3))


@pytest.mark.parametrize("released", [False, True])
def test_training_starts_from_the_init_weights(tmp_path, released):
    path = tmp_path / "init.pt"
    cfg = config(tmp_path, f"regressor.init={path}")
    path.write_bytes(trained_bytes(cfg, seed=5, released=released))
    storage = Storage.from_uri(tmp_path).child(cfg.run.name)
    init_bytes = train_init.read_init_bytes(cfg.regressor.init, cfg)
    start = train_init.training_start(cfg, init_bytes)
    train_init.claim_training(storage, cfg, start, init_bytes)
    assert start.started_from.startswith(f"{path} sha256 ") and len(start.init_sha256) == 64
    assert storage.read_bytes(train_init.init_key(cfg.train)) == path.read_bytes()  # the training's copy
    # What every worker does: the init from the training's copy, the model built by _start. Step 0 = the init.
    run = train._start(cfg.regressor, cfg.train, train.WorkerEnv(), 10, None, train_init.load_init(storage, cfg))
    torch.manual_seed(5)
    original = MarepoRegressor(cfg.regressor)
    data = random_correspondences(np.random.default_rng(0), 4, 5, 6)
    assert torch.equal(poses(run.net, data), poses(original, data))
    fresh = train._start(cfg.regressor, cfg.train, train.WorkerEnv(), 10, None, None)
    assert not torch.equal(poses(fresh.net, data), poses(original, data))
    # A fresh optimiser and schedule: a new training run, at its first step's lr.
    assert run.scheduler.last_epoch == 0 and not run.optimizer.state
    assert run.optimizer.param_groups[0]["lr"] == pytest.approx(cfg.regressor.optim.max_lr / cfg.regressor.optim.div_factor)


def test_resume_continues_from_the_trainings_own_checkpoint_not_the_init(tmp_path):
    cfg = config(tmp_path)
    init = init_state_dict(io.BytesIO(trained_bytes(cfg, seed=5)), cfg.regressor)
    torch.manual_seed(9)
    later = MarepoRegressor(cfg.regressor)  # the training's weights at its checkpoint
    optimizer = build_optimizer(later, cfg.regressor.optim)
    scheduler = build_scheduler(optimizer, cfg.regressor.optim, 10)
    optimizer.step()
    scheduler.step()
    state = train.build_state(later, optimizer, scheduler, 0, 3, 3, 1, {})
    run = train._start(cfg.regressor, cfg.train, train.WorkerEnv(resume=state), 10, None, init)
    data = random_correspondences(np.random.default_rng(0), 4, 5, 6)
    assert torch.equal(poses(run.net, data), poses(later, data))
    assert (run.start_epoch, run.start_step, run.scheduler.last_epoch) == (0, 3, 1)


def test_an_init_of_another_architecture_is_refused_naming_the_file_and_what_differs(tmp_path):
    path = tmp_path / "other.pt"
    cfg = config(tmp_path, f"regressor.init={path}")
    path.write_bytes(trained_bytes(config(tmp_path, "regressor.d_model=64"), seed=0, released=True))
    with pytest.raises(ValueError, match=rf"{path}: regressor.init's 'pos_encoding.*' has shape \(64, .*\), "
                                         r"the configured regressor \(d_model=32, .*\) \(32, "):
        train_init.training_start(cfg, train_init.read_init_bytes(cfg.regressor.init, cfg))
    # nhead leaves the shapes alone; a project checkpoint's config says it.
    path.write_bytes(trained_bytes(config(tmp_path, "regressor.nhead=8"), seed=0))
    with pytest.raises(ValueError, match=rf"{path}: regressor.init was trained with nhead=8, the config has "
                                         r"regressor.nhead=4"):
        train_init.training_start(cfg, path.read_bytes())
    path.write_bytes(trained_bytes(config(tmp_path, "regressor.nlayers=6"), seed=0, released=True))
    with pytest.raises(ValueError, match=rf"{path}: regressor.init holds \['transformer.layers.3"):
        train_init.training_start(cfg, path.read_bytes())
    with pytest.raises(FileNotFoundError, match=rf"regressor.init: {tmp_path}/missing.pt: no such file"):
        train_init.read_init_bytes(str(tmp_path / "missing.pt"), cfg)


def test_the_fingerprint_changes_with_the_init_and_a_changed_training_is_not_done(tmp_path):
    path = tmp_path / "init.pt"
    fresh_cfg, init_cfg = config(tmp_path), config(tmp_path, f"regressor.init={path}")
    path.write_bytes(trained_bytes(init_cfg, seed=1))
    fresh = train_init.training_start(fresh_cfg, None)
    first = train_init.training_start(init_cfg, path.read_bytes())
    assert fresh.started_from == "a fresh initialisation (train.seed 0)" and not fresh.init_sha256
    assert train_init.training_start(init_cfg, path.read_bytes()) == first  # deterministic
    path.write_bytes(trained_bytes(init_cfg, seed=2))  # same path, other weights
    second = train_init.training_start(init_cfg, path.read_bytes())
    assert len({fresh.fingerprint, first.fingerprint, second.fingerprint}) == 3
    assert train_init.training_start(config(tmp_path, "regressor.optim.epochs=3"), None).fingerprint != fresh.fingerprint

    storage = Storage.from_uri(tmp_path).child(fresh_cfg.run.name)
    train_init.claim_training(storage, fresh_cfg, fresh, None)
    storage.write_json(train_init.SUCCESS_KEY, {"name": "regressor", "fingerprint": fresh.fingerprint})
    assert train_init.is_trained(storage, fresh_cfg, fresh)
    assert not train_init.is_trained(storage, init_cfg, second)  # a changed init is not skipped as done
    with pytest.raises(train_init.TrainingSettingsChanged,
                       match=rf"training 'regressor' was started with other settings \(fingerprint "
                             rf"{fresh.fingerprint}, started from a fresh .*\); this config gives "
                             rf"{second.fingerprint}, started from {path} sha256 .*--set train.name="):
        train_init.claim_training(storage, init_cfg, second, path.read_bytes())
    # Under a new name it trains (in its own folder); the other training's _SUCCESS no longer counts.
    renamed = config(tmp_path, f"regressor.init={path}", "train.name=from-init")
    start = train_init.training_start(renamed, path.read_bytes())
    train_init.claim_training(storage, renamed, start, path.read_bytes())
    assert not storage.exists(train_init.SUCCESS_KEY)
    assert storage.read_json(train_init.settings_key(renamed.train))["started_from"] == start.started_from
    assert storage.exists("train/regressor/settings.json")  # the first training's record is kept


def test_success_written_before_fingerprints_counts_only_for_a_fresh_training_of_its_name(tmp_path):
    path = tmp_path / "init.pt"
    cfg = config(tmp_path)
    path.write_bytes(trained_bytes(cfg, seed=1))
    storage = Storage.from_uri(tmp_path).child(cfg.run.name)
    storage.write_json(train_init.SUCCESS_KEY, {"name": "regressor"})
    storage.write_bytes("train/regressor/checkpoint_000000010/state.pt", b"x")
    assert train_init.is_trained(storage, cfg, train_init.training_start(cfg, None))
    init_cfg = config(tmp_path, f"regressor.init={path}")
    start = train_init.training_start(init_cfg, path.read_bytes())
    assert not train_init.is_trained(storage, init_cfg, start)
    with pytest.raises(train_init.TrainingSettingsChanged, match="holds checkpoints of a training from a fresh"):
        train_init.claim_training(storage, init_cfg, start, path.read_bytes())


def test_the_demo_starts_from_the_shipped_synth_bench_regressor():
    """The demo preset's ``regressor.init`` is a committed, trained project checkpoint that fits the
    demo's architecture, and says what it was trained on (docs/benchmarks/accuracy.md)."""
    cfg = load_config("demo")
    path = resolve_weights_path(cfg.regressor.init)
    state = init_state_dict(path, cfg.regressor)  # raises on another architecture
    MarepoRegressor(cfg.regressor).load_state_dict(state, strict=True)
    meta = checkpoint_meta(path)
    assert meta["global_step"] >= 10_000 and meta["trained_on"].startswith("synth-bench"), meta
    torch.manual_seed(0)
    fresh = MarepoRegressor(cfg.regressor).state_dict()
    assert any(not torch.equal(fresh[k], v) for k, v in state.items())  # trained, not an initialisation
