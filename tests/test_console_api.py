"""What the web console reads: demo frames and strips, the query log and its feed, /ui."""

from __future__ import annotations

import base64
import io
import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from conftest import TEST_ENCODER, make_demo, observation_from
from fastapi.testclient import TestClient
from PIL import Image
from starlette.testclient import WebSocketDenialResponse

from client.wire import packb, unpackb
from retrieval_store.frames import read_frames
from server.app import create_app
from server.images import media_type
from server.query_log import THUMBNAIL_SIDE, thumbnail
from server.routers import frames as frames_router
from server.routers.console import CONSOLE_FILES, UI_DIR
from server.settings import Settings

MSGPACK = {"content-type": "application/msgpack"}
PNG = {"accept": "image/png"}
TASK = "cube"
DEMO = "demo-000001"
STEPS = 12


def app_client(tmp_path: Path, **overrides: object) -> TestClient:
    settings = Settings(
        data_dir=tmp_path / "data", policy="retrieve-and-play", encoder=TEST_ENCODER, **overrides
    )
    return TestClient(create_app(settings))


def teach(client: TestClient, demo: dict[str, np.ndarray], task: str = TASK) -> None:
    assert client.put(f"/v1/tasks/{task}", json={"prompt": "pick"}).status_code == 200
    response = client.post(f"/v1/tasks/{task}/demos", content=packb(demo), headers=MSGPACK)
    assert response.status_code == 201, response.text


@pytest.fixture
def demo() -> dict[str, np.ndarray]:
    """Smooth gradients (JPEG keeps them close), different per camera and step."""
    demo = make_demo(steps=STEPS, size=48, seed=3)
    y, x = np.mgrid[0:48, 0:48]
    for camera, key in enumerate(("observation/top_image", "observation/side_image")):
        for step in range(STEPS):
            channels = (x * 4 + step * 10, y * 4, np.full_like(x, 60 + 120 * camera))
            demo[key][step] = np.stack(channels, axis=-1).clip(0, 255).astype(np.uint8)
    return demo


@pytest.fixture
def taught(client: TestClient, demo: dict[str, np.ndarray]) -> TestClient:
    teach(client, demo)
    return client


def pixels(content: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(content)).convert("RGB"))


def stored(client: TestClient, camera: str) -> np.ndarray:
    return client.app.state.ricl.store.demo_images(TASK, DEMO, camera)


def infer(client: TestClient, obs: dict) -> dict:
    response = client.post(f"/v1/tasks/{TASK}/infer", content=packb(obs), headers=MSGPACK)
    assert response.status_code == 200, response.text
    return unpackb(response.content)


# ---- frames ------------------------------------------------------------------------------


def test_a_frame_is_the_stored_frame_png_lossless_jpeg_by_default(taught: TestClient) -> None:
    response = taught.get(f"/v1/tasks/{TASK}/demos/{DEMO}/frames/5?camera=side", headers=PNG)
    assert response.status_code == 200 and response.headers["content-type"] == "image/png"
    np.testing.assert_array_equal(pixels(response.content), stored(taught, "side")[5])

    default = taught.get(f"/v1/tasks/{TASK}/demos/{DEMO}/frames/5")
    assert default.headers["content-type"] == "image/jpeg"
    jpeg = pixels(default.content).astype(int)
    error = {cam: np.abs(jpeg - stored(taught, cam)[5]).mean() for cam in ("top", "side")}
    assert error["top"] < 3 < error["side"]  # lossy, but the top camera's frame


def test_a_frame_is_bounded_by_size_and_never_enlarged(taught: TestClient) -> None:
    side = stored(taught, "top").shape[1]
    url = f"/v1/tasks/{TASK}/demos/{DEMO}/frames/0"
    assert pixels(taught.get(f"{url}?size=32", headers=PNG).content).shape == (32, 32, 3)
    assert pixels(taught.get(f"{url}?size=1000", headers=PNG).content).shape == (side, side, 3)
    assert taught.get(f"{url}?size=5000").status_code == 422


