"""Where the driver, the Jobs client and the S3 client point, and what a submitted job carries:
Ray's and the AWS SDK's conventions, no credentials in a runtime env, presets from any directory."""

from __future__ import annotations

import pytest

from orchestration import jobs
from orchestration.cli import build_parser
from orchestration.cli_args import DEFAULT_JOBS_ADDRESS, apply_service_args, jobs_address
from pipelines.config import PRESET_DIR, REPO_ROOT, load_config, preset_path
from pipelines.store.storage import boto_config


def _run_address(argv: list[str], preset: list[str] = ()) -> str:
    args = build_parser().parse_args(["run", "demo", *argv])
    cfg = load_config("demo", list(preset))
    apply_service_args(cfg, args)
    return cfg.ray.address


def test_run_joins_the_cluster_flag_then_ray_address_then_preset(monkeypatch):
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    assert _run_address([]) == ""  # a local Ray
    assert _run_address([], ["ray.address=10.0.0.9:6379"]) == "10.0.0.9:6379"
    monkeypatch.setenv("RAY_ADDRESS", "10.0.0.5:6379")  # what Ray Jobs set for every entrypoint
    assert _run_address([], ["ray.address=10.0.0.9:6379"]) == "10.0.0.5:6379"
    assert _run_address(["--ray-address", "auto"], ["ray.address=10.0.0.9:6379"]) == "auto"
    monkeypatch.setenv("RAY_ADDRESS", "http://127.0.0.1:8265")  # a Jobs API address, for `ray job`
    assert _run_address([]) == ""


def test_jobs_address_follows_rays_job_cli(monkeypatch):
    for name in ("RAY_API_SERVER_ADDRESS", "RAY_ADDRESS"):
        monkeypatch.delenv(name, raising=False)
    assert jobs_address(None) == DEFAULT_JOBS_ADDRESS
    assert jobs_address(None, "http://head:8265") == "http://head:8265"
    monkeypatch.setenv("RAY_ADDRESS", "http://ray-env:8265")
    assert jobs_address(None, "http://head:8265") == "http://ray-env:8265"
    monkeypatch.setenv("RAY_API_SERVER_ADDRESS", "http://api-env:8265")
    assert jobs_address(None) == "http://api-env:8265"
    assert jobs_address("http://flag:8265") == "http://flag:8265"
    # Each jobs subcommand resolves it the same way.
    args = build_parser().parse_args(["jobs", "list"])
    assert args.address is None


def test_s3_path_style_only_for_a_custom_endpoint_and_checksums_when_required(monkeypatch):
    monkeypatch.delenv("AWS_ENDPOINT_URL_S3", raising=False)
    monkeypatch.delenv("AWS_ENDPOINT_URL", raising=False)
    aws = boto_config()
    assert aws.s3 in (None, {}) or "addressing_style" not in aws.s3  # AWS decides (virtual-hosted)
    assert aws.request_checksum_calculation == "when_required"
    assert aws.response_checksum_validation == "when_required"
    monkeypatch.setenv("AWS_ENDPOINT_URL", "http://127.0.0.1:8333")
    assert boto_config().s3 == {"addressing_style": "path"}


def test_submitted_runtime_env_has_no_credentials(monkeypatch):
    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "AKIAEXAMPLEEXAMPLE00")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "very-secret")
    monkeypatch.setenv("AWS_SESSION_TOKEN", "session-secret")
    monkeypatch.setenv("AWS_ENDPOINT_URL", "http://127.0.0.1:8333")
    monkeypatch.setenv("AWS_DEFAULT_REGION", "eu-west-1")
    env = jobs.job_runtime_env([])
    text = repr(env)
    assert "very-secret" not in text and "session-secret" not in text and "AKIAEXAMPLE" not in text
    # The endpoint as this machine sees it is not pushed onto the cluster; the region is harmless.
    assert "AWS_ENDPOINT_URL" not in env["env_vars"] and env["env_vars"]["AWS_DEFAULT_REGION"] == "eu-west-1"
    assert env["working_dir"] == str(REPO_ROOT)  # a source checkout ships its own code
    assert jobs.job_runtime_env(["AWS_ENDPOINT_URL"])["env_vars"]["AWS_ENDPOINT_URL"] == "http://127.0.0.1:8333"


def test_presets_resolve_by_name_and_as_configs_path_from_any_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert preset_path("mapfree-paper") == PRESET_DIR / "mapfree-paper.yaml"
    assert preset_path("configs/demo.yaml") == PRESET_DIR / "demo.yaml"
    assert load_config("configs/mapfree-paper.yaml").ray.address == "auto"
    # A file of the user's own under ./configs/ is theirs, not the preset.
    (tmp_path / "configs").mkdir()
    (tmp_path / "configs" / "demo.yaml").write_text("base: demo\nrun: {name: mine}\n")
    assert load_config("configs/demo.yaml").run.name == "mine"
    with pytest.raises(Exception, match="no such file and no preset"):
        preset_path("configs/absent.yaml")
