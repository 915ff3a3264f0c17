"""What the two remote policy clients (websocket and gRPC) share: the policy interface's
plumbing, and reaching the server with bounded retries and exponential backoff."""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

from client.errors import ServerUnreachable

logger = logging.getLogger(__name__)
T = TypeVar("T")
Self = TypeVar("Self", bound="RemotePolicy")
MAX_BACKOFF_S = 5.0


def check_connection_options(timeout_s: float, connect_retries: int) -> None:
    if connect_retries < 0:
        raise ValueError(f"connect_retries must be >= 0, got {connect_retries}")
    if timeout_s <= 0:
        raise ValueError(f"timeout_s must be > 0, got {timeout_s}")


class RemotePolicy:
    """openpi's policy interface around a connection: ``infer`` and ``close`` are the
    subclass's; ``metadata`` is what the server said about itself on connecting."""

    metadata: dict[str, Any]

    def infer(self, obs: dict) -> dict:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def reset(self) -> None:
        """Start of a new episode. The server keeps no per-episode state, so nothing to send."""

    def get_server_metadata(self) -> dict[str, Any]:
        """The server's metadata (the name openpi-client uses)."""
        return self.metadata

    def __enter__(self: Self) -> Self:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


@dataclass(frozen=True)
class Retries:
    """``retries`` tries after the first; waits ``backoff_s``, doubled each time (<= 5 s)."""

    retries: int
    backoff_s: float
    sleep: Callable[[float], None]

    def connect(
        self,
        attempt: Callable[[], T],
        retried: tuple[type[Exception], ...],
        fatal: Callable[[Exception], Exception | None],
        url: str,
        hint: str,
    ) -> T:
        """``attempt()``'s result; an exception of ``retried`` is tried again unless
        ``fatal`` turns it into the error to raise. ServerUnreachable when no try succeeds."""
        last_error: Exception | None = None
        for number in range(self.retries + 1):
            if number:
                self.sleep(min(self.backoff_s * 2 ** (number - 1), MAX_BACKOFF_S))
            try:
                return attempt()
            except retried as exc:
                if (error := fatal(exc)) is not None:
                    raise error from exc
                last_error = exc
            logger.info("connecting to %s failed (attempt %d): %s", url, number + 1, last_error)
        raise ServerUnreachable(
            f"cannot connect to {url} after {self.retries + 1} attempts: {last_error}. {hint}"
        ) from last_error
