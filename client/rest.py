"""REST client for ricl-serve: tasks, demo upload, one-off inference (over httpx).

    rest = RestClient("http://127.0.0.1:8000", api_key=None)
    rest.put_task("stack-cubes", prompt="stack the red cube on the blue cube")
    rest.upload_demos("stack-cubes", demo_paths("demos/stack-cubes"))

Demos are checked here before they go up, against the limits the server reports in
``GET /v1/info`` (read once per client), so an operator's raised or lowered
RICL_MAX_DEMO_STEPS / RICL_MAX_IMAGE_SIDE holds on the client too.

Every non-2xx answer raises ``ServerError`` carrying the server's ``detail`` and the
HTTP status; a server that cannot be reached raises ``ServerUnreachable``.
"""

from __future__ import annotations

import os
import time
import uuid
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import httpx
from tqdm import tqdm

from client import wire
from client.contract import DEFAULT_LIMITS, DemoLimits
from client.demos import DemoFormatError, _load_npz, check_task_id, validate_demo
from client.errors import ServerError, ServerUnreachable
from client.schema import is_demo_id

MSGPACK = "application/msgpack"
NPZ = "application/x-npz"
IDEMPOTENCY_KEY = "Idempotency-Key"
UPLOAD_RETRIES = 3  # tries after the first, for an upload whose answer never came
RETRY_DELAY_S = 1.0  # the first back-off; doubled each try, or the server's Retry-After
MAX_RETRY_DELAY_S = 30.0

DemoSource = Mapping[str, Any] | str | os.PathLike


class RestClient:
    """Thin typed wrapper over the ``/v1`` REST API; use as a context manager or ``close()``."""

    def __init__(
        self,
        base_url: str = "http://127.0.0.1:8000",
        api_key: str | None = None,
        timeout_s: float = 60,
        *,
        transport: httpx.BaseTransport | None = None,
        upload_retries: int = UPLOAD_RETRIES,
        sleep: Callable[[float], None] = time.sleep,
        demo_limits: DemoLimits | None = None,
    ) -> None:
        """``demo_limits``: check demos against these instead of asking the server."""
        self.base_url = base_url.rstrip("/")
        self.upload_retries = upload_retries
        self._sleep = sleep
        self._demo_limits = demo_limits
        headers = {"Authorization": f"Api-Key {api_key}"} if api_key else {}
        self._http = httpx.Client(
            base_url=self.base_url, headers=headers, timeout=timeout_s, transport=transport
        )

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> RestClient:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    # -- server ---------------------------------------------------------------------------

    def healthz(self) -> bool:
        """True when ``GET /healthz`` answers 200."""
        self._request("GET", "/healthz")
        return True

    def info(self) -> dict[str, Any]:
        return self._request("GET", "/v1/info").json()

    def demo_limits(self) -> DemoLimits:
        """The server's demo limits (``limits`` of ``GET /v1/info``), read once and cached;
        the defaults for each the server does not report (no /v1/info: 404, or no such key).
        """
        if self._demo_limits is None:
            try:
                reported = self.info().get("limits")
            except ServerError as exc:
                if exc.status != 404:
                    raise
                reported = None
            self._demo_limits = limits_from_info(reported)
        return self._demo_limits

    # -- tasks ----------------------------------------------------------------------------

    def put_task(self, task_id: str, prompt: str, description: str | None = None) -> dict:
        """Create a task or update its prompt/description."""
        body: dict[str, Any] = {"prompt": prompt}
        if description is not None:
            body["description"] = description
        return self._request("PUT", _task_path(task_id), json=body).json()

    def get_task(self, task_id: str) -> dict[str, Any]:
        return self._request("GET", _task_path(task_id)).json()

    def find_task(self, task_id: str) -> dict[str, Any] | None:
        """The task, or None when the server has no such task (404)."""
        try:
            return self.get_task(task_id)
        except ServerError as exc:
            if exc.status == 404:
                return None
            raise

    def list_tasks(self) -> list[dict[str, Any]]:
        return self._request("GET", "/v1/tasks").json()["tasks"]

    def delete_task(self, task_id: str) -> None:
        self._request("DELETE", _task_path(task_id))

    # -- demos ----------------------------------------------------------------------------

    def upload_demo(self, task_id: str, demo: DemoSource) -> dict[str, Any]:
        """Add one demo: a dict of arrays (sent as msgpack) or a path to a ``.npz`` (sent as is).

        The demo is validated here first (the server's own check, against the server's
        limits: see ``demo_limits``), so mistakes fail before any upload. The upload carries
        a fresh Idempotency-Key, reused when the answer is lost (connection dropped,
        timeout) or the server is busy (503): the retry gets the demo the first try stored,
        never a second copy. Returns the server's answer (``demo_id``, ``steps``, ...).
        """
        limits = self.demo_limits()
        if isinstance(demo, str | os.PathLike):
            path = Path(demo)
            validate_demo(_load_npz(path), str(path), limits)  # DemoFormatError: what is wrong
            content, content_type = path.read_bytes(), NPZ
        else:
            content, content_type = wire.packb(validate_demo(demo, limits=limits)), MSGPACK
        headers = {"Content-Type": content_type, IDEMPOTENCY_KEY: uuid.uuid4().hex}
        path = f"{_task_path(task_id)}/demos"
        for attempt in range(self.upload_retries + 1):
            try:
                return self._request("POST", path, content=content, headers=headers).json()
            except (ServerUnreachable, ServerError) as exc:
                delay = _retry_delay(exc, attempt)
                if delay is None or attempt == self.upload_retries:
                    raise
                self._sleep(delay)
        raise AssertionError("unreachable: the last try returns or raises")

    def upload_demos(
        self, task_id: str, demos: Iterable[DemoSource], progress: bool = True
    ) -> list[dict[str, Any]]:
        """Upload demos one by one (with a tqdm bar); stop at the first failure.

        A failure's exception gets a note saying which demo failed and how many
        went up before it (those stay on the server).
        """
        total = len(demos) if hasattr(demos, "__len__") else None
        results: list[dict[str, Any]] = []
        bar = tqdm(demos, total=total, desc=f"upload {task_id}", unit="demo", disable=not progress)
        with bar:
            for index, demo in enumerate(bar):
                try:
                    results.append(self.upload_demo(task_id, demo))
                except Exception as exc:
                    label = f" ({demo})" if isinstance(demo, str | os.PathLike) else ""
                    exc.add_note(
                        f"while uploading demo {index}{label} to task {task_id!r}; "
                        f"{len(results)} demo(s) were uploaded before it"
                    )
                    raise
        return results

    def list_demos(self, task_id: str) -> list[dict[str, Any]]:
        return self._request("GET", f"{_task_path(task_id)}/demos").json()["demos"]

    def delete_demo(self, task_id: str, demo_id: str) -> None:
        self._request("DELETE", f"{_task_path(task_id)}/demos/{check_demo_id(demo_id)}")

    # -- inference ------------------------------------------------------------------------

    def infer(self, task_id: str, obs: Mapping[str, Any]) -> dict[str, Any]:
        """One inference over plain HTTP (msgpack in and out): slower than the websocket."""
        response = self._request(
            "POST",
            f"{_task_path(task_id)}/infer",
            content=wire.packb(dict(obs)),
            headers={"Content-Type": MSGPACK, "Accept": MSGPACK},
        )
        return wire.unpackb(response.content)

    # -- plumbing -------------------------------------------------------------------------

    def _request(self, method: str, path: str, **kwargs: Any) -> httpx.Response:
        try:
            response = self._http.request(method, path, **kwargs)
        except httpx.TimeoutException as exc:
            raise ServerUnreachable(
                f"{method} {self.base_url}{path} timed out ({exc}); raise timeout_s for big demos",
                connected=not isinstance(exc, httpx.ConnectTimeout),
            ) from exc
        except httpx.TransportError as exc:
            raise ServerUnreachable(
                f"cannot reach the server at {self.base_url} ({exc}); is it running? "
                "Set the address with --server or RICL_SERVER",
                connected=not isinstance(exc, httpx.ConnectError),
            ) from exc
        if response.is_error:
            raise ServerError(
                _detail(response),
                response.status_code,
                context=f"{method} {path}",
                retry_after=response.headers.get("Retry-After"),
            )
        return response


