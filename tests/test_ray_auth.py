"""Which Ray auth token the driver and the Jobs client use: the one Ray itself would find, and a new one only
for a local Ray that marepo starts (orchestration.ray_auth, runtime.ray_env, jobs.check_auth_token)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
from orchestration import jobs
from orchestration.runtime import RayTokenMissing, ray_env


@pytest.fixture
def home(tmp_path, monkeypatch) -> Path:
    """A fresh HOME with no token anywhere Ray looks."""
    monkeypatch.setenv("HOME", str(tmp_path))
    for name in ("RAY_AUTH_TOKEN", "RAY_AUTH_TOKEN_PATH", "RAY_AUTH_MODE"):
        monkeypatch.delenv(name, raising=False)
    return tmp_path


def _files(folder: Path) -> list[str]:
    return sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file())


def test_token_in_the_environment_is_used_as_is(home, monkeypatch):
    monkeypatch.setenv("RAY_AUTH_TOKEN", "cluster-token")
    assert "RAY_AUTH_TOKEN_PATH" not in ray_env(local=True)
    assert "RAY_AUTH_TOKEN_PATH" not in ray_env(local=False)
    jobs.check_auth_token()
    assert _files(home) == []


def test_token_path_variable_is_used_and_never_rewritten(home, monkeypatch):
    token = home / "elsewhere" / "token"
    token.parent.mkdir()
    token.write_text("cluster-token\n")
    monkeypatch.setenv("RAY_AUTH_TOKEN_PATH", str(token))
    assert "RAY_AUTH_TOKEN_PATH" not in ray_env(local=True)
    assert "RAY_AUTH_TOKEN_PATH" not in ray_env(local=False)
    jobs.check_auth_token()
    assert token.read_text() == "cluster-token\n"
    assert _files(home) == ["elsewhere/token"]


def test_ray_up_token_in_home_is_used_for_a_joined_and_a_local_cluster(home):
    """`ray up` ships the cluster's token only as ~/.ray/auth_token: no other token may be made."""
    (home / ".ray").mkdir()
    (home / ".ray" / "auth_token").write_text("cluster-token\n")
    for local in (False, True):
        env = ray_env(local=local)
        assert "RAY_AUTH_TOKEN_PATH" not in env, env
    jobs.check_auth_token()
    assert _files(home) == [".ray/auth_token"]


def test_joining_without_any_token_fails_naming_where_ray_looks(home):
    with pytest.raises(RayTokenMissing, match=r"cannot read .*\.ray/auth_token.*ray get-auth-token"):
        ray_env(local=False)
    with pytest.raises(jobs.JobsError, match=r"cannot read .*\.ray/auth_token"):
        jobs.check_auth_token()
    assert _files(home) == []  # nothing made for a cluster that has its own token


def test_an_empty_token_file_counts_as_missing(home, monkeypatch):
    empty = home / "token"
    empty.write_text("\n")
    monkeypatch.setenv("RAY_AUTH_TOKEN_PATH", str(empty))
    with pytest.raises(RayTokenMissing, match="is empty"):
        ray_env(local=False)


def test_auth_disabled_needs_no_token(home, monkeypatch):
    monkeypatch.setenv("RAY_AUTH_MODE", "disabled")
    assert "RAY_AUTH_TOKEN_PATH" not in ray_env(local=False)
    assert "RAY_AUTH_TOKEN_PATH" not in ray_env(local=True)
    jobs.check_auth_token()
    assert _files(home) == []


def test_a_local_ray_without_a_token_gets_one_made_once(home):
    first = ray_env(local=True)["RAY_AUTH_TOKEN_PATH"]
    assert Path(first) == home / ".cache" / "marepo" / "ray_auth_token"
    token = Path(first).read_text()
    assert len(token.strip()) == 64 and oct(Path(first).stat().st_mode & 0o777) == "0o600"
    assert ray_env(local=True)["RAY_AUTH_TOKEN_PATH"] == first
    assert Path(first).read_text() == token  # reused, not replaced
    assert not (home / ".ray").exists()


def test_a_local_ray_gets_its_token_where_the_path_variable_points(home, monkeypatch):
    wanted = home / "mine" / "token"
    monkeypatch.setenv("RAY_AUTH_TOKEN_PATH", str(wanted))
    assert ray_env(local=True)["RAY_AUTH_TOKEN_PATH"] == str(wanted)
    assert wanted.read_text().strip()
    assert _files(home) == ["mine/token"]


@pytest.mark.slow
def test_driver_joins_a_real_cluster_with_the_token_from_home(ray_head, tmp_path):
    """A driver whose only token is ~/.ray/auth_token (as on a `ray up` head) joins the cluster: init_ray
    must not replace it with a fresh one, which the cluster would refuse."""
    (tmp_path / ".ray").mkdir()
    (tmp_path / ".ray" / "auth_token").write_text(Path(os.environ["RAY_AUTH_TOKEN_PATH"]).read_text())
    env = {k: v for k, v in os.environ.items() if k not in ("RAY_AUTH_TOKEN_PATH", "RAY_AUTH_TOKEN")}
    env.update(HOME=str(tmp_path), PYTHONPATH=str(REPO_ROOT))
    script = ("import ray; from orchestration.runtime import init_ray; from pipelines.config import RayConfig; "
              f"h = init_ray(RayConfig(address={ray_head.address!r})); "
              "print('cpus', int(ray.cluster_resources()['CPU'])); h.shutdown()")
    done = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "cpus 2" in done.stdout
    assert not (tmp_path / ".cache" / "marepo" / "ray_auth_token").exists()
