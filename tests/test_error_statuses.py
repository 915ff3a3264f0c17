"""Store errors reach the client with their own status wherever they are raised: a
resource shortage is 503 with Retry-After (retry later), an idempotency conflict 409."""

from __future__ import annotations

from typing import Any

import pytest
from fastapi.testclient import TestClient

from retrieval_store.store import IdempotencyConflict, StoreUnavailable
from server.settings import Settings
from server.state import build_state


def _raise(exc: Exception) -> Any:
    def fail(*args: object, **kwargs: object) -> None:
        raise exc

    return fail


@pytest.mark.parametrize(
    ("method", "path", "store_method"),
    [
        ("PUT", "/v1/tasks/t", "put_task"),
        ("DELETE", "/v1/tasks/t", "delete_task"),
        ("DELETE", "/v1/tasks/t/demos/demo-000001", "delete_demo"),
    ],
)
@pytest.mark.parametrize(
    ("error", "status"),
    [
        (StoreUnavailable("writing failed: No space left on device; free disk space"), 503),
        (IdempotencyConflict("Idempotency-Key 'k' was used for a different upload"), 409),
    ],
)
def test_store_errors_map_to_their_status(
    client: TestClient,
    monkeypatch: pytest.MonkeyPatch,
    method: str,
    path: str,
    store_method: str,
    error: Exception,
    status: int,
) -> None:
    assert client.put("/v1/tasks/t", json={"prompt": "p"}).status_code == 200
    store = client.app.state.ricl.store  # type: ignore[attr-defined]
    monkeypatch.setattr(store, store_method, _raise(error))
    kwargs = {"json": {"prompt": "q"}} if method == "PUT" else {}
    response = client.request(method, path, **kwargs)
    assert response.status_code == status, response.text
    assert response.json()["detail"] == str(error)
    if status == 503:
        assert response.headers["retry-after"].isdigit()


def test_concurrent_uploads_come_from_the_settings(
    settings: Settings, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("RICL_MAX_CONCURRENT_UPLOADS", "3")
    from_env = Settings(
        data_dir=settings.data_dir, policy=settings.policy, encoder=settings.encoder
    )
    assert from_env.max_concurrent_uploads == 3
    state = build_state(from_env)
    try:
        assert [state.upload_slots.acquire(blocking=False) for _ in range(4)] == [
            True,
            True,
            True,
            False,
        ]
        assert state.info()["limits"]["max_concurrent_uploads"] == 3
    finally:
        state.close()
    with pytest.raises(ValueError, match="max_concurrent_uploads"):
        Settings(max_concurrent_uploads=0)