@pytest.mark.parametrize(
    ("path", "headers", "status", "says"),
    [
        (f"{DEMO}/frames/{STEPS}", {}, 404, "has 12 steps (0 to 11)"),
        (f"{DEMO}/frames/-1", {}, 422, "greater than or equal to 0"),
        (f"{DEMO}/frames/0?camera=left", {}, 422, "'top', 'side' or 'wrist'"),
        ("demo-000009/frames/0", {}, 404, "GET /v1/tasks/cube/demos lists"),
        (f"{DEMO}/frames/0", {"accept": "text/html"}, 406, "Accept: image/png"),
        (f"{DEMO}/strip?frames=0", {}, 422, "greater than or equal to 1"),
    ],
)
def test_bad_frame_requests_say_what_is_wrong(
    taught: TestClient, path: str, headers: dict, status: int, says: str
) -> None:
    response = taught.get(f"/v1/tasks/{TASK}/demos/{path}", headers=headers)
    assert response.status_code == status, response.text
    assert says in str(response.json()["detail"])


def test_an_unknown_task_is_404(client: TestClient) -> None:
    response = client.get(f"/v1/tasks/nope/demos/{DEMO}/frames/0")
    assert response.status_code == 404 and "PUT /v1/tasks/nope" in response.json()["detail"]


