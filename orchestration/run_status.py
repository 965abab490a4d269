"""``marepo status`` across every stage: the unit stages' report (:mod:`pipelines.store.status`) completed
with the stages that are one unit of work (``train``: progress and ETA from its checkpoints), planned from
the run's own saved ``config.yaml`` where it has one."""

from __future__ import annotations

import time

import yaml

from marepo.config import ConfigError, to_dict
from orchestration.schedule_wait import waiting_detail
from pipelines.config import PipelineConfig, config_from_dict
from pipelines.store import verify
from pipelines.store.run_config import CONFIG_KEY, STAGE_FOLDER, STAGES, config_diff, train_prefix
from pipelines.store.status import STATES, driver_gone, run_status


class NoRun(ValueError):
    """Nothing at all is stored where the config says the run is."""


def status_config(given: PipelineConfig, run_storage, given_name: str) -> tuple[PipelineConfig, str]:
    """The config to plan a run's status from, and a line that says which it is: the run's saved
    ``config.yaml`` (the settings the run was made with; ``given`` only located it) where it exists, else
    ``given`` (a folder with records but no config.yaml: stages run without ``marepo run``). Raises
    :class:`NoRun` when the run folder holds nothing, and ConfigError for an unreadable saved config."""
    where = run_storage.uri_of(CONFIG_KEY)
    if not run_storage.exists(CONFIG_KEY):
        if not run_storage.list(""):
            raise NoRun(f"{run_storage.uri_of('')}: no such run (nothing stored there); check run.name "
                        f"('{given.run.name}') and run.storage / --storage ('{given.run.storage}'), or start it "
                        "with `marepo run`")
        return given, f"{given_name} (the run folder has no {CONFIG_KEY}: planned from the config given)"
    try:
        saved_dict = yaml.safe_load(run_storage.read_bytes(CONFIG_KEY))
        saved = config_from_dict(saved_dict)
    except (yaml.YAMLError, ConfigError, TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: the run's saved config is unreadable ({exc})") from None
    saved.run.storage = given.run.storage  # where it was found now, which may differ from where it was made
    differs = config_diff(saved_dict, to_dict(given), to_dict(type(given)()))
    note = f"; {given_name} differs in {len(differs)} setting(s), e.g. {differs[0]}" if differs else ""
    return saved, f"{where} (the run's saved config{note})"


def pipeline_status(cfg: PipelineConfig, run_storage) -> dict:
    """:func:`pipelines.store.status.run_status` (the unit-based stages) completed with an entry for every
    stage of the pipeline that has no unit records, e.g. ``train``: done from its ``_SUCCESS``, progress
    and ETA from its checkpoints. Read-only: safe while a run or job is in progress."""
    report = run_status(cfg, run_storage)
    if report["driver"] is not None and not driver_gone(report["driver"]):
        for st in report["stages"]:  # a stage whose units wait for nodes says so while its driver lives
            st["detail"] = waiting_detail(run_storage, st["stage"]) or st.get("detail", "")
    present = {st["stage"] for st in report["stages"]}
    report["stages"] += [_whole_stage_status(cfg, run_storage, s, report["driver"]) for s in STAGES
                         if s not in present]
    order = {stage: i for i, stage in enumerate(STAGES)}
    report["stages"].sort(key=lambda st: order.get(st["stage"], len(STAGES)))
    return report


def _whole_stage_status(cfg: PipelineConfig, run_storage, stage: str, driver: dict | None) -> dict:
    """The schema of :func:`pipelines.store.status.stage_status` for a stage that is one unit of work: done
    (``_SUCCESS`` and its manifest's objects intact), pending (nothing written yet, or damaged since it
    finished: listed as ``damaged``), else running while the run's driver lives and interrupted once it
    is gone (no ETA then). Registry entries are checked by ``marepo verify``, not here (storage only)."""
    success_key = f"{STAGE_FOLDER[stage]}/_SUCCESS"
    # A claimed stage whose outputs no longer match its manifest is pending again: the next run redoes it.
    check = verify.check_stage(run_storage, stage) if run_storage.exists(success_key) else None
    done = check is not None and check.ok
    detail, eta_s, rate = "", (0.0 if done else None), 0.0
    if stage == "train" and not done:
        detail, eta_s, rate = _train_progress(cfg, run_storage)
    if done:
        state = "done"
    elif check is not None or not run_storage.list(f"{STAGE_FOLDER[stage]}/"):
        state = "pending"
    else:
        state = "running" if driver is not None and not driver_gone(driver) else "interrupted"
    if state != "running":
        eta_s = 0.0 if done else None
    counts = {s: int(s == state) for s in STATES}
    # Rows, bytes and units/s measure the unit stages' output; a one-unit stage has none of them (train's
    # rate is in epochs, its detail and ETA say it).
    st = {"stage": stage, "total": 1, "counts": counts, "rows": None, "bytes": None, "units_per_s": None,
          "epochs_per_s": rate if stage == "train" else None, "eta_s": eta_s, "success": done,
          "units": {stage: {"state": state}}, "problems": {}, "detail": detail}
    if check is not None and not check.ok:
        st["damaged"] = [str(d) for d in check.damage]
        st["units"][stage]["reason"] = "damaged since the stage finished"
    return st


def _train_progress(cfg: PipelineConfig, run_storage) -> tuple[str, float | None, float]:
    """``(detail, eta_s, epochs_per_s)`` from the training checkpoints on storage."""
    prefix = f"{train_prefix(cfg.train)}/checkpoint_"
    metas = sorted(k for k in run_storage.list(prefix) if k.endswith("/meta.json"))
    if not metas:
        return "no checkpoint yet", None, 0.0
    points = [run_storage.read_json(k) for k in metas[-2:]]
    last, total = points[-1], cfg.regressor.optim.epochs
    age_s = time.time() - float(last["time"])
    detail = (f"last checkpoint: epoch {last['epoch']}/{total}, step {last['global_step']}, "
              f"{age_s:.0f}s ago")
    if len(points) < 2 or points[1]["time"] <= points[0]["time"] or points[1]["epoch"] <= points[0]["epoch"]:
        return detail, None, 0.0
    rate = (points[1]["epoch"] - points[0]["epoch"]) / (points[1]["time"] - points[0]["time"])
    return detail, max(total - last["epoch"], 0) / rate, rate
