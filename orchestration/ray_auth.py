"""Where this process's Ray auth token is: the one lookup the driver (:mod:`orchestration.runtime`) and the
Jobs client (:mod:`orchestration.jobs`) share.

Ray 2.61 enables token auth by default and looks for the token, in order, in ``RAY_AUTH_TOKEN``, the file
named by ``RAY_AUTH_TOKEN_PATH``, and ``~/.ray/auth_token`` (where ``ray up`` and ``ray get-auth-token``
put it). A driver that joins a cluster must present that cluster's token, so a token is only created for a
cluster this process starts itself (:func:`token_env_for_local_ray`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from orchestration.services import write_ray_token

AUTH_MODE_ENV = "RAY_AUTH_MODE"
TOKEN_ENV = "RAY_AUTH_TOKEN"
TOKEN_PATH_ENV = "RAY_AUTH_TOKEN_PATH"


def ray_home_token_path() -> Path:
    """``~/.ray/auth_token``: Ray's own default, read when neither variable is set."""
    return Path.home() / ".ray" / "auth_token"


def marepo_token_path() -> Path:
    """Where a token for a local Ray that marepo starts itself is kept (never shown to a cluster)."""
    return Path.home() / ".cache" / "marepo" / "ray_auth_token"


@dataclass(frozen=True)
class TokenLookup:
    """The result of :func:`find_ray_token`: ``source`` names where Ray would read the token (the
    variable or the file); ``problem`` is empty when a non-empty token is there."""

    source: str
    problem: str = ""

    @property
    def found(self) -> bool:
        return not self.problem


def auth_disabled() -> bool:
    return os.environ.get(AUTH_MODE_ENV, "").strip().lower() == "disabled"


def find_ray_token() -> TokenLookup:
    """Look where Ray itself looks, in its order (see the module docstring); nothing is created."""
    if os.environ.get(TOKEN_ENV, "").strip():
        return TokenLookup(TOKEN_ENV)
    path_env = os.environ.get(TOKEN_PATH_ENV, "").strip()
    path = Path(path_env).expanduser() if path_env else ray_home_token_path()
    try:
        return TokenLookup(str(path), "" if path.read_text().strip() else f"{path} is empty")
    except OSError as exc:
        return TokenLookup(str(path), f"cannot read {path} ({exc.strerror})")


def missing_token_message(lookup: TokenLookup, what: str) -> str:
    return (f"no Ray auth token for {what}: {lookup.problem}. Run `ray get-auth-token` on the head node and "
            "put the token in ~/.ray/auth_token here, or in a file named by RAY_AUTH_TOKEN_PATH (or set "
            "RAY_AUTH_MODE=disabled if the cluster was started with auth disabled).")


def token_env_for_local_ray() -> dict[str, str]:
    """The variables a local Ray that this process starts needs: none when Ray already finds a token
    (or auth is off); else a fresh token file, at ``RAY_AUTH_TOKEN_PATH`` when that names a missing or
    empty file, otherwise at :func:`marepo_token_path` (made once, then reused)."""
    if auth_disabled() or find_ray_token().found:
        return {}
    path_env = os.environ.get(TOKEN_PATH_ENV, "").strip()
    path = Path(path_env).expanduser() if path_env else marepo_token_path()
    if not (path.is_file() and path.read_text().strip()):
        write_ray_token(path)
    return {TOKEN_PATH_ENV: str(path)}
