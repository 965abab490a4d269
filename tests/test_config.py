"""Config machinery: strict validation, overrides, presets, round trips."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import pytest
import yaml

from marepo.config import ConfigError, apply_overrides, dump_yaml, from_dict, to_dict
from marepo.image import landscape_turns, resized_size
from orchestration.cli import main
from pipelines.config import PRESET_DIR, config_from_dict, load_config
from pipelines.stages.map_stage import ensure_run_encoder
from pipelines.store.dataset_source import RunDatasets
from pipelines.store.storage import Storage


@dataclass
class Inner:
    lr: float = 1e-3
    steps: int = 10
    mode: Literal["a", "b"] = "a"
    sizes: tuple[int, int] = (480, 640)


@dataclass
class Outer:
    name: str = "x"
    inner: Inner = field(default_factory=Inner)
    tags: list[str] = field(default_factory=list)
    path: str | None = None


def test_unknown_key_names_path_and_suggests():
    with pytest.raises(ConfigError, match=r"inner\.stpes: unknown key \(did you mean 'steps'\?\)"):
        from_dict(Outer, {"inner": {"stpes": 3}})


@pytest.mark.parametrize("data, message", [
    ({"inner": {"steps": 1.5}}, r"inner\.steps: expected an integer, got 1\.5"),
    ({"inner": {"steps": True}}, r"inner\.steps: expected an integer"),
    ({"inner": {"lr": "fast"}}, r"inner\.lr: expected a number"),
    ({"inner": {"mode": "c"}}, r"inner\.mode: expected one of 'a', 'b'"),
    ({"inner": {"sizes": [1, 2, 3]}}, r"inner\.sizes: expected 2 items"),
    ({"inner": 5}, r"inner: expected a mapping"),
    ({"tags": "solo"}, r"tags: expected a list"),
])
def test_type_errors_name_the_field(data, message):
    with pytest.raises(ConfigError, match=message):
        from_dict(Outer, data)


def test_int_accepted_for_float_and_none_for_optional():
    cfg = from_dict(Outer, {"inner": {"lr": 1}, "path": None})
    assert cfg.inner.lr == 1.0 and isinstance(cfg.inner.lr, float)
    assert cfg.path is None


def test_overrides_parse_yaml_values_and_round_trip():
    data = apply_overrides({}, ["inner.lr=1e-4", "inner.mode=b", "tags=[p, q]", "inner.sizes=[120, 160]"])
    cfg = from_dict(Outer, data)
    assert cfg.inner.lr == pytest.approx(1e-4)
    assert cfg.inner.mode == "b" and cfg.tags == ["p", "q"] and cfg.inner.sizes == (120, 160)
    assert from_dict(Outer, yaml.safe_load(dump_yaml(cfg))) == cfg


def test_override_without_equals_is_rejected():
    with pytest.raises(ConfigError, match="expected KEY=VALUE"):
        apply_overrides({}, ["inner.lr"])


@pytest.mark.parametrize("preset", sorted(p.stem for p in PRESET_DIR.glob("*.yaml")))
def test_every_preset_loads_and_round_trips(preset):
    cfg = load_config(preset)
    assert cfg.run.name == preset
    assert config_from_dict(to_dict(cfg)) == cfg


def test_preset_error_names_the_file(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("run:\n  nmae: x\n")
    with pytest.raises(ConfigError, match=r"bad\.yaml: run\.nmae: unknown key \(did you mean 'name'\?\)"):
        load_config(str(bad))


@pytest.mark.parametrize("overrides, message", [
    (["run.seed=3", "mapping.epochs=-1"], "--set mapping.epochs=-1: mapping: epochs: expected >= 1, got -1"),
    (["mapping.epoch=3"], "--set mapping.epoch=3: mapping.epoch: unknown key"),
    (["regressor.optim.max_lr=0"], "--set regressor.optim.max_lr=0: regressor.optim: max_lr: expected > 0, got 0.0"),
    (["run.eval_scenes=[s00000]", "run.train_scenes=[s00000]", "mapping.epochs=2"],
     "--set run.eval_scenes=[s00000], --set run.train_scenes=[s00000]: run: scenes in both"),
    (["regressor={optim: {epochs: x}}"], "--set regressor={optim: {epochs: x}}: regressor.optim.epochs: expected an integer"),
    (["run.seed"], "--set run.seed: expected KEY=VALUE"),
])
def test_an_override_error_names_the_override_not_the_preset(overrides, message):
    """The preset is fine: the error starts with the --set items at fault, then the field and its value."""
    with pytest.raises(ConfigError) as error:
        load_config("demo", overrides)
    assert str(error.value).startswith(message), str(error.value)
    assert "demo.yaml" not in str(error.value)


def test_base_inheritance_and_override(tmp_path):
    child = tmp_path / "child.yaml"
    child.write_text("base: demo\nrun:\n  seed: 7\n")
    cfg = load_config(str(child), ["run.name=child-run"])
    assert cfg.run.seed == 7 and cfg.run.name == "child-run"
    assert cfg.run.dataset == load_config("demo").run.dataset


def test_unknown_preset_lists_known_ones():
    with pytest.raises(ConfigError, match="presets: .*demo"):
        load_config("no-such-preset")


def test_cli_config_show_and_error_exit_code(capsys):
    assert main(["config", "show", "demo", "--set", "run.seed=3"]) == 0
    assert yaml.safe_load(capsys.readouterr().out)["run"]["seed"] == 3
    assert main(["config", "show", "demo", "--set", "run.sed=3"]) == 2
    assert "run.sed: unknown key" in capsys.readouterr().err


PRESETS = sorted(p.stem for p in PRESET_DIR.glob("*.yaml"))


@pytest.mark.parametrize("preset", PRESETS)
def test_no_preset_lacks_what_its_stages_need(preset):
    cfg = load_config(preset)
    # finetune and evaluate (part of every default run) need held-out scenes, disjoint from training.
    evals = cfg.run.all_eval_scenes()
    assert evals and not set(evals) & set(cfg.run.train_scenes), preset
    # generate crops exactly the frames the encoder sees: the preset's frames, turned and resized (a
    # landscape crop is transposed for portrait frames).
    width, height = cfg.synth.image_size(cfg.run.layout)
    if landscape_turns(width, height, cfg.preprocess):
        width, height = height, width
    crop = (cfg.generate.crop_width, cfg.generate.crop_height)
    assert resized_size(width, height, cfg.preprocess.short_side) == (crop if width >= height else crop[::-1])
    assert cfg.encoder.path, preset


def test_mapfree_paper_names_the_papers_split_evaluation_and_released_encoder(tmp_path):
    cfg = load_config("mapfree-paper")
    # "450 scenes (indexing from 0 to 459, excluding 200-209)" (paper, implementation details): all 460
    # are mapped (both directions); 200-209 are train.val_scenes, held out of training for validation.
    assert cfg.run.train_scenes == [f"s{i:05d}" for i in range(460)]
    trained = [s for s in cfg.run.train_scenes if s not in set(cfg.train.val_scenes)]
    assert trained == [f"s{i:05d}" for i in range(460) if not 200 <= i <= 209]
    assert cfg.run.layout == "mapfree" and cfg.preprocess.orientation == "landscape_ccw"
    by_name = {d.name: d for d in cfg.run.eval_datasets}
    assert by_name["7scenes"].scenes == [f"7scenes_{s}" for s in
                                         ("chess", "fire", "heads", "office", "pumpkin", "redkitchen", "stairs")]
    assert len(by_name["wayspots"].scenes) == 10 and all(d.layout == "dsac" for d in by_name.values())
    assert set(cfg.evaluate.methods) == {"ace", "marepo", "marepo_s", "constant"}
    # The released encoder, never the synthetic one; missing, it is an error naming the file.
    assert Path(cfg.encoder.path).name == "ace_encoder_pretrained.pt"
    missing = load_config("mapfree-paper", [f"encoder.path={tmp_path / 'ace_encoder_pretrained.pt'}"])
    with pytest.raises(FileNotFoundError, match=r"encoder.path: .*ace_encoder_pretrained\.pt: no such file"):
        ensure_run_encoder(missing, Storage.from_uri(str(tmp_path / "run")), force=False)


def test_eval_datasets_are_checked():
    with pytest.raises(ConfigError, match="evaluation scenes named twice"):
        load_config("demo", ["run.eval_datasets=[{name: a, path: /x, scenes: [s00004]}]"])
    with pytest.raises(ConfigError, match="needs a name, a path and its scenes"):
        load_config("demo", ["run.eval_datasets=[{name: a, path: /x}]"])
    cfg = load_config("demo", ["run.eval_datasets=[{name: 7scenes, path: /d, scenes: [7scenes_chess]}]"])
    datasets = RunDatasets(cfg.run)  # a scene is read from the dataset that names it
    assert (datasets.of_scene("7scenes_chess").uri, datasets.of_scene("7scenes_chess").layout) == ("/d", "dsac")
    # A relative run.dataset is made absolute on the driver (the workers' working directory is another).
    assert (datasets.of_scene("s00004").uri, datasets.of_scene("s00004").layout) == (
        os.path.abspath(cfg.run.dataset), "mapfree")


def test_presets_with_scenes_to_spare_validate_on_held_out_training_scenes():
    bench = load_config("synth-bench")
    synth_ids = {f"s{i:05d}" for i in range(bench.synth.scenes)}
    assert len(bench.train.val_scenes) >= 2 and set(bench.train.val_scenes) <= synth_ids - set(bench.run.eval_scenes)
    # Validation points along the whole training beside the training loss (MLflow's curves).
    assert bench.regressor.optim.epochs // bench.train.val_every_epochs >= 20
    paper = load_config("mapfree-paper")  # the paper's validation scenes
    assert paper.train.val_scenes == [f"s{i:05d}" for i in range(200, 210)]
    assert set(paper.train.val_scenes) <= set(paper.run.train_scenes)  # mapped, so they have shards
    assert not set(paper.train.val_scenes) & set(paper.run.all_eval_scenes())


def test_every_preset_names_held_out_evaluation_scenes():
    # finetune and evaluate run on run.eval_scenes; a preset without them fails at its last stage.
    for name in ("demo", "synth-bench"):
        cfg = load_config(name)
        assert cfg.run.eval_scenes and not set(cfg.run.eval_scenes) & set(cfg.run.train_scenes), name


def test_set_changes_one_field_of_a_list_entry():
    """A RayJob entrypoint cannot quote a YAML list, so an index names the entry to change."""
    paper = load_config("mapfree-paper")
    cfg = load_config("mapfree-paper", ["run.eval_datasets.1.path=/data/ace"])
    assert [d.path for d in cfg.run.eval_datasets] == [paper.run.eval_datasets[0].path, "/data/ace"]
    assert cfg.run.eval_datasets[1].scenes == paper.run.eval_datasets[1].scenes  # the rest kept
    with pytest.raises(ConfigError, match=r"--set run.eval_datasets.2.path=x: '2' is not an entry of a list of 2"):
        load_config("mapfree-paper", ["run.eval_datasets.2.path=x"])
    with pytest.raises(ConfigError, match=r"'name' is a value, not a section"):
        load_config("mapfree-paper", ["run.name.x=1"])
