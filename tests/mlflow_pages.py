"""The MLflow UI pages docs/tracking.md shows, driven in headless Chromium (:mod:`browser`) and captured:
the experiment's runs table as ``marepo ui`` opens it, the training run's metric and validation charts,
and three artifact plots. Each wait raises (naming what the page showed) when its content never renders,
so a test calling :func:`capture_pages` fails on a page that does not show what the docs say."""

from __future__ import annotations

import json
from pathlib import Path

from orchestration.tracking import STAGE_TAG, TRAINING_VIEW_QUERY, runs_page_url

# docs/img/ names of the captures.
SHOTS = ("experiment-runs", "train-metrics", "train-validation", "train-error-cdf", "map-quality")


def stage_runs(mlc, parent_run_id: str) -> dict[str, object]:
    """The pipeline run's child runs by stage (the latest of each)."""
    parent = mlc.get_run(parent_run_id)
    children = mlc.search_runs([parent.info.experiment_id], f"tags.mlflow.parentRunId = '{parent_run_id}'",
                               order_by=["attributes.start_time ASC"])
    return {run.data.tags[STAGE_TAG]: run for run in children}


def close_assistant(page) -> None:
    """Close the MLflow Assistant panel, which covers a third of the page."""
    page.evaluate("document.querySelectorAll('button[aria-label=\"Close\"]').forEach(b => b.click())")


def search_charts(page, text: str) -> None:
    """Type into the run page's "Search metric charts" box (a React input: set the value natively)."""
    page.evaluate("""(() => {
        const input = document.querySelector('input[placeholder*="Search metric"]');
        const setter = Object.getOwnPropertyDescriptor(HTMLInputElement.prototype, 'value').set;
        setter.call(input, %s);
        input.dispatchEvent(new Event('input', {bubbles: true}));
    })()""" % json.dumps(text))


def capture_pages(page, server_url: str, mlc, parent_run_id: str, out_dir: Path) -> dict[str, Path]:
    """Screenshots of :data:`SHOTS` (``<out_dir>/<name>.png``) of the pipeline run ``parent_run_id``."""
    parent = mlc.get_run(parent_run_id)
    exp = parent.info.experiment_id
    runs = stage_runs(mlc, parent_run_id)
    train_id = runs["train"].info.run_id
    shots = {}
    page.goto(runs_page_url(server_url, exp))
    # Every stage run is a row of the model-training runs table, without unfolding the pipeline's run.
    page.wait_for_text([parent.info.run_name, *(r.info.run_name for r in runs.values()), "Model training"],
                       timeout_s=150)
    close_assistant(page)
    shots["experiment-runs"] = page.screenshot(out_dir / "experiment-runs.png")

    page.goto(f"{server_url}/#/experiments/{exp}/runs/{train_id}/model-metrics?{TRAINING_VIEW_QUERY}")
    page.wait_for_text(["train_loss", "samples_per_s"], timeout_s=90)
    page.wait_for("document.querySelectorAll('.js-plotly-plot').length >= 3", timeout_s=90, what="metric charts")
    close_assistant(page)
    assert "Evaluation runs" not in page.text(), "the run page is in MLflow's GenAI view"
    shots["train-metrics"] = page.screenshot(out_dir / "train-metrics.png")
    # The validation curves (charts render as they scroll into view: filter to them instead).
    search_charts(page, "val_")
    page.wait_for_text(["val_median_t_m", "val_median_r_deg"], timeout_s=60)
    page.wait_for("document.querySelectorAll('.js-plotly-plot').length >= 2", timeout_s=60, what="validation charts")
    shots["train-validation"] = page.screenshot(out_dir / "train-validation.png")

    for run_id, artifact, shot in ((train_id, "plots/error_cdf.png", "train-error-cdf"),
                                   (runs["map"].info.run_id, "quality/histograms.png", "map-quality")):
        page.goto("about:blank")  # a fresh load: the app ignores a hash change to another artifact
        page.goto(f"{server_url}/#/experiments/{exp}/runs/{run_id}/artifacts/{artifact}?{TRAINING_VIEW_QUERY}")
        # The artifact view names the file and shows it as an image fetched into a blob.
        page.wait_for(f"document.body.innerText.includes({json.dumps(artifact)}) && Array.from(document.images)"
                      ".some(i => i.src.startsWith('blob:') && i.complete && i.naturalWidth > 100)",
                      timeout_s=90, what=f"the image {artifact}")
        close_assistant(page)
        shots[shot] = page.screenshot(out_dir / f"{shot}.png")
    return shots
