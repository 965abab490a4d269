"""The console (orchestration.console, orchestration.train_follow): only marepo's lines by default, Ray's
and MLflow's with ``--verbose``, no ANSI codes off a terminal, and the train stage's own progress line.

The slow test runs ``marepo run --stages train`` in a subprocess joined to the session's Ray (2 workers,
DDP over gloo) with its stdout and stderr in a pipe, as a user's log file or CI would see them, on a tiny
correspondence dataset written straight into shards (tests/train_helpers.py), and a worker's error must
still reach that console. A quiet run's whole console (no Ray or MLflow lines, no ANSI codes, the train
stage's progress line) is asserted on the last driver of ``tests/test_chaos.py``, which already runs the
pipeline to the end in a subprocess: one Ray Train start-up fewer for the suite. ``--verbose`` is checked
where it acts (``ray.init``'s ``log_to_driver``, MLflow's settings, the ANSI-free streams): a verbose run
too would cost one more Ray Train start-up (~80 s here).
"""

from __future__ import annotations

import importlib.util
import io
import logging
import os
import subprocess
import sys
import warnings
from pathlib import Path
from types import SimpleNamespace

import pytest

from orchestration import console, jobs, tracking
from orchestration.cli import build_parser
from orchestration.runtime import init_ray
from orchestration.train_follow import MetricFollower
from pipelines.config import RayConfig
from pipelines.stages.train_progress import TrainProgress
from pipelines.store.storage import Storage
from pipeline_helpers import RAY_WORKER_LINE_PREFIXES, TINY, set_args, tiny_world
from train_helpers import write_dataset

REPO_ROOT = Path(__file__).resolve().parents[1]
CONSOLE_ENV = (console.VERBOSE_ENV, "RAY_COLOR_PREFIX", "NO_COLOR", "MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR",
               "MLFLOW_LOGGING_LEVEL")
# 2 scenes x 16 frames over 2 workers, 8 a step per worker: 2 steps an epoch.
SCENES, FRAMES, EPOCHS = ["s00000", "s00001"], 16, 2
TRAIN = ["regressor.init=''", "regressor.d_model=32", "regressor.nhead=4", "regressor.nlayers=3",
         "regressor.groups=3",
         f"regressor.optim.epochs={EPOCHS}", "regressor.optim.batch_size=16", "train.log_every_steps=1",
         "train.health_check_interval_s=0.2", "train.system_metrics_interval_s=0", "train.max_failures=0",
         "train.shuffle_window=64"]

@pytest.fixture
def console_state():
    """This process's console settings as they were before the test, restored after it."""
    saved_env = {name: os.environ.pop(name) for name in CONSOLE_ENV if name in os.environ}
    mlflow_level = logging.getLogger("mlflow").level
    yield
    for name in CONSOLE_ENV:
        os.environ.pop(name, None)
    os.environ.update(saved_env)
    logging.getLogger("mlflow").setLevel(mlflow_level)


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def _mlflow_and_own_warning() -> None:
    """One warning from a file of MLflow's package, issued as MLflow does for some (filters reset around
    it, :func:`mlflow.utils.annotations.filter_user_warnings_once`), and one from ours."""
    mlflow_file = str(Path(importlib.util.find_spec("mlflow").origin).with_name("fake.py"))
    with warnings.catch_warnings():
        warnings.simplefilter("once", category=UserWarning)
        warnings.warn_explicit("from mlflow", UserWarning, mlflow_file, 1, module="mlflow.fake")
    warnings.warn_explicit("from marepo", UserWarning, "orchestration/x.py", 1, module="orchestration.x")


def test_off_a_terminal_ray_prints_no_colour_and_ansi_codes_are_dropped(console_state, monkeypatch):
    out, err = io.StringIO(), io.StringIO()
    monkeypatch.setattr(sys, "stdout", out)
    monkeypatch.setattr(sys, "stderr", err)
    console.configure(False)
    assert os.environ["RAY_COLOR_PREFIX"] == "0"
    print("\x1b[36m(RayTrainWorker pid=1)\x1b[0m \x1b[33mhint\x1b[0m")
    print("\x1b[1mbold\x1b[0m", file=sys.stderr)
    assert out.getvalue() == "(RayTrainWorker pid=1) hint\n" and err.getvalue() == "bold\n"
    console.configure(False)  # a second call does not wrap twice
    assert sys.stdout.stream is out


