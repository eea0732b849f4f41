"""Bearer-token authentication.

Tokens come from configuration: ``MOENERF_API_TOKENS="alice:<token>,bob:<token>"``.  Every
route under ``/jobs``, ``/sweeps`` and ``/scenes`` needs one (reads too: job configs and logs
are a lab's private data); ``/health``, ``/docs`` and ``/openapi.json`` are public.

A job belongs to the token that submitted it.  The job row stores ``owner_hash`` (a SHA-256
of the token) and the token's name, never the token itself, so a leaked database does not
leak credentials, and rotating a token hands its jobs to nobody.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import os
import re
import secrets
from dataclasses import dataclass
from pathlib import Path

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

log = logging.getLogger(__name__)

MIN_TOKEN_LENGTH = 16
_NAME = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
LOCAL_TOKEN_FILE = "api-token"


@dataclass(frozen=True)
class Principal:
    name: str
    owner_hash: str


def token_hash(token: str) -> str:
    return hashlib.sha256(b"moenerf-owner:" + token.encode()).hexdigest()


def parse_tokens(spec: str) -> list[tuple[str, str]]:
    """``"alice:tok1,bob:tok2"`` -> ``[("alice", "tok1"), ("bob", "tok2")]``.

    Errors name the entry by position and name, never by its token.
    """
    pairs: list[tuple[str, str]] = []
    for index, item in enumerate(part.strip() for part in spec.split(",")):
        if not item:
            continue
        name, sep, token = item.partition(":")
        if not sep:
            raise ValueError(f"MOENERF_API_TOKENS entry {index} is not 'name:token'")
        if not _NAME.match(name):
            raise ValueError(f"MOENERF_API_TOKENS entry {index}: name {name!r} must match {_NAME.pattern}")
        if len(token) < MIN_TOKEN_LENGTH or any(c.isspace() for c in token):
            raise ValueError(
                f"MOENERF_API_TOKENS entry {index} ({name}): token must be >= {MIN_TOKEN_LENGTH} "
                "characters without spaces"
            )
        pairs.append((name, token))
    names = [name for name, _ in pairs]
    if len(set(names)) != len(names):
        raise ValueError("MOENERF_API_TOKENS has a duplicate name")
    return pairs


class TokenRegistry:
    def __init__(self, pairs: list[tuple[str, str]]):
        # Keyed by hash: lookup by a digest leaks nothing useful about the token through timing.
        self._by_hash = {token_hash(token): name for name, token in pairs}

    def __len__(self) -> int:
        return len(self._by_hash)

    def authenticate(self, token: str) -> Principal | None:
        digest = token_hash(token)
        for known, name in self._by_hash.items():
            if hmac.compare_digest(known, digest):
                return Principal(name=name, owner_hash=digest)
        return None


def local_token(state_dir: Path) -> tuple[str, str]:
    """The embedded mode's token when none is configured: a random one kept in a 0600 file.

    The path is logged, the token never is.
    """
    path = state_dir / LOCAL_TOKEN_FILE
    if not path.exists():
        state_dir.mkdir(parents=True, exist_ok=True)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w") as fh:
            fh.write(secrets.token_urlsafe(32) + "\n")
    token = path.read_text().strip()
    log.warning("MOENERF_API_TOKENS is empty: the API accepts the token stored in %s (name 'local')", path)
    return ("local", token)


def bearer_token(request: Request) -> str | None:
    header = request.headers.get("authorization", "")
    scheme, _, value = header.partition(" ")
    if scheme.lower() != "bearer" or not value.strip():
        return None
    return value.strip()


BEARER = HTTPBearer(auto_error=False, scheme_name="bearer",
                    description="a token of MOENERF_API_TOKENS (embedded mode: the file .moenerf-service/api-token)")


def authenticate(request: Request) -> Principal | None:
    """The caller its bearer token names, if any."""
    registry: TokenRegistry = request.app.state.tokens
    token = bearer_token(request)
    return registry.authenticate(token) if token else None


async def require_principal(request: Request, _declared: HTTPAuthorizationCredentials | None = Depends(BEARER)) -> Principal:
    """FastAPI dependency: the caller, or 401.  (``_declared`` puts the bearer scheme in the
    OpenAPI document, so /docs's Authorize button works; the header is parsed here.)"""
    principal = authenticate(request)
    if principal is None:
        raise HTTPException(
            status_code=status.HTTP_401_UNAUTHORIZED,
            detail="missing or invalid bearer token",
            headers={"WWW-Authenticate": "Bearer"},
        )
    return principal
