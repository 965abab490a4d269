"""Regenerate docs/tracking.md's MLflow screenshots (docs/img/mlflow-*.png) from a finished run.

    .venv/bin/python scripts/mlflow_screenshots.py STORAGE [--run NAME] [--out docs/img]

STORAGE is the storage root of a finished run of all five stages with validation (e.g. the tiny run
of tests/test_stage_tracking.py, or the demo). The store is served as ``marepo ui`` serves it (its
artifacts from ``STORAGE/mlartifacts``), the pages are driven in headless Chromium
(tests/mlflow_pages.py, the same code as the test) at 1400x900 and saved scaled to 1000 px wide.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import cv2

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO), str(REPO / "tests")]  # the project, and the browser helpers the tests use

from browser import Browser  # noqa: E402
from mlflow_pages import capture_pages  # noqa: E402
from orchestration.runtime import local_artifact_root  # noqa: E402
from orchestration.services import MlflowServer  # noqa: E402
from orchestration.tracking import PIPELINE_RECORD_KEY, client  # noqa: E402
from pipelines.store.storage import Storage  # noqa: E402

WIDTH = 1000  # of the copies under docs/img


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("storage", type=Path, help="storage root holding mlflow.db and the run's folder")
    parser.add_argument("--run", default="demo", help="run name (run.name): its pipeline run is shown")
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "img", help="folder for mlflow-<page>.png")
    args = parser.parse_args(argv)
    root = args.storage.resolve()
    tracking_uri = f"sqlite:///{root / 'mlflow.db'}"
    parent = Storage.from_uri(str(root)).child(args.run).read_json(PIPELINE_RECORD_KEY)["mlflow_run_id"]
    with tempfile.TemporaryDirectory(prefix="marepo-shots-") as tmp, \
            MlflowServer(tracking_uri, str(local_artifact_root(tracking_uri)), log_dir=tmp) as server, \
            Browser(Path(tmp) / "chromium-profile") as page:
        shots = capture_pages(page, server.tracking_uri, client(tracking_uri), parent, Path(tmp) / "shots")
        args.out.mkdir(parents=True, exist_ok=True)
        for name, path in shots.items():
            image = cv2.imread(str(path))
            height = round(image.shape[0] * WIDTH / image.shape[1])
            out = args.out / f"mlflow-{name}.png"
            cv2.imwrite(str(out), cv2.resize(image, (WIDTH, height), interpolation=cv2.INTER_AREA))
            print(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
