"""Tasks and demos over ricl-serve's gRPC face (ricl.v1.Tasks), as ``RestClient`` does them
over REST.

    tasks = GrpcTasks("grpc://127.0.0.1:50051")
    tasks.put_task("stack-cubes", "stack the red cube on the blue cube")
    tasks.upload_demo("stack-cubes", demo)    # a dict of arrays, streamed in step batches

A demo is checked here first (client.contract, with the limits the server reports), then
streamed as a header and step batches of at most ``batch_bytes`` each, with an idempotency
key: a retry after a lost answer gets back the demo the first try stored. Results are the
REST API's dicts; a refusal raises ``GrpcServerError``, no server ``ServerUnreachable``.
"""

from __future__ import annotations

import uuid
from collections.abc import Iterator, Mapping
from typing import Any

import grpc
import numpy as np

from client import protowire, schema
from client.contract import DemoLimits, validate_demo
from client.grpc_policy import auth_metadata, channel_options, grpc_target, info_dict, server_error
from client.rpc import ricl_pb2 as pb
from client.rpc import ricl_pb2_grpc

BATCH_BYTES = 4 * 2**20  # step batches of at most this much array data
UPLOAD_RETRIES = 2  # tries after the first, for an upload whose answer never came


def step_batches(demo: Mapping[str, np.ndarray], batch_bytes: int) -> Iterator[pb.DemoUpload]:
    """The demo's steps in batches whose arrays hold at most ``batch_bytes`` (one step at
    least)."""
    steps = len(demo[schema.ACTIONS])
    per_step = sum(np.asarray(demo[key])[:1].nbytes for key in schema.DEMO_KEYS)
    size = max(1, batch_bytes // max(1, per_step))
    for start in range(0, steps, size):
        yield protowire.demo_steps(demo, start, min(steps, start + size))


def demo_header(task_id: str, demo: Mapping[str, np.ndarray], key: str = "") -> pb.DemoUpload:
    steps = len(demo[schema.ACTIONS])
    return pb.DemoUpload(header=pb.DemoHeader(task_id=task_id, idempotency_key=key, steps=steps))


class GrpcTasks:
    def __init__(
        self,
        url: str = "grpc://127.0.0.1:50051",
        api_key: str | None = None,
        timeout_s: float = 120,
    ) -> None:
        self.url = url
        self.timeout_s = timeout_s
        self._metadata = auth_metadata(api_key)
        self._channel = grpc.insecure_channel(grpc_target(url), options=channel_options())
        self._tasks = ricl_pb2_grpc.TasksStub(self._channel)
        self._policy = ricl_pb2_grpc.PolicyStub(self._channel)
        self._limits: DemoLimits | None = None
        self._max_message_bytes = 0

    def close(self) -> None:
        self._channel.close()

    def __enter__(self) -> GrpcTasks:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def _call(self, method: Any, request: Any, what: str) -> Any:
        try:
            return method(request, timeout=self.timeout_s, metadata=self._metadata)
        except grpc.RpcError as exc:
            raise server_error(exc, f"{what} at {self.url}") from exc

    def info(self) -> dict[str, Any]:
        return info_dict(self._call(self._policy.Info, pb.InfoRequest(), "info"))

    def put_task(self, task_id: str, prompt: str, description: str | None = None) -> dict:
        request = pb.PutTaskRequest(task_id=task_id, prompt=prompt, description=description or "")
        return protowire.message_dict(
            self._call(self._tasks.PutTask, request, f"creating task {task_id!r}")
        )

    def get_task(self, task_id: str) -> dict[str, Any]:
        return protowire.message_dict(
            self._call(self._tasks.GetTask, pb.TaskRef(task_id=task_id), "task")
        )

    def list_tasks(self) -> list[dict[str, Any]]:
        listed = self._call(self._tasks.ListTasks, pb.ListTasksRequest(), "listing tasks")
        return [protowire.message_dict(task) for task in listed.tasks]

    def delete_task(self, task_id: str) -> None:
        self._call(self._tasks.DeleteTask, pb.TaskRef(task_id=task_id), f"deleting {task_id!r}")

    def list_demos(self, task_id: str) -> list[dict[str, Any]]:
        listed = self._call(self._tasks.ListDemos, pb.TaskRef(task_id=task_id), "listing demos")
        return [protowire.message_dict(demo) for demo in listed.demos]

    def delete_demo(self, task_id: str, demo_id: str) -> None:
        request = pb.DemoRef(task_id=task_id, demo_id=demo_id)
        self._call(self._tasks.DeleteDemo, request, f"deleting {demo_id!r}")

    def upload_demo(
        self,
        task_id: str,
        demo: Mapping[str, np.ndarray],
        idempotency_key: str | None = None,
        batch_bytes: int = BATCH_BYTES,
    ) -> dict[str, Any]:
        """Stream one demo; returns once the server has stored it (``demo_id``, ``steps``)."""
        validate_demo(demo, self._demo_limits())
        batch_bytes = min(batch_bytes, self._max_message_bytes // 2)  # room for the framing
        key = idempotency_key or uuid.uuid4().hex
        header = demo_header(task_id, demo, key)
        tries = 0
        while True:
            messages = iter([header, *step_batches(demo, batch_bytes)])
            try:
                stored = self._tasks.UploadDemo(
                    messages, timeout=self.timeout_s, metadata=self._metadata
                )
                return protowire.message_dict(stored)
            except grpc.RpcError as exc:
                tries += 1
                if exc.code() is not grpc.StatusCode.UNAVAILABLE or tries > UPLOAD_RETRIES:
                    raise server_error(exc, f"uploading a demo to {task_id!r}") from exc

    def _demo_limits(self) -> DemoLimits:
        if self._limits is None:
            limits = self.info()["limits"]
            self._limits = DemoLimits(limits["max_demo_steps"], limits["max_image_side"])
            self._max_message_bytes = limits["max_message_bytes"]
        return self._limits
