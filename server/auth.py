"""API keys: `Authorization: Api-Key <key>` (what openpi-client sends), checked in constant time."""

from __future__ import annotations

import base64
import binascii
import hmac
from collections.abc import Mapping

from fastapi import HTTPException, Request, WebSocket

from server.state import StateDep

SCHEME = "api-key"
AUTH_DETAIL = "missing or wrong API key: send the header 'Authorization: Api-Key <key>'"


def key_is_valid(headers: Mapping[str, str], keys: frozenset[str]) -> bool:
    """``headers``: HTTP headers, or gRPC metadata (keys lower-case, as gRPC gives them)."""
    if not keys:
        return True
    scheme, _, presented = headers.get("authorization", "").partition(" ")
    return scheme.lower() == SCHEME and is_a_key(presented.strip(), keys)


def is_a_key(presented: str, keys: frozenset[str]) -> bool:
    presented_bytes = presented.encode()
    return bool(presented) and any(hmac.compare_digest(presented_bytes, k.encode()) for k in keys)


def require_api_key(request: Request, state: StateDep) -> None:
    if not key_is_valid(request.headers, state.api_keys):
        state.metrics.errors.labels("auth").inc()
        raise HTTPException(
            status_code=401,
            detail=AUTH_DETAIL,
            headers={"WWW-Authenticate": "Api-Key"},
        )


# Browsers cannot set headers on a websocket handshake except the subprotocol list, so a
# console offers its key as a subprotocol: "ricl.api-key.<key in unpadded base64url>"
# beside CONSOLE_PROTOCOL, which the server picks (a browser refuses an accepted socket
# whose chosen subprotocol it did not offer). The key stays out of the URL and the logs.
CONSOLE_PROTOCOL = "ricl.console"
KEY_PROTOCOL_PREFIX = "ricl.api-key."


def protocol_key(subprotocols: list[str]) -> str | None:
    for protocol in subprotocols:
        if protocol.startswith(KEY_PROTOCOL_PREFIX):
            encoded = protocol[len(KEY_PROTOCOL_PREFIX) :]
            try:
                return base64.urlsafe_b64decode(encoded + "=" * (-len(encoded) % 4)).decode()
            except (binascii.Error, UnicodeDecodeError):
                return None
    return None


def websocket_key_is_valid(websocket: WebSocket, keys: frozenset[str]) -> bool:
    """The `Authorization` header, else a key offered as a subprotocol."""
    if key_is_valid(websocket.headers, keys):
        return True
    offered = protocol_key(list(websocket.scope.get("subprotocols", [])))
    return offered is not None and is_a_key(offered, keys)


def chosen_subprotocol(websocket: WebSocket) -> str | None:
    return CONSOLE_PROTOCOL if CONSOLE_PROTOCOL in websocket.scope.get("subprotocols", []) else None
