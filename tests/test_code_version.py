"""Code fingerprints (``pipelines.store.units.code_version``): prose edits keep them, code edits change them."""

import importlib
import sys
import textwrap

import pytest

from pipelines.store import units

MODULE = '''\
"""A stage's helper module."""

SCALE = 2.0  # metres


def scaled(x):
    """Returns x times SCALE."""
    return x * SCALE


class Head:
    """A head."""

    def width(self):
        """Its width."""
        return 128
'''


@pytest.fixture
def module_dir(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(tmp_path))
    yield tmp_path
    sys.modules.pop("cv_probe", None)


def _version_of(module_dir, source: str) -> str:
    (module_dir / "cv_probe.py").write_text(source)
    importlib.invalidate_caches()
    units._code_version.cache_clear()  # one value per process by design; each edit here is a new "process"
    return units.code_version(["cv_probe"])


@pytest.mark.parametrize("edit", [
    lambda s: s.replace('"""Returns x times SCALE."""', '"""Returns x\n    times SCALE (rewrapped)."""'),
    lambda s: s.replace("  # metres", "  # metres, the map's unit"),
    lambda s: s.replace('    """A head."""\n', ""),
    lambda s: s.replace('        """Its width."""\n', ""),  # a method left without a docstring
    lambda s: s.replace("return x * SCALE", "return (x\n            * SCALE)"),
    lambda s: "# a new header comment\n" + s,
], ids=["docstring-rewrap", "comment", "class-docstring-removed", "method-docstring-removed", "reformat",
        "header-comment"])
def test_prose_and_layout_edits_keep_the_version(module_dir, edit):
    assert _version_of(module_dir, edit(MODULE)) == _version_of(module_dir, MODULE)


@pytest.mark.parametrize("edit", [
    lambda s: s.replace("SCALE = 2.0", "SCALE = 2.5"),
    lambda s: s.replace("return x * SCALE", "return x * SCALE + 0"),
    lambda s: s.replace("return 128", "return 64"),
    lambda s: s + "\nEXTRA = scaled(1.0)\n",
    lambda s: s.replace('"""Its width."""', '"""Its width."""\n        print("width")'),
], ids=["constant", "expression", "method-body", "new-statement", "docstring-kept-code-added"])
def test_code_edits_change_the_version(module_dir, edit):
    assert _version_of(module_dir, edit(MODULE)) != _version_of(module_dir, MODULE)


def test_a_module_without_source_is_refused(module_dir):
    with pytest.raises(FileNotFoundError, match="no_such_module_xyz"):
        units.code_version(["no_such_module_xyz"])


def test_a_syntax_error_names_the_file(module_dir):
    (module_dir / "cv_probe.py").write_text(textwrap.dedent("def broken(:\n    pass\n"))
    importlib.invalidate_caches()
    units._code_version.cache_clear()
    with pytest.raises(SyntaxError) as info:
        units.code_version(["cv_probe"])
    assert info.value.filename.endswith("cv_probe.py")
