"""What ``marepo run`` prints at the end: each stage's outcome, the evaluation table, where MLflow and
the Ray dashboard are, and what to do about an incomplete run."""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass, field
from pathlib import Path

from orchestration.runtime import local_artifact_root
from orchestration.tracking import runs_page_url, shown_uri


@dataclass
class StageOutcome:
    stage: str
    # "ran", "skipped" (already done before this invocation), "incomplete" (returned but left failed
    # units or no _SUCCESS), "failed" (raised), "not run" (an earlier stage failed).
    status: str
    output: str = ""
    seconds: float = 0.0
    error: str = ""
    failures: list[str] = field(default_factory=list)
    # unit key -> retries Ray needed (a worker died or the unit raised), from the stage's _SUCCESS
    retried: dict[str, int] = field(default_factory=dict)
    # Units finished in this invocation (new completion markers or _SUCCESS): an incomplete or failed
    # stage that mapped some heads before quarantining others still ran.
    worked: bool = False


@dataclass
class PipelineResult:
    run_name: str
    run_uri: str
    config_fingerprint: str
    outcomes: list[StageOutcome]
    tracking_uri: str
    experiment: str
    mlflow_run_id: str
    dashboard_url: str
    eval_table: str
    ray_started: bool = True  # False: map, generate and train were skipped as done (no Ray needed)
    experiment_id: str = ""
    dataset_changes: list[str] = field(default_factory=list)  # datasets changed since the last run's listing

    @property
    def ran(self) -> list[str]:
        """Stages that did work in this invocation; one that left units undone says so."""
        return [o.stage if o.status == "ran" else f"{o.stage} ({o.status})" for o in self.outcomes
                if o.status == "ran" or (o.worked and o.status in ("incomplete", "failed"))]

    @property
    def skipped(self) -> list[str]:
        return [o.stage for o in self.outcomes if o.status == "skipped"]

    @property
    def ok(self) -> bool:
        return all(o.status in ("ran", "skipped") for o in self.outcomes)

    @property
    def exit_code(self) -> int:
        return 0 if self.ok else 1

    def summary(self) -> str:
        lines = [f"\n== marepo run '{self.run_name}' (config {self.config_fingerprint}) at {self.run_uri}"]
        lines += [f"  dataset {line}" for line in self.dataset_changes]
        for o in self.outcomes:
            lines += _outcome_lines(o)
        lines.append(f"  ran: {', '.join(self.ran) or 'nothing'}; skipped as already done: "
                     f"{', '.join(self.skipped) or 'nothing'}")
        if self.eval_table:
            lines += ["", self.eval_table.rstrip()]
        lines.append("")
        lines.append(f"MLflow: experiment '{self.experiment}', pipeline run {self.mlflow_run_id}; "
                     + mlflow_open_hint(self.tracking_uri, self.experiment_id))
        if not self.ray_started:
            lines.append("Ray: not started (no stage that runs on Ray had work)")
        else:
            lines.append(f"Ray dashboard: {self.dashboard_url or 'off for this local run (--set ray.include_dashboard=true)'}")
        if not self.ok:
            lines += next_steps(self.outcomes, self.run_name)
        return "\n".join(lines) + "\n"


def _outcome_lines(o: StageOutcome) -> list[str]:
    where = f" -> {o.output}" if o.output else ""
    took = f" in {o.seconds:.1f}s" if o.status in ("ran", "incomplete", "failed") else ""
    lines = [f"  {o.stage:<9} {o.status.upper():<10}{took}{where}"]
    if o.error:
        lines.append("            error: " + o.error.strip().replace("\n", "\n            "))
    for failure in o.failures:
        lines.append(f"            unit {failure}")
    if o.retried:
        lines.append(f"            {len(o.retried)} unit(s) retried by Ray after a worker died or the "
                     "unit raised: " + ", ".join(f"{k} ({n}x)" for k, n in sorted(o.retried.items())))
    return lines


# Errors a plain rerun repeats: the input or the settings must change first.
_NEEDS_A_FIX = ("DatasetError", "ConfigError", "FingerprintMismatch", "HeadQualityError", "AllQuarantined")


def next_steps(outcomes: list[StageOutcome], run_name: str) -> list[str]:
    """What to do about an incomplete run: "rerun" only where a rerun can help (a crash, a lost worker,
    damaged objects), "fix, then rerun" where it repeats the failure (bad input, changed settings)."""
    quarantined = [f for o in outcomes for f in o.failures if "(quarantined," in f]
    needs_fix = [o for o in outcomes if o.status == "failed" and o.error.startswith(_NEEDS_A_FIX)]
    # A damaged shard (pipelines.stages.train_data.ShardUnreadable, possibly wrapped by Ray Train): only a run
    # that includes generate repairs it; with generate among the stages, the plain rerun does.
    damaged = [o for o in outcomes if o.status == "failed" and "ShardUnreadable" in o.error]
    if damaged and not any(o.stage == "generate" for o in outcomes):
        needs_fix += damaged
    rerunnable = [o for o in outcomes if o.status in ("failed", "incomplete") and o not in needs_fix
                  and (o.status == "failed" or len(o.failures) > sum("(quarantined," in f for f in o.failures))]
    lines = []
    if quarantined:
        lines.append(f"QUARANTINED: {len(quarantined)} unit(s) have bad input (the first root problem of each is "
                     "listed above): fix the dataset (`marepo datasets validate DATASET` lists every problem; "
                     "a head below the map.* quality gates needs other mapping settings), then rerun; "
                     "a rerun without a fix quarantines them again. The other scenes' results are kept.")
    if needs_fix:
        what = ("rerun with generate among --stages (it redoes the damaged units)" if needs_fix[0] in damaged
                else "fix the cause named in its error, then rerun")
        lines.append(f"PIPELINE STOPPED at {needs_fix[0].stage}: {what}; the same command alone repeats it.")
    if rerunnable or not lines:
        lines.append(f"PIPELINE INCOMPLETE: rerun the same command to continue run '{run_name}' "
                     "(finished units are kept; damaged ones are found and redone).")
    return lines


def mlflow_open_hint(tracking_uri: str, experiment_id: str = "") -> str:
    """How to see the runs: a server's runs page, or ``marepo ui`` on the folder of a local store."""
    if tracking_uri.startswith(("http://", "https://")):
        server = shown_uri(tracking_uri)
        return f"open {runs_page_url(server, experiment_id) if experiment_id else server}"
    root = local_artifact_root(tracking_uri)
    if root is None:
        return f"tracking store {shown_uri(tracking_uri)}"
    return f"view with: {marepo_command()} ui {root.parent}"


def marepo_command() -> str:
    """The ``marepo`` executable beside this Python (a venv's ``.venv/bin/marepo`` works without activating
    the venv), else plain ``marepo``."""
    beside = Path(sys.executable).parent / "marepo"
    return str(beside) if beside.is_file() and os.access(beside, os.X_OK) else "marepo"
