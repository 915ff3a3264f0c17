"""`python -m server`: uvicorn with the limits a server facing robots needs, from RICL_*.

What plain `uvicorn server.app:app` lacks and only the server (not the app) can do:

- a header deadline: a connection that has not sent a complete request head within
  RICL_HEADER_TIMEOUT_S (idle after connecting or between requests, or trickling
  its headers) is closed; uvicorn alone holds such a connection forever;
- a connection limit (RICL_MAX_CONNECTIONS, uvicorn's limit_concurrency): beyond it
  new requests get 503;
- the websocket frame limit from RICL_MAX_MESSAGE_BYTES: the websocket layer reads
  frames up to twice the limit, so a message over the limit gets a text frame naming
  it and the connection stays open; only a frame over twice the limit is closed
  (1009), as the websockets library cannot skip a frame it has not buffered.

Body deadlines, the API key and the body caps live in the app (server/guards.py), so
they hold under any ASGI server.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
from collections.abc import Sequence
from typing import Any

import h11
import uvicorn
from uvicorn.protocols.http.h11_impl import H11Protocol

from server.settings import Settings

log = logging.getLogger("ricl.server")

MAX_HEADER_BYTES = 16 * 2**10  # request line + headers (h11's default, set explicitly)
WS_FRAME_FACTOR = 2  # websocket frames read up to this many times RICL_MAX_MESSAGE_BYTES
KEEP_ALIVE_S = 5  # uvicorn's default: idle keep-alive connections close sooner than headers


class HeaderDeadlineProtocol(H11Protocol):
    """uvicorn's h11 protocol plus one deadline per request head.

    The deadline starts when the connection opens or a response completes and is not
    pushed back by incoming bytes (uvicorn's keep-alive timer is), so trickled headers
    cannot hold the connection; it stops once the request head is complete.
    """

    header_timeout_s: float = 10.0

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        self._header_timer: asyncio.TimerHandle | None = None
        super().connection_made(transport)
        self._settle_header_timer()

    def data_received(self, data: bytes) -> None:
        super().data_received(data)
        self._settle_header_timer()

    def on_response_complete(self) -> None:
        super().on_response_complete()
        self._settle_header_timer()

    def connection_lost(self, exc: Exception | None) -> None:
        self._cancel_header_timer()
        super().connection_lost(exc)

    def _settle_header_timer(self) -> None:
        waiting_for_head = (
            not self.transport.is_closing()
            and self.transport.get_protocol() is self  # not upgraded to a websocket
            and self.conn.their_state is h11.IDLE
        )
        if not waiting_for_head:
            self._cancel_header_timer()
        elif self._header_timer is None:
            self._header_timer = self.loop.call_later(self.header_timeout_s, self._header_late)

    def _cancel_header_timer(self) -> None:
        if self._header_timer is not None:
            self._header_timer.cancel()
            self._header_timer = None

    def _header_late(self) -> None:
        self._header_timer = None
        if not self.transport.is_closing():
            # h11 cannot answer a request it has not parsed: close, as keep-alive does.
            self.transport.close()


def protocol_class(header_timeout_s: float) -> type[H11Protocol]:
    return type(
        "HeaderDeadlineProtocol",
        (HeaderDeadlineProtocol,),
        {"header_timeout_s": header_timeout_s},
    )


def uvicorn_config(app: Any, settings: Settings, **options: Any) -> uvicorn.Config:
    """The uvicorn Config for `app` under `settings`; `options` (host, port, ...) pass on."""
    return uvicorn.Config(
        app,
        http=protocol_class(settings.header_timeout_s),
        limit_concurrency=settings.max_connections,
        timeout_keep_alive=KEEP_ALIVE_S,
        h11_max_incomplete_event_size=MAX_HEADER_BYTES,
        ws_max_size=WS_FRAME_FACTOR * settings.max_message_bytes,
        **options,
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m server",
        description="Serve ricl-serve with uvicorn; settings come from RICL_* variables.",
    )
    parser.add_argument("--host", default="127.0.0.1", help="address to bind (%(default)s)")
    parser.add_argument("--port", type=int, default=8000, help="port (%(default)s)")
    parser.add_argument("--log-level", default="info", help="uvicorn log level (%(default)s)")
    return parser


def main(argv: Sequence[str] | None = None) -> None:
    from server.app import create_app  # the app module builds its default app on import

    args = build_parser().parse_args(argv)
    settings = Settings()
    app = create_app(settings, guarded_transport=True)
    config = uvicorn_config(app, settings, host=args.host, port=args.port, log_level=args.log_level)
    uvicorn.Server(config).run()
