"""Slow and oversized clients against a real uvicorn (issue 16, items 7 and 8).

`running_server` serves the app with server/serve.py's config, as `python -m server`
does; the last test starts `python -m server` itself. Deadlines are set to 1 s and
every check waits up to READ_TIMEOUT_S for the server to act: the assertions are
"the server closed it", never "it took less than N ms".
"""

from __future__ import annotations

import socket
import time
from collections.abc import Iterator
from pathlib import Path
from urllib.parse import urlparse

import httpx
import pytest
from conftest import TEST_ENCODER, make_demo, observation_from
from live_server import running_server, server_process
from websockets.exceptions import InvalidStatus
from websockets.sync.client import ClientConnection, connect

from client.wire import packb, unpackb
from server.serve import WS_FRAME_FACTOR, uvicorn_config
from server.settings import Settings

READ_TIMEOUT_S = 20.0  # generous: the deadlines under test are 1 s
MSGPACK = {"content-type": "application/msgpack"}


def make_settings(tmp_path: Path, **overrides: object) -> Settings:
    values: dict = {
        "data_dir": tmp_path / "data",
        "policy": "retrieve-and-play",
        "encoder": TEST_ENCODER,
        "header_timeout_s": 1.0,
        "body_timeout_s": 1.0,
        **overrides,
    }
    return Settings(**values)


def raw_socket(url: str) -> socket.socket:
    parsed = urlparse(url)
    return socket.create_connection((parsed.hostname, parsed.port), timeout=READ_TIMEOUT_S)


def read_until_closed(sock: socket.socket) -> bytes:
    """Everything the server sends until it closes; fails if it keeps the connection."""
    received = b""
    try:
        while chunk := sock.recv(65536):
            received += chunk
    except TimeoutError:
        pytest.fail(f"the server held the connection {READ_TIMEOUT_S:.0f} s; got {received!r}")
    except ConnectionResetError:
        pass
    return received


def trickle_until_closed(sock: socket.socket, piece: bytes) -> bytes:
    """Send `piece` every 0.2 s (a slow client) until the server closes the connection."""
    sock.settimeout(0.2)
    received = b""
    give_up = time.monotonic() + READ_TIMEOUT_S
    while time.monotonic() < give_up:
        try:
            sock.sendall(piece)
            chunk = sock.recv(65536)
        except TimeoutError:
            continue
        except (BrokenPipeError, ConnectionResetError):
            return received
        if not chunk:
            return received
        received += chunk
    pytest.fail(f"the server held a trickling client {READ_TIMEOUT_S:.0f} s; got {received!r}")


@pytest.fixture
def server(tmp_path: Path) -> Iterator[str]:
    with running_server(make_settings(tmp_path)) as url:
        assert httpx.put(f"{url}/v1/tasks/cube", json={"prompt": "p"}).status_code == 200
        yield url


# ---- item 7: headers, bodies and idle connections have deadlines --------------------------


def test_an_idle_connection_is_closed(server: str) -> None:
    with raw_socket(server) as sock:
        assert read_until_closed(sock) == b""


def test_trickled_headers_are_cut_off(server: str) -> None:
    with raw_socket(server) as sock:
        sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
        assert trickle_until_closed(sock, b"X") == b""


def test_trickling_after_a_response_is_cut_off(server: str) -> None:
    with raw_socket(server) as sock:
        sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        received = trickle_until_closed(sock, b"G")
    assert received.startswith(b"HTTP/1.1 200")


def test_a_trickled_body_gets_408_and_the_connection_closes(server: str) -> None:
    with raw_socket(server) as sock:
        head = b"POST /v1/tasks/cube/infer HTTP/1.1\r\nHost: x\r\nContent-Length: 100000\r\n"
        sock.sendall(head + b"Content-Type: application/msgpack\r\n\r\n")
        received = trickle_until_closed(sock, b"\x00" * 100)
    assert received.startswith(b"HTTP/1.1 408"), received
    assert b"RICL_BODY_TIMEOUT_S" in received


def test_a_body_refused_unread_does_not_hold_the_connection(tmp_path: Path) -> None:
    settings = make_settings(tmp_path, api_keys="k", body_timeout_s=60)
    with running_server(settings) as url, raw_socket(url) as sock:
        head = b"PUT /v1/tasks/cube HTTP/1.1\r\nHost: x\r\nContent-Length: 104857600\r\n"
        sock.sendall(head + b"Content-Type: application/json\r\n\r\n")
        received = trickle_until_closed(sock, b" " * 1000)
    assert received.startswith(b"HTTP/1.1 401"), received


