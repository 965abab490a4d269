"""Placement settings are one definition shared by the run-folder check, MLflow resume and fingerprints."""

from pipelines.store.run_config import output_config
from pipelines.store import placement
from pipelines.config import load_config


def test_placement_keys_are_recognised_at_any_depth():
    for key in ("ray.address", "mlflow.tracking_uri", "run.storage", "map.num_cpus", "train.use_gpu",
                "generate.prefetch_batches", "finetune.device"):
        assert placement.is_placement(key), key
    for key in ("run.seed", "run.storage_class", "train.epochs", "regressor.optim.max_lr", "map.direction"):
        assert not placement.is_placement(key), key


def test_output_config_drops_exactly_the_placement_settings():
    data = output_config(load_config("demo"))
    assert "ray" not in data and "mlflow" not in data and "storage" not in data["run"]
    assert "num_cpus" not in data["map"] and "use_gpu" not in data["train"]
    assert data["run"]["seed"] == 0 and data["train"]["num_workers"] == 2
    moved = load_config("demo", ["ray.num_cpus=1", "map.num_cpus=2", "train.cpus_per_worker=3"])
    assert output_config(moved) == data
