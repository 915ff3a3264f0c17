"""API keys: `Authorization: Api-Key <key>` (what openpi-client sends), checked in constant time."""

from __future__ import annotations

import hmac
from collections.abc import Mapping

from fastapi import HTTPException, Request

from server.state import StateDep

SCHEME = "api-key"
AUTH_DETAIL = "missing or wrong API key: send the header 'Authorization: Api-Key <key>'"


def key_is_valid(headers: Mapping[str, str], keys: frozenset[str]) -> bool:
    """``headers``: HTTP headers, or gRPC metadata (keys lower-case, as gRPC gives them)."""
    if not keys:
        return True
    scheme, _, presented = headers.get("authorization", "").partition(" ")
    if scheme.lower() != SCHEME or not presented:
        return False
    presented_bytes = presented.strip().encode()
    return any(hmac.compare_digest(presented_bytes, key.encode()) for key in keys)


def require_api_key(request: Request, state: StateDep) -> None:
    if not key_is_valid(request.headers, state.api_keys):
        state.metrics.errors.labels("auth").inc()
        raise HTTPException(
            status_code=401,
            detail=AUTH_DETAIL,
            headers={"WWW-Authenticate": "Api-Key"},
        )
