"""REST client for ricl-serve: tasks, demo upload, one-off inference (over httpx).

    rest = RestClient("http://127.0.0.1:8000", api_key=None)
    rest.put_task("stack-cubes", prompt="stack the red cube on the blue cube")
    rest.upload_demos("stack-cubes", demo_paths("demos/stack-cubes"))

Every non-2xx answer raises ``ServerError`` carrying the server's ``detail`` and the
HTTP status; a server that cannot be reached raises ``ServerUnreachable``.
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import httpx
from tqdm import tqdm

from client import wire
from client.demos import DemoFormatError, check_task_id, load_demo, validate_demo
from client.errors import ServerError, ServerUnreachable
from client.schema import TASK_ID_PATTERN

MSGPACK = "application/msgpack"
NPZ = "application/x-npz"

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
    ) -> None:
        self.base_url = base_url.rstrip("/")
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

        The demo is validated here first, so shape mistakes fail before any upload.
        Returns the server's answer (``demo_id``, ``steps``, ...).
        """
        if isinstance(demo, str | os.PathLike):
            path = Path(demo)
            load_demo(path)  # raises DemoFormatError naming what is wrong
            content, content_type = path.read_bytes(), NPZ
        else:
            content, content_type = wire.packb(validate_demo(demo)), MSGPACK
        response = self._request(
            "POST",
            f"{_task_path(task_id)}/demos",
            content=content,
            headers={"Content-Type": content_type},
        )
        return response.json()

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
                f"{method} {self.base_url}{path} timed out ({exc}); raise timeout_s for big demos"
            ) from exc
        except httpx.TransportError as exc:
            raise ServerUnreachable(
                f"cannot reach the server at {self.base_url} ({exc}); is it running? "
                "Set the address with --server or RICL_SERVER"
            ) from exc
        if response.is_error:
            raise ServerError(_detail(response), response.status_code, context=f"{method} {path}")
        return response


def _task_path(task_id: str) -> str:
    return f"/v1/tasks/{check_task_id(task_id)}"


def check_demo_id(demo_id: str) -> str:
    """Demo ids (`demo-000001`, assigned by the server) use the task ids' alphabet, so a
    valid one is one plain URL segment: never '..', which would address the task itself."""
    if not isinstance(demo_id, str) or not re.fullmatch(TASK_ID_PATTERN, demo_id):
        raise DemoFormatError(
            f"demo id {demo_id!r} is not valid: demo ids look like 'demo-000001' "
            "(list them with `ricl demos TASK`)"
        )
    return demo_id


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
