"""``train.scenes``: a training on a subset of the run's training scenes (several trainings of one run
folder on one generate stage's shards): which shards it reads, how bad names are refused, and that the
subset is part of the training's fingerprint."""

import pytest

from marepo.config import ConfigError
from pipelines.config import load_config
from pipelines.stages import train, train_data, train_init
from pipelines.store.storage import Storage
from tests.train_helpers import write_dataset

SCENES = ["s00000", "s00001", "s00002", "s00003"]
SMALL = ["regressor.init=''", "train.val_scenes=[]"]


@pytest.fixture(scope="module")
def index(tmp_path_factory):
    storage = Storage.from_uri(tmp_path_factory.mktemp("shards"))
    return train_data.index_from_manifest(write_dataset(storage, SCENES, 4, 1))


def _cfg(*extra):
    return load_config("demo", [*SMALL, *extra])


def test_no_scenes_reads_every_training_scene(index):
    assert train.training_scenes(index, _cfg().train) is index


def test_a_subset_reads_its_scenes_and_the_validation_scenes_only(index):
    tcfg = _cfg("train.scenes=[s00002]", "train.val_scenes=[s00000]").train
    part = train.training_scenes(index, tcfg)
    assert part.scenes() == ["s00000", "s00002"]
    assert part.n_frames == 2 * 4
    # The validation scene is then held out of it as always.
    training, validation = train._split_held_out(part, tcfg.val_scenes)
    assert training.scenes() == ["s00002"] and validation.scenes() == ["s00000"]


def test_a_scene_without_shards_is_refused_naming_the_field(index):
    with pytest.raises(ValueError, match=r"train.scenes: \['s00009'\] are not training scenes of the run"):
        train.training_scenes(index, _cfg("train.scenes=[s00001,s00009]").train)


@pytest.mark.parametrize("overrides, message", [
    (["train.scenes=[s00004]"], r"train.scenes: \['s00004'\] are evaluation scenes"),
    (["run.train_scenes=[s00000,s00001]", "train.scenes=[s00001,s00002]"],
     r"train.scenes: \['s00002'\] are not in run.train_scenes"),
    (["train.scenes=[s00001,s00001]"], r"scenes: \['s00001'\] named twice"),
])
def test_bad_subsets_are_refused_when_the_config_loads(overrides, message):
    with pytest.raises(ConfigError, match=message):
        _cfg(*overrides)


def test_the_subset_is_part_of_the_trainings_fingerprint():
    every = train_init.training_start(_cfg(), None).fingerprint
    one = train_init.training_start(_cfg("train.scenes=[s00000]"), None).fingerprint
    two = train_init.training_start(_cfg("train.scenes=[s00000,s00001]"), None).fingerprint
    assert len({every, one, two}) == 3
    assert train_init.training_start(_cfg("train.scenes=[s00000]"), None).fingerprint == one  # deterministic