def test_on_a_terminal_colours_stay_unless_no_color(console_state, monkeypatch):
    tty_out, tty_err = _Terminal(), _Terminal()
    monkeypatch.setattr(sys, "stdout", tty_out)
    monkeypatch.setattr(sys, "stderr", tty_err)
    console.configure(False)
    assert sys.stdout is tty_out and "RAY_COLOR_PREFIX" not in os.environ
    monkeypatch.setenv("NO_COLOR", "1")
    console.configure(False)
    assert os.environ["RAY_COLOR_PREFIX"] == "0"


def test_quiet_hides_mlflow_warnings_and_bars_verbose_keeps_them(console_state):
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        console.configure(False)
        _mlflow_and_own_warning()
    assert [str(w.message) for w in seen] == ["from marepo"]
    assert os.environ["MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR"] == "false"
    assert logging.getLogger("mlflow").level == logging.WARNING and not console.verbose()
    for name in CONSOLE_ENV:
        os.environ.pop(name, None)
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        console.configure(True)
        _mlflow_and_own_warning()
    assert [str(w.message) for w in seen] == ["from mlflow", "from marepo"]
    assert console.verbose() and "MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR" not in os.environ


@pytest.mark.parametrize("argv, verbose", [(["run", "demo"], False), (["run", "demo", "--verbose"], True),
                                           (["-v", "run", "demo"], True), (["status", "demo", "-v"], True)])
def test_verbose_flag_before_or_after_the_command(argv, verbose):
    assert build_parser().parse_args(argv).verbose is verbose


def test_ray_init_gets_log_to_driver_from_the_choice(console_state, monkeypatch, tmp_path):
    import ray
    calls = []
    monkeypatch.setattr(ray, "is_initialized", lambda: False)
    monkeypatch.setattr(ray, "init", lambda **kwargs: calls.append(kwargs) or SimpleNamespace(dashboard_url=""))
    init_ray(RayConfig(num_cpus=1), temp_dir=tmp_path)
    init_ray(RayConfig(address="10.0.0.5:6379"))
    monkeypatch.setenv(console.VERBOSE_ENV, "1")
    init_ray(RayConfig(num_cpus=1), temp_dir=tmp_path)
    init_ray(RayConfig(address="10.0.0.5:6379"))
    assert [(c["address"], c["log_to_driver"]) for c in calls] == [
        ("local", False), ("10.0.0.5:6379", False), ("local", True), ("10.0.0.5:6379", True)]


def test_a_submitted_job_gets_the_choice(console_state, monkeypatch):
    assert console.VERBOSE_ENV not in jobs.forwarded_env([])
    monkeypatch.setenv(console.VERBOSE_ENV, "1")
    assert jobs.forwarded_env([])[console.VERBOSE_ENV] == "1"


def test_training_progress_line_counts_steps_epochs_and_loss(caplog):
    log = logging.getLogger("test.progress")
    caplog.set_level(logging.INFO, logger=log.name)
    every_point = TrainProgress("train t", steps_per_epoch=4, epochs=2, logger=log, interval_s=0)
    for step in (2, 4, 6):
        every_point.observe({"train_loss": 1.0 / step, "samples_per_s": 8.0}, step)
    every_point.observe({"val_median_t_m": 0.5}, 8)  # validation: no training loss, ignored
    every_point.observe({"train_loss": 9.0}, 5)  # not past the last step seen, ignored
    every_point.observe({"train_loss": 0.125}, 8)
    lines = [r.getMessage() for r in caplog.records]
    assert [line.split(" (")[0] for line in lines] == ["[train t] 2/8", "[train t] 4/8", "[train t] 6/8",
                                                      "[train t] 8/8"]
    assert lines[0].endswith("epoch 1/2, loss 0.5, 8.0 samples/s") and "epoch 1/2, loss 0.25" in lines[1]
    assert "epoch 2/2, loss 0.1667" in lines[2] and lines[3].endswith("ETA 0s, epoch 2/2, loss 0.125")
    assert all(" steps/s ETA " in line for line in lines)
    caplog.clear()
    # At the default interval a quick run prints its last line only, not one per point.
    steady = TrainProgress("train t", steps_per_epoch=4, epochs=2, logger=log)
    for step in range(1, 9):
        steady.observe({"train_loss": 1.0}, step)
    assert [r.getMessage().split(" (")[0] for r in caplog.records] == ["[train t] 8/8"]


