"""What a ricl-serve server would refuse, checked on the robot before anything is sent.

Both policy clients (websocket and gRPC) run the server's own observation check
(client.contract) with the limits the server reports in its metadata, and raise
``ObservationRefused`` instead of sending an observation it would refuse.
"""

from __future__ import annotations

from typing import Any

from client import schema
from client.contract import ObservationError, check_observation
from client.errors import ServerError

RICL_SERVE = "ricl-serve"


class ObservationRefused(ServerError, ObservationError):
    """An observation the server would refuse, refused on the robot and never sent.

    ``detail`` is the message the server would have answered; caught as a
    ``ServerError`` or as the contract's ``ObservationError``.
    """

    def __init__(self, detail: str, url: str) -> None:
        super().__init__(detail, context=f"observation for {url} (checked here, not sent)")


def reported_limit(metadata: dict[str, Any], name: str) -> int | None:
    """A limit the server reports, or None (not reported, or not a positive int)."""
    limits = metadata.get("limits")
    value = limits.get(name) if isinstance(limits, dict) else None
    return value if isinstance(value, int) and not isinstance(value, bool) and value > 0 else None


def observation_refusal(obs: Any, metadata: dict[str, Any]) -> str | None:
    """What the server of ``metadata`` would answer about a decoded observation, or None
    when it accepts it or is not ricl-serve (other openpi servers take other keys)."""
    if metadata.get("server") != RICL_SERVE:
        return None
    try:
        check_observation(obs, reported_limit(metadata, "max_image_side") or schema.MAX_IMAGE_SIDE)
    except ObservationError as exc:
        return str(exc)
    return None
