"""Regressor files: the released marepo.pt layout (with its pickled scheduler) under weights_only=True,
and the project's own self-describing checkpoints."""

import io
import os
import pickle
import types

import numpy as np
import pytest
import torch

from marepo.checkpoints import load_marepo_regressor, save_marepo_regressor
from marepo.regressor import MarepoRegressor, RegressorConfig, build_optimizer, build_scheduler
from marepo.regressor.synthetic import random_correspondences

CFG = RegressorConfig(d_model=32, nhead=4, nlayers=6, groups=3)


def trained_pieces(rotation="6d"):
    torch.manual_seed(0)
    model = MarepoRegressor(RegressorConfig(d_model=32, nhead=4, nlayers=6, groups=3, rotation=rotation))
    opt = build_optimizer(model, model.cfg.optim)
    sched = build_scheduler(opt, model.cfg.optim, 50)
    data = random_correspondences(np.random.default_rng(0), 2, 4, 5)
    inputs = (torch.from_numpy(data["sc_b3hw"]), torch.from_numpy(data["K_b33"]))
    model(*inputs).sum().backward()
    opt.step()
    sched.step()
    return model, opt, sched, inputs


def released_file(model, opt, scheduler) -> io.BytesIO:
    buf = io.BytesIO()
    torch.save({"training_epoch": 149, "optimizer": opt.state_dict(), "aceformer_head": model.state_dict(),
                "scheduler": scheduler}, buf)
    buf.seek(0)
    return buf


def same_outputs(a, b, inputs):
    with torch.no_grad():
        return torch.equal(a.eval()(*inputs), b.eval()(*inputs))


def test_released_layout_with_pickled_schedulers_loads_under_weights_only():
    model, opt, sched, inputs = trained_pieces()
    plateau = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, factor=0.95, patience=50)  # marepo_S files
    for scheduler in (sched, plateau):
        buf = released_file(model, opt, scheduler)
        with pytest.raises(pickle.UnpicklingError):  # what a plain torch.load does with this file
            torch.load(io.BytesIO(buf.getvalue()), weights_only=True)
        loaded = load_marepo_regressor(buf, base_cfg=CFG)
        assert (loaded.cfg.d_model, loaded.cfg.nlayers, loaded.cfg.nhead) == (32, 6, 4)
        assert same_outputs(loaded, model, inputs)
    # The allow-list applies to that call only: the process-wide default stays strict.
    with pytest.raises(pickle.UnpicklingError):
        torch.load(released_file(model, opt, sched), weights_only=True)


def test_old_torch_scheduler_pickle_with_bound_anneal_method():
    # torch < 2.2 stored OneCycleLR.anneal_func as a bound method, pickled as getattr(scheduler, name).
    model, opt, sched, inputs = trained_pieces(rotation="9d")

    def _annealing_cos(self, start, end, pct):
        raise AssertionError("never called")

    sched.anneal_func = types.MethodType(_annealing_cos, sched)
    del sched._anneal_func_type
    loaded = load_marepo_regressor(released_file(model, opt, sched), base_cfg=CFG)
    assert loaded.cfg.rotation == "9d" and same_outputs(loaded, model, inputs)


class Evil:
    def __reduce__(self):
        return (os.system, ("echo pwned",))


def test_untrusted_pickles_are_refused():
    model, opt, _, _ = trained_pieces()
    buf = io.BytesIO()
    torch.save({"aceformer_head": model.state_dict(), "scheduler": Evil()}, buf)
    buf.seek(0)
    with pytest.raises(ValueError, match="not a loadable regressor checkpoint"):
        load_marepo_regressor(buf)


def test_project_checkpoint_roundtrip_and_errors(tmp_path):
    model, _, _, inputs = trained_pieces()
    model.set_map_mean(torch.tensor([1.0, 2.0, 3.0]))
    path = tmp_path / "sub" / "regressor.pt"
    save_marepo_regressor(model, path, meta={"epoch": 3})
    loaded = load_marepo_regressor(path)
    assert loaded.cfg == model.cfg and same_outputs(loaded, model, inputs)
    assert torch.equal(loaded.transformer_pose_mean.flatten(), torch.tensor([1.0, 2.0, 3.0]))
    assert torch.load(path, weights_only=True)["meta"] == {"epoch": 3}  # plain tensors and values only

    bad = tmp_path / "bad.pt"
    torch.save({"weights": torch.zeros(1)}, bad)
    with pytest.raises(ValueError, match=r"bad\.pt: expected a released marepo file"):
        load_marepo_regressor(bad)
    wrong = {k: v for k, v in model.state_dict().items() if k != "fc_t.bias"}
    torch.save({"aceformer_head": wrong}, bad)
    with pytest.raises(ValueError, match=r"(?s)bad\.pt: weights do not match.*fc_t\.bias"):
        load_marepo_regressor(bad, base_cfg=CFG)
