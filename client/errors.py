"""Exceptions every client tool raises: the server said no, or could not be reached."""

from __future__ import annotations


class ServerError(RuntimeError):
    """The server refused a request; ``detail`` is its message, ``status`` the HTTP status.

    ``status`` is None for a text frame on the websocket (a bad observation).
    """

    def __init__(
        self,
        detail: str,
        status: int | None = None,
        *,
        context: str = "",
        retry_after: str | None = None,
    ) -> None:
        self.detail = detail
        self.status = status
        self.context = context
        self.retry_after = retry_after  # the Retry-After header of a 503, if any
        prefix = f"{context}: " if context else ""
        code = f" (HTTP {status})" if status is not None else ""
        super().__init__(f"{prefix}server error{code}: {detail}")


class ServerUnreachable(ConnectionError):
    """No connection to the server (refused, dropped, or timed out while connecting).

    ``connected``: the connection was made, so the request may have reached the server
    (its answer was lost); False when nothing was sent.
    """

    def __init__(self, message: str, *, connected: bool = False) -> None:
        super().__init__(message)
        self.connected = connected