def test_the_follower_shows_the_newest_training_point_from_the_runs_latest_values(caplog, tmp_path, monkeypatch):
    # A real SQLite MLflow run, written the way rank 0 writes it (MetricLogger, one batch per point).
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    mlc = tracking.client(uri)
    run_id = mlc.create_run(tracking.experiment_id(uri, "follow")).info.run_id
    rank0 = tracking.MetricLogger(uri, run_id)
    for step in (5, 10):
        rank0.log({"train_loss": 1.0 / step, "samples_per_s": 2.0 * step, "global_step": step}, step)
    log = logging.getLogger("test.follow")
    caplog.set_level(logging.INFO, logger=log.name)
    progress = TrainProgress("train f", steps_per_epoch=10, epochs=2, logger=log, interval_s=0)
    follower = MetricFollower(uri, run_id, progress)
    # The history is never read: its size grows with the run, the latest values do not.
    monkeypatch.setattr(follower._client, "get_metric_history", lambda *a, **k: pytest.fail("read a whole history"))

    def lines() -> list[str]:
        return [r.getMessage() for r in caplog.records if r.name == log.name]

    follower.poll()
    assert progress.step == 10 and lines()[-1].endswith("epoch 1/2, loss 0.1, 20.0 samples/s")
    rank0.log({"val_median_t_m": 0.4}, 12)  # a validation point: no new training step
    follower.poll()
    assert progress.step == 10 and len(lines()) == 1
    rank0.log({"train_loss": 0.05, "samples_per_s": 30.0, "global_step": 20}, 20)
    follower.poll()
    assert progress.step == 20 and lines()[-1].endswith("epoch 2/2, loss 0.05, 30.0 samples/s")


# --- marepo run --stages train, in a subprocess on a real local Ray -----------------------------------

def _train_run(tmp_path: Path, ray_address: str, break_a_shard: bool = False) -> tuple[int, str]:
    """``marepo run demo --stages train`` on the tiny dataset, joined to the session's Ray; returns (exit
    code, stdout + stderr)."""
    run_storage = Storage.from_uri(str(tmp_path / "runs")).child("console")
    write_dataset(run_storage, SCENES, FRAMES, 1, seed=0)
    if break_a_shard:
        shard = f"shards/{SCENES[1]}/orig/part-00000.parquet"
        run_storage.write_bytes(shard, run_storage.read_bytes(shard)[:100])
    overrides = [*TINY, *TRAIN, "run.name=console", "run.storage=runs", f"run.dataset={tiny_world()}"]
    env = {name: value for name, value in os.environ.items()
           if name not in (*CONSOLE_ENV, "RAY_ADDRESS", "PYTHONWARNINGS")}
    done = subprocess.run([sys.executable, "-m", "orchestration.cli", "run", "demo", *set_args(overrides),
                           "--stages", "train", "--ray-address", ray_address],
                          cwd=tmp_path, env={**env, "PYTHONPATH": str(REPO_ROOT)},
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, timeout=600)
    return done.returncode, done.stdout


@pytest.mark.slow
def test_a_failing_train_worker_is_shown_with_worker_output_off(ray_cluster, tmp_path):
    code, output = _train_run(tmp_path, ray_cluster.get_runtime_context().gcs_address, break_a_shard=True)
    assert code != 0
    assert not [line for line in output.splitlines() if line.startswith(RAY_WORKER_LINE_PREFIXES)], output[-4000:]
    # The worker's own error (pipelines.stages.train_data.ShardUnreadable), raised again on the driver.
    assert f"shards/{SCENES[1]}/orig/part-00000.parquet: cannot read this Parquet shard" in output, output[-4000:]
