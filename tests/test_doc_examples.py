"""Every ``marepo ...`` example of README.md, docs/*.md and the ``--help`` texts works as written.

The cheap ones (config show, datasets validate, every ``--help``) run against the demo preset in a folder
that holds a tiny rendering of its world at ``data/demo``; ``status`` and ``verify`` run there too after a
cheap run of the map stage (slow). The rest (runs, jobs, localize, rendering, services, anything on S3 or
on the real datasets' paths) are not cheap: each must parse, with every flag it uses.
"""

from __future__ import annotations

import re

import pytest
import yaml

from conftest import SESSION_DIR
from doc_commands import Example, doc_examples, help_examples, help_parsers
from marepo.config import ConfigError, apply_overrides, load_yaml
from orchestration.cli import build_parser, main
from pipeline_helpers import TINY, set_args
from pipelines.config import load_config

PARSER = build_parser()
EXAMPLES = doc_examples(PARSER) + help_examples(PARSER)
# The demo preset's world at 120x160 with 8 frames per scan (its 5 scenes, so s00004 is there).
WORLD_SIZE = ["synth.frames_per_scan=8", "synth.width=120", "synth.height=160"]
# The cheap map run: one training scene (two heads) and the held-out one, TINY's mapping sizes.
MAP_RUN = ["run.train_scenes=[s00000]", "train.val_scenes=[]", *WORLD_SIZE,
           *(item for item in TINY if item.split(".")[0] in ("preprocess", "mapping", "head", "ransac"))]


def _runs_here(example: Example) -> bool:
    """Cheap and needs no run: config show, a local datasets validate, --help."""
    argv = example.argv
    if any(arg.startswith("s3://") for arg in argv):
        return False
    return "--help" in argv or argv[0] == "config" or argv[:2] == ("datasets", "validate")


def _needs_run(example: Example) -> bool:
    return example.argv[0] in ("status", "verify") and not any(a.startswith("s3://") for a in example.argv)


def _exit_code(argv) -> int:
    try:
        return main(list(argv))
    except SystemExit as exc:  # --help
        return exc.code


@pytest.fixture(scope="module")
def demo_folder(tmp_path_factory):
    """A folder laid out as :data:`doc_commands.PLACEHOLDERS` says, the current directory while the test
    runs."""
    # Rendered into the train split of an extraction root (the dataset listing does not follow links).
    root, dsac = SESSION_DIR / "doc-mapfree", SESSION_DIR / "doc-dsac"
    world = root / "train"
    assert main(["synth", "demo", *set_args([*WORLD_SIZE, f"run.dataset={world}"])]) == 0
    assert main(["synth", "--layout", "dsac", "--scenes", "1", "--frames", "4", "--size", "120x160",
                 "--out", str(dsac)]) == 0
    folder = tmp_path_factory.mktemp("readme")
    (folder / "data").mkdir()
    (folder / "data" / "demo").symlink_to(world)
    (folder / "data" / "dsac").symlink_to(dsac)
    (folder / "data" / "mapfree").symlink_to(root)
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(folder)
        yield folder


def test_the_examples_are_found():
    """The extraction sees the README's command table and the --help texts' --set examples."""
    found = {" ".join(e.argv) for e in EXAMPLES}
    assert "config show configs/demo.yaml --set regressor.optim.epochs=3" in found
    assert "verify runs/demo --deep" in found and "status configs/demo.yaml --json" in found
    assert "config show demo --set regressor.optim.epochs=3" in found  # from every --set help
    assert any(e.source.startswith("marepo ") for e in EXAMPLES)
    assert sum(map(_runs_here, EXAMPLES)) >= 5 and sum(map(_needs_run, EXAMPLES)) >= 3


@pytest.mark.parametrize("example", [e for e in EXAMPLES if not _runs_here(e)], ids=lambda e: " ".join(e.argv))
def test_every_other_example_parses(example):
    """Not cheap (or on S3 or the real datasets): the command, its flags and their values parse."""
    try:
        PARSER.parse_args(list(example.argv))
    except SystemExit as exc:
        pytest.fail(f"{example.source}: `marepo {example.text}` does not parse (exit {exc.code})")


def _check_overrides_shown(argv: tuple[str, ...], shown: str) -> None:
    """``config show ... --set K=V`` printed a config in which K is V."""
    cfg = yaml.safe_load(shown)
    for flag, item in zip(argv, argv[1:]):
        if flag == "--set":
            key, value = item.split("=", 1)
            node = cfg
            for part in key.split("."):
                node = node[part]
            assert node == load_yaml(value), f"`marepo {' '.join(argv)}` shows {key}={node!r}"


def test_the_cheap_examples_run(demo_folder, capsys):
    ran = 0
    for example in filter(_runs_here, EXAMPLES):
        code = _exit_code(example.argv)
        out = capsys.readouterr()
        assert code == 0, f"{example.source}: `marepo {example.text}` exited {code}: {out.err[-2000:]}"
        if example.argv[0] == "config":
            _check_overrides_shown(example.argv, out.out)
        ran += 1
    assert ran >= 5


def test_every_help_text_prints(capsys):
    for path, _ in help_parsers(PARSER):
        assert _exit_code([*path, "--help"]) == 0
        assert "usage: marepo" in capsys.readouterr().out


def test_a_set_without_equals_suggests_an_override_that_works():
    with pytest.raises(ConfigError, match="expected KEY=VALUE") as error:
        apply_overrides({}, ["regressor.optim.epochs"])
    example = re.search(r"e\.g\. (\S+=\S+)", str(error.value)).group(1)
    value = example.split("=")[1]
    assert load_config("demo", [example]).regressor.optim.epochs == int(value) != load_config("demo").regressor.optim.epochs


@pytest.mark.slow
def test_the_examples_on_a_run_work(demo_folder, capsys):
    """status and verify as written, on the run a cheap `marepo run --stages map` leaves at runs/demo."""
    assert main(["run", "configs/demo.yaml", "--stages", "map", *set_args(MAP_RUN)]) == 0
    capsys.readouterr()
    ran = 0
    for example in filter(_needs_run, EXAMPLES):
        code = _exit_code(example.argv)
        out = capsys.readouterr()
        assert code == 0, f"{example.source}: `marepo {example.text}` exited {code}: {out.err[-2000:]}{out.out}"
        assert "runs/demo" in out.out
        ran += 1
    assert ran >= 3
