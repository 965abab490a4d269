"""Where a configured weights file is: an ``s3://`` URI as given, a relative path against the
repository root, or, for an installed wheel, against the data folder it installs
(``<prefix>/share/marepo-scale``, pyproject's data-files), so presets name ``weights/...`` either way."""

from __future__ import annotations

import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
# Where a wheel install puts the repository's weights/ folder.
INSTALLED_DATA = Path(sys.prefix) / "share" / "marepo-scale"


def resolve_weights_path(path: str) -> Path:
    """``path`` as a local file path (absolute; ``~`` expanded)."""
    local = Path(path).expanduser()
    if local.is_absolute():
        return local
    in_source = REPO_ROOT / local
    installed = INSTALLED_DATA / local
    return installed if not in_source.exists() and installed.exists() else in_source


def weights_location(path: str) -> str:
    """An ``s3://`` URI as given (fetched by the pipeline's storage layer), else :func:`resolve_weights_path`."""
    return path if path.startswith("s3://") else str(resolve_weights_path(path))
