"""The model registry: the trained regressor with its signature, input example, lineage and aliases.

* :func:`register_regressor` logs the regressor as a pyfunc model from code
  (:mod:`orchestration.regressor_pyfunc`: the project's checkpoint, no pickled objects) with a
  signature and an input example, registers it and points the alias ``candidate`` at it; the version
  carries the training run's name and dataset digest as tags.
* :func:`promote_if_better` is called by ``evaluate``: the alias ``champion`` moves to the evaluated
  version when there is no champion yet, or when it beats the champion on the same evaluation scenes
  (lower mean of the per-scene median translation errors of ``marepo``; a tie keeps the champion).
* :func:`entry_uri` / :func:`entry_problem`: a registered version as a row of the train stage's manifest
  (``models:/<name>/<version>`` with the checkpoint's size and sha256, also the version's
  ``marepo.checkpoint_sha256`` tag) and its check (the version exists and holds that checkpoint), for
  ``marepo verify`` and a rerun's check before it skips ``train``.
* :func:`resolve_regressor` turns ``models:/<name>@<alias>`` (or ``models:/<name>/<version>``) into the
  local checkpoint file for ``marepo localize``.
"""

from __future__ import annotations

import contextlib
import io
import logging
import sys
from pathlib import Path

import mlflow
import numpy as np
from mlflow.models import ModelSignature
from mlflow.types.schema import Schema, TensorSpec

from orchestration import console, tracking

log = logging.getLogger(__name__)

CANDIDATE, CHAMPION = "candidate", "champion"
PYFUNC_CODE = Path(__file__).with_name("regressor_pyfunc.py")
CHECKPOINT_ARTIFACT = "regressor"  # artifacts/regressor.pt inside the logged model
SCENES_TAG, SCORE_TAG = "marepo.eval.scenes", "marepo.eval.marepo_median_t_m"
CHECKPOINT_SHA_TAG = "marepo.checkpoint_sha256"


def signature() -> ModelSignature:
    """World-frame scene coordinates of a map (the ACE head's output), the intrinsics of the coordinate
    map, the valid cells (all true: no mask) and the map's mean (the head's) -> camera-to-world pose."""
    f32, b = np.dtype(np.float32), np.dtype(np.bool_)
    return ModelSignature(
        inputs=Schema([TensorSpec(f32, (-1, 3, -1, -1), "sc_b3hw"), TensorSpec(f32, (-1, 3, 3), "K_b33"),
                       TensorSpec(b, (-1, 1, -1, -1), "mask_b1hw"), TensorSpec(f32, (-1, 3), "map_mean_b3")]),
        outputs=Schema([TensorSpec(f32, (-1, 4, 4), "pose_c2w_b44")]))


def input_example(batch: dict) -> dict[str, np.ndarray]:
    """The first sample of a :func:`pipelines.store.shards.decode_batch` batch in the signature's terms
    (its coordinates back in the world frame: the shards store them minus the head mean)."""
    mask = batch["mask_b1hw"][:1].astype(bool)
    mean = batch["mean_b3"][:1].astype(np.float32)
    sc = np.where(mask, batch["sc_b3hw"][:1] + mean[:, :, None, None], 0.0).astype(np.float32)
    return {"sc_b3hw": sc, "K_b33": batch["K_b33"][:1].astype(np.float32), "mask_b1hw": mask, "map_mean_b3": mean}


def register_regressor(tracking_uri: str, run_id: str, checkpoint: Path, example: dict, name: str,
                       tags: dict[str, str]) -> str:
    """Log, register and alias (``candidate``) the regressor of ``run_id``; returns the version."""
    with tracking._active(tracking_uri, run_id), _mlflow_notices_hidden():
        info = mlflow.pyfunc.log_model(name="model", python_model=str(PYFUNC_CODE),
                                       artifacts={CHECKPOINT_ARTIFACT: str(checkpoint)}, signature=signature(),
                                       input_example=example, pip_requirements=tracking.model_requirements(),
                                       registered_model_name=name)
    version = str(info.registered_model_version)
    mlc = tracking.client(tracking_uri)
    for key, value in tags.items():
        mlc.set_model_version_tag(name, version, key, value)
    mlc.set_registered_model_alias(name, CANDIDATE, version)
    return version


@contextlib.contextmanager
def _mlflow_notices_hidden():
    """MLflow prints "Successfully registered model" and "Created version" to stderr at any log level (and
    its own ``disable_logging`` does not last through ``log_model``, which re-enables its stream); the
    train stage's line says both. So the block's stderr is held and dropped, or written out if the block
    raises; this process's log records go to the handler's own stream, not through ``sys.stderr``. As
    printed with ``--verbose`` (:mod:`orchestration.console`)."""
    if console.verbose():
        yield
        return
    held = io.StringIO()
    try:
        with contextlib.redirect_stderr(held):
            yield
    except BaseException:
        sys.stderr.write(held.getvalue())
        raise