def test_connections_over_the_limit_get_503(tmp_path: Path) -> None:
    settings = make_settings(tmp_path, header_timeout_s=60, max_connections=2)
    with running_server(settings) as url, raw_socket(url), raw_socket(url):
        assert httpx.get(f"{url}/healthz", timeout=READ_TIMEOUT_S).status_code == 503


def ws_url(url: str, path: str = "/") -> str:
    return url.replace("http://", "ws://") + path


def test_websockets_over_the_limit_are_refused_at_the_handshake(tmp_path: Path) -> None:
    settings = make_settings(tmp_path, max_connections=2)
    with running_server(settings) as url:
        with connect(ws_url(url)) as first, connect(ws_url(url)) as second:
            first.recv(timeout=READ_TIMEOUT_S), second.recv(timeout=READ_TIMEOUT_S)
            with pytest.raises(InvalidStatus) as refused:
                connect(ws_url(url), open_timeout=READ_TIMEOUT_S)
            assert refused.value.response.status_code == 503
        with connect(ws_url(url)) as again:  # the count goes down when they close
            again.recv(timeout=READ_TIMEOUT_S)


def test_uvicorn_config_follows_the_settings() -> None:
    settings = Settings(max_message_bytes=64 * 2**20, max_connections=7)
    config = uvicorn_config(None, settings)
    assert config.ws_max_size == WS_FRAME_FACTOR * 64 * 2**20
    assert config.limit_concurrency == 7


# ---- item 8: a frame over the limit gets a text frame; the connection stays open ----------


def infer_once(ws: ClientConnection, obs: dict) -> dict:
    ws.send(packb(obs))
    reply = ws.recv(timeout=READ_TIMEOUT_S)
    assert isinstance(reply, bytes), reply
    return unpackb(reply)


def test_a_frame_over_the_limit_gets_a_text_frame_and_the_socket_stays_open(
    tmp_path: Path,
) -> None:
    limit = 64 * 2**10
    demo = make_demo(steps=6, size=32)
    with running_server(make_settings(tmp_path, max_message_bytes=limit)) as url:
        httpx.put(f"{url}/v1/tasks/cube", json={"prompt": "p"}).raise_for_status()
        httpx.post(f"{url}/v1/tasks/cube/demos", content=packb(demo), headers=MSGPACK)
        with connect(ws_url(url, "/infer?task=cube"), max_size=None) as ws:
            ws.recv(timeout=READ_TIMEOUT_S)  # metadata
            ws.send(b"\x00" * (limit + 1000))
            refusal = ws.recv(timeout=READ_TIMEOUT_S)
            assert isinstance(refusal, str) and str(limit) in refusal
            assert infer_once(ws, observation_from(demo, 2))["actions"].shape[1] == 8


def test_python_m_server_applies_the_deadlines_and_a_message_limit_over_16_mib(
    tmp_path: Path,
) -> None:
    limit = 24 * 2**20  # over uvicorn's default --ws-max-size of 16 MiB
    env = {
        "RICL_DATA_DIR": str(tmp_path / "data"),
        "RICL_POLICY": "retrieve-and-play",
        "RICL_ENCODER": TEST_ENCODER,
        "RICL_API_KEYS": "",
        "RICL_HEADER_TIMEOUT_S": "1",
        "RICL_MAX_MESSAGE_BYTES": str(limit),
    }
    log = tmp_path / "server.log"
    with server_process(env, log_path=log, entry_point=True) as (url, _):
        with raw_socket(url) as sock:
            assert read_until_closed(sock) == b""
        with connect(ws_url(url), max_size=None) as ws:
            ws.recv(timeout=READ_TIMEOUT_S)
            ws.send(b"\x00" * (17 * 2**20))  # under the limit: decoded, and refused as junk
            assert "msgpack" in ws.recv(timeout=READ_TIMEOUT_S)
            ws.send(b"\x00" * (limit + 1))  # over it: a text frame, the socket stays open
            assert str(limit) in ws.recv(timeout=READ_TIMEOUT_S)
            ws.send(b"\x00")
            assert isinstance(ws.recv(timeout=READ_TIMEOUT_S), str)
    assert "without `python -m server`" not in log.read_text()