def limits_from_info(reported: object) -> DemoLimits:
    """DemoLimits from /v1/info's ``limits`` map; a limit it lacks keeps its default."""
    reported = reported if isinstance(reported, Mapping) else {}
    return DemoLimits(
        max_steps=_positive_int(reported.get("max_demo_steps"), DEFAULT_LIMITS.max_steps),
        max_image_side=_positive_int(reported.get("max_image_side"), DEFAULT_LIMITS.max_image_side),
    )


def _positive_int(value: object, default: int) -> int:
    if isinstance(value, int) and not isinstance(value, bool) and value > 0:
        return value
    return default


def _task_path(task_id: str) -> str:
    return f"/v1/tasks/{check_task_id(task_id)}"


def check_demo_id(demo_id: str) -> str:
    """Demo ids (`demo-000001`, assigned by the server) use the task ids' alphabet, so a
    valid one is one plain URL segment: never '..', which would address the task itself."""
    if not is_demo_id(demo_id):
        raise DemoFormatError(
            f"demo id {demo_id!r} is not valid: demo ids look like 'demo-000001' "
            "(list them with `ricl demos TASK`)"
        )
    return demo_id


def _retry_delay(exc: ServerUnreachable | ServerError, attempt: int) -> float | None:
    """Seconds to wait before retrying an upload, or None when a retry cannot help."""
    backoff = min(RETRY_DELAY_S * 2**attempt, MAX_RETRY_DELAY_S)
    if isinstance(exc, ServerUnreachable):
        return backoff if exc.connected else None  # refused: nothing was sent
    if exc.status != 503:
        return None
    try:
        return min(float(exc.retry_after or backoff), MAX_RETRY_DELAY_S)
    except ValueError:
        return backoff


def _detail(response: httpx.Response) -> str:
    """The server's ``detail`` (FastAPI validation lists flattened), else the body text."""
    try:
        detail = response.json().get("detail")
    except (ValueError, AttributeError):
        detail = None
    if isinstance(detail, list):  # FastAPI's request validation errors
        detail = "; ".join(
            f"{'.'.join(str(part) for part in item.get('loc', []))}: {item.get('msg')}"
            if isinstance(item, dict)
            else str(item)
            for item in detail
        )
    if detail is None:
        detail = response.text.strip() or response.reason_phrase
    return str(detail)