def entry_uri(name: str, version: str) -> str:
    return f"models:/{name}/{version}"


def entry_problem(tracking_uri: str, row: dict) -> str:
    """What is wrong with a manifest row ``models:/<name>/<version>`` (see the module docstring): "" when
    the version exists with the row's checkpoint; other URI keys are not registry entries."""
    if not row["key"].startswith("models:/"):
        return f"not a registry entry, no check known for {row['key']}"
    name, _, version = row["key"].removeprefix("models:/").rpartition("/")
    if tracking_uri.startswith("sqlite:///") and not Path(tracking_uri.removeprefix("sqlite:///")).is_file():
        return f"tracking store {tracking.redact_value(tracking_uri)} does not exist"
    try:
        entry = tracking.client(tracking_uri).get_model_version(name, version)
    except mlflow.exceptions.MlflowException as exc:
        return f"not in the registry at {tracking.redact_value(tracking_uri)} ({exc.error_code})"
    if entry.tags.get(CHECKPOINT_SHA_TAG) != row["sha256"]:
        return (f"the registered version holds another checkpoint (tag {CHECKPOINT_SHA_TAG} "
                f"{entry.tags.get(CHECKPOINT_SHA_TAG) or 'absent'})")
    return ""


def promote_if_better(tracking_uri: str, name: str, version: str, scenes: list[str], median_t_m: float) -> str:
    """Record the version's evaluation and move ``champion`` to it if it wins; returns what happened."""
    mlc = tracking.client(tracking_uri)
    scene_key = ",".join(sorted(scenes))
    mlc.set_model_version_tag(name, version, SCENES_TAG, scene_key)
    mlc.set_model_version_tag(name, version, SCORE_TAG, repr(float(median_t_m)))
    try:
        champion = mlc.get_model_version_by_alias(name, CHAMPION)
    except mlflow.exceptions.MlflowException:
        champion = None
    if champion is not None and str(champion.version) == str(version):
        return f"version {version} is already the champion"
    if champion is not None:
        if champion.tags.get(SCENES_TAG) != scene_key:
            return (f"champion (version {champion.version}) was evaluated on other scenes "
                    f"({champion.tags.get(SCENES_TAG) or 'none recorded'}): kept")
        best = float(champion.tags[SCORE_TAG])
        if not median_t_m < best:
            return f"champion (version {champion.version}, {best:.4f} m) kept: version {version} has {median_t_m:.4f} m"
    mlc.set_registered_model_alias(name, CHAMPION, version)
    return f"version {version} is the new champion ({median_t_m:.4f} m)"


def resolve_regressor(ref: str, tracking_uri: str, dest: Path, setting: str = "--regressor") -> Path:
    """A local regressor checkpoint for ``ref``: a file path as is, or a ``models:/`` URI downloaded from
    the registry of ``tracking_uri`` into ``dest`` (only its checkpoint); errors name ``setting``."""
    if not ref.startswith("models:/"):
        return Path(ref)
    store = Path(tracking_uri.removeprefix("sqlite:///")) if tracking_uri.startswith("sqlite:///") else None
    if store is not None and not store.is_file():  # MLflow would create an empty store there
        raise FileNotFoundError(f"{setting} {ref}: no MLflow store at {store}; run from the folder whose runs/ "
                                "holds the run's mlflow.db, or pass --mlflow-uri")
    name, sep, alias = ref.removeprefix("models:/").partition("@")
    name, _, number = name.partition("/") if not sep else (name, "", "")
    mlc = tracking.client(tracking_uri)
    try:
        version = mlc.get_model_version_by_alias(name, alias).version if sep else number
        source = mlc.get_model_version_download_uri(name, version)
        folder = mlflow.artifacts.download_artifacts(artifact_uri=f"{source.rstrip('/')}/artifacts",
                                                     dst_path=str(dest), tracking_uri=tracking_uri)
    except mlflow.exceptions.MlflowException as exc:
        raise FileNotFoundError(f"{setting} {ref}: not in the registry of {tracking.redact_value(tracking_uri)} "
                                f"({str(exc).splitlines()[0]})") from None
    files = sorted(Path(folder).glob(f"{CHECKPOINT_ARTIFACT}*"))
    if not files:
        raise FileNotFoundError(f"{setting} {ref}: the model holds no {CHECKPOINT_ARTIFACT} checkpoint")
    return files[0]