def test_frames_are_cached_and_revalidated_by_etag(
    taught: TestClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    reads = []

    def counting(*args: object) -> list[np.ndarray]:
        reads.append(args)
        return read_frames(*args)  # type: ignore[arg-type]

    monkeypatch.setattr(frames_router, "read_frames", counting)
    url = f"/v1/tasks/{TASK}/demos/{DEMO}/frames/3"
    first = taught.get(url)
    second = taught.get(url)
    assert first.content == second.content and len(reads) == 1
    assert first.headers["etag"] == second.headers["etag"]
    assert first.headers["cache-control"] == "private, no-cache"
    again = taught.get(url, headers={"if-none-match": first.headers["etag"]})
    assert again.status_code == 304 and again.content == b""
    png = taught.get(url, headers=PNG)  # another format is another entry
    assert png.headers["etag"] != first.headers["etag"] and len(reads) == 2


def test_a_deleted_demo_has_no_frames(taught: TestClient) -> None:
    url = f"/v1/tasks/{TASK}/demos/{DEMO}/frames/0"
    assert taught.get(url).status_code == 200
    assert taught.delete(f"/v1/tasks/{TASK}/demos/{DEMO}").status_code == 200
    assert taught.get(url).status_code == 404


def test_a_strip_is_evenly_spaced_frames_side_by_side(taught: TestClient) -> None:
    frames = stored(taught, "wrist")
    side = frames.shape[1]
    url = f"/v1/tasks/{TASK}/demos/{DEMO}/strip?camera=wrist&frames=4&height={side}"
    response = taught.get(url, headers=PNG)
    assert response.status_code == 200
    assert response.headers["x-steps"] == "0,4,7,11"
    np.testing.assert_array_equal(
        pixels(response.content), np.concatenate([frames[s] for s in (0, 4, 7, 11)], axis=1)
    )
    small = pixels(taught.get(url.replace(f"height={side}", "height=16"), headers=PNG).content)
    assert small.shape == (16, 64, 3)
    short = taught.get(f"/v1/tasks/{TASK}/demos/{DEMO}/strip?frames=32")
    assert short.headers["x-steps"] == ",".join(map(str, range(STEPS)))


def test_read_frames_matches_the_whole_array_in_any_order(tmp_path: Path) -> None:
    images = np.random.default_rng(0).integers(0, 255, (9, 5, 7, 3), dtype=np.uint8)
    path = tmp_path / "demo.npz"
    np.savez_compressed(path, top_image=images)
    got = read_frames(path, "top_image", [8, 0, 3, 3])
    for step, frame in zip([8, 0, 3, 3], got, strict=True):
        np.testing.assert_array_equal(frame, images[step])
    with pytest.raises(IndexError):
        read_frames(path, "top_image", [9])


@pytest.mark.parametrize(
    ("accept", "expected"),
    [
        (None, "image/jpeg"),
        ("image/png", "image/png"),
        ("image/png, */*", "image/png"),
        ("image/*", "image/jpeg"),
        ("image/jpeg;q=0.5, image/png;q=0.9", "image/png"),
        ("text/html, image/*;q=0.8", "image/jpeg"),
        ("image/avif,image/webp,image/apng,image/svg+xml,image/*,*/*;q=0.8", "image/jpeg"),
    ],
)
def test_media_type_follows_accept(accept: str | None, expected: str) -> None:
    assert media_type(accept) == expected


@pytest.mark.parametrize("accept", ["text/html", "image/png;q=0, image/jpeg;q=0", "image/gif"])
def test_media_type_refuses_what_it_cannot_serve(accept: str) -> None:
    with pytest.raises(Exception, match="neither image/jpeg nor image/png"):
        media_type(accept)


# ---- the query log -----------------------------------------------------------------------


def test_every_transport_is_logged_with_neighbours_timing_and_image(
    taught: TestClient, demo: dict[str, np.ndarray]
) -> None:
    http_reply = infer(taught, observation_from(demo, 2))
    with taught.websocket_connect(f"/infer?task={TASK}") as ws:
        ws.receive_bytes()  # metadata
        ws.send_bytes(packb(observation_from(demo, 9)))
        ws_reply = unpackb(ws.receive_bytes())
    log = taught.get(f"/v1/tasks/{TASK}/queries").json()
    assert log["enabled"] and log["capacity"] == 50
    http_entry, ws_entry = log["queries"]
    assert (http_entry["transport"], ws_entry["transport"]) == ("http", "websocket")
    assert http_entry["neighbours"] == http_reply["neighbours"]
    assert ws_entry["neighbours"] == ws_reply["neighbours"]
    assert ws_entry["neighbours"][0]["step"] == 9  # the stored twin of the query
    assert http_entry["server_timing"] == http_reply["server_timing"]
    assert http_entry["policy"] == "retrieve-and-play" and ws_entry["query_id"] > 1

    image = taught.get(ws_entry["top_image"], headers=PNG)
    assert image.status_code == 200
    np.testing.assert_array_equal(pixels(image.content), demo["observation/top_image"][9])


def test_the_log_keeps_the_last_n_and_reads_after_an_id(
    tmp_path: Path, demo: dict[str, np.ndarray]
) -> None:
    with app_client(tmp_path, query_log=3) as client:
        teach(client, demo)
        for step in range(5):
            infer(client, observation_from(demo, step))
        entries = client.get(f"/v1/tasks/{TASK}/queries").json()["queries"]
        assert [e["neighbours"][0]["step"] for e in entries] == [2, 3, 4]
        ids = [e["query_id"] for e in entries]
        after = client.get(f"/v1/tasks/{TASK}/queries?after={ids[0]}").json()["queries"]
        assert [e["query_id"] for e in after] == ids[1:]
        newest = client.get(f"/v1/tasks/{TASK}/queries?limit=1").json()["queries"]
        assert [e["query_id"] for e in newest] == ids[-1:]
        gone = client.get(f"/v1/tasks/{TASK}/queries/1/top")
        assert gone.status_code == 404 and "RICL_QUERY_LOG" in gone.json()["detail"]


def test_a_log_of_zero_is_off(tmp_path: Path, demo: dict[str, np.ndarray]) -> None:
    with app_client(tmp_path, query_log=0) as client:
        teach(client, demo)
        infer(client, observation_from(demo, 1))
        log = client.get(f"/v1/tasks/{TASK}/queries").json()
        assert log["enabled"] is False and log["queries"] == []


def test_a_task_created_again_starts_with_an_empty_log(
    taught: TestClient, demo: dict[str, np.ndarray]
) -> None:
    infer(taught, observation_from(demo, 1))
    assert len(taught.get(f"/v1/tasks/{TASK}/queries").json()["queries"]) == 1
    assert taught.delete(f"/v1/tasks/{TASK}").status_code == 200
    assert taught.get(f"/v1/tasks/{TASK}/queries").status_code == 404
    teach(taught, demo)
    assert taught.get(f"/v1/tasks/{TASK}/queries").json()["queries"] == []


def test_a_thumbnail_fits_the_bound_by_striding() -> None:
    image = np.arange(300 * 1000 * 3, dtype=np.uint32).astype(np.uint8).reshape(300, 1000, 3)
    small = thumbnail(image)  # channels first
    assert max(small.shape[1:]) <= THUMBNAIL_SIDE and small.shape == (3, 38, 125)
    np.testing.assert_array_equal(small.transpose(1, 2, 0), image[::8, ::8])
    assert thumbnail(image[:40, :40]).shape == (3, 40, 40)


def test_the_weight_and_token_statistics_are_logged_as_numbers(
    taught: TestClient, demo: dict[str, np.ndarray]
) -> None:
    """A policy's info may hold numpy scalars; the log's JSON holds plain numbers."""
    policy = taught.app.state.ricl.policy
    replay = policy.infer_batch

    def with_info(queries: list, neighbours: list) -> list:
        results = replay(queries, neighbours)
        for result in results:
            result.info = {
                "interpolation_weight": np.float32(0.25),
                "action_tokens": np.int64(34),
                "decode_ok": np.bool_(True),
                "policy_internal": "not for the log",
            }
        return results

    policy.infer_batch = with_info
    infer(taught, observation_from(demo, 4))
    entry = taught.get(f"/v1/tasks/{TASK}/queries").json()["queries"][0]
    assert entry["interpolation_weight"] == 0.25 and entry["action_tokens"] == 34
    assert entry["decode_ok"] is True and "policy_internal" not in entry


def test_the_server_view_finds_batching_and_the_queue_in_the_api(
    client: TestClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    info = client.get("/v1/info").json()
    assert info["batching"]["max_batch"] == 8 and info["query_log"] == 50
    batcher = client.app.state.ricl.engine.batcher
    monkeypatch.setattr(batcher, "queued", lambda: 3)
    text = client.get("/metrics").text
    assert "ricl_queue_depth 3.0" in text and "ricl_batches_running 0.0" in text


# ---- the feed ----------------------------------------------------------------------------


def test_the_feed_sends_the_log_then_each_new_query(
    taught: TestClient, demo: dict[str, np.ndarray]
) -> None:
    infer(taught, observation_from(demo, 1))
    with taught.websocket_connect(f"/v1/tasks/{TASK}/queries/feed") as feed:
        first = feed.receive_json()["queries"]
        assert [e["neighbours"][0]["step"] for e in first] == [1]
        infer(taught, observation_from(demo, 6))
        second = feed.receive_json()["queries"]
        assert [e["neighbours"][0]["step"] for e in second] == [6]
        assert second[0]["query_id"] > first[0]["query_id"]
    with taught.websocket_connect(
        f"/v1/tasks/{TASK}/queries/feed?after={first[0]['query_id']}"
    ) as feed:
        assert [e["query_id"] for e in feed.receive_json()["queries"]] == [second[0]["query_id"]]


def denial(client: TestClient, url: str, **kwargs: object) -> WebSocketDenialResponse:
    """The refusal of a websocket handshake (fails if the handshake is accepted)."""
    with pytest.raises(WebSocketDenialResponse) as refused, client.websocket_connect(url, **kwargs):
        pass
    return refused.value


def test_the_feed_refuses_an_unknown_task(client: TestClient) -> None:
    assert denial(client, "/v1/tasks/nope/queries/feed").status_code == 404


@pytest.fixture
def secured(tmp_path: Path, demo: dict[str, np.ndarray]) -> Iterator[TestClient]:
    with app_client(tmp_path, api_keys="k1,s3cr3t/+key") as client:
        headers = {"authorization": "Api-Key k1"}
        client.headers.update(headers)
        teach(client, demo)
        client.headers.clear()
        yield client


def key_protocol(key: str) -> str:
    return "ricl.api-key." + base64.urlsafe_b64encode(key.encode()).decode().rstrip("=")


def test_the_feed_takes_the_key_as_a_subprotocol(secured: TestClient) -> None:
    url = f"/v1/tasks/{TASK}/queries/feed"
    with secured.websocket_connect(
        url, subprotocols=["ricl.console", key_protocol("s3cr3t/+key")]
    ) as feed:
        assert feed.accepted_subprotocol == "ricl.console"
    with secured.websocket_connect(url, headers={"authorization": "Api-Key k1"}):
        pass
    for protocols in (["ricl.console", key_protocol("wrong")], ["ricl.api-key.%%%"], []):
        assert denial(secured, url, subprotocols=protocols).status_code == 401


# ---- /ui -----------------------------------------------------------------------------------


def test_the_console_is_served_with_a_policy_that_keeps_it_on_this_server(
    client: TestClient,
) -> None:
    page = client.get("/ui")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    assert "default-src 'self'" in page.headers["content-security-policy"]
    assert client.get("/ui/").text == page.text
    for asset in re.findall(r'(?:src|href)="(/ui/[^"]+)"', page.text):
        assert client.get(asset).status_code == 200, asset
    assert client.get("/ui/secret.txt").status_code == 404
    assert client.get("/ui/../server/settings.py").status_code in (400, 404)


def test_the_console_loads_nothing_from_elsewhere() -> None:
    """Offline: no URL of another host in any console file (the CSP enforces it too)."""
    for name in CONSOLE_FILES:
        text = (UI_DIR / name).read_text()
        assert not re.search(r"(https?:)?//[a-z0-9.-]+\.[a-z]{2,}", text, re.I), name
