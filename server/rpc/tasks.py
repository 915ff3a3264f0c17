"""ricl.v1.Tasks: tasks and demos over the REST API's store, checks and upload path.

UploadDemo reads a header, then step batches (each at most RICL_MAX_MESSAGE_BYTES, all of
them at most RICL_MAX_DEMO_BYTES, within RICL_BODY_TIMEOUT_S), and stores the demo through
``store_upload`` as POST /v1/tasks/{task_id}/demos does: the reply comes only once the demo
is durable, and a stream that breaks before its end stores nothing.
"""

from __future__ import annotations

import asyncio
import hashlib
from collections.abc import AsyncIterator
from typing import Any

import grpc
import numpy as np
from pydantic import ValidationError

from client import protowire, schema
from client.rpc import ricl_pb2 as pb
from client.rpc import ricl_pb2_grpc
from retrieval_store.demo import Demo, DemoError
from retrieval_store.store import StoredDemo, TaskBuffer, validate_task_id
from server.batching import ServerBusy
from server.demo_upload import (
    UploadIdentity,
    idempotency_key_problem,
    store_upload,
    uploads_busy_message,
    validate_payload,
)
from server.errors import RETRY_AFTER_S
from server.routers.tasks import TaskSpec, task_json
from server.rpc.status import InvalidArgument, TooLarge, TooSlow, answered
from server.state import ServerState

HEADER_FIRST = "send a DemoHeader first, then the demo's steps as DemoSteps messages"


def task_message(buffer: TaskBuffer) -> pb.Task:
    described = task_json(buffer)
    return pb.Task(**{**described, "index": pb.IndexInfo(**described["index"])})


def _spec(request: pb.PutTaskRequest) -> TaskSpec:
    try:
        return TaskSpec(prompt=request.prompt, description=request.description)
    except ValidationError as exc:
        problems = "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors())
        raise InvalidArgument(problems) from None


class TasksService(ricl_pb2_grpc.TasksServicer):
    def __init__(self, state: ServerState) -> None:
        self.state = state

    def _answered(self, context: grpc.aio.ServicerContext, method: str, work: Any) -> Any:
        return answered(context, self.state.metrics, method, work)

    # -- tasks ----------------------------------------------------------------------------

    async def PutTask(self, request: pb.PutTaskRequest, context: grpc.aio.ServicerContext) -> Any:
        return await self._answered(context, "PutTask", self._put_task(request))

    async def _put_task(self, request: pb.PutTaskRequest) -> pb.Task:
        validate_task_id(request.task_id)
        spec = _spec(request)
        store = self.state.store
        buffer = await asyncio.to_thread(
            store.put_task, request.task_id, spec.prompt, spec.description
        )
        self.state.refresh_gauges()
        return task_message(buffer)

    async def GetTask(self, request: pb.TaskRef, context: grpc.aio.ServicerContext) -> Any:
        return await self._answered(context, "GetTask", self._get_task(request.task_id))

    async def _get_task(self, task_id: str) -> pb.Task:
        return task_message(self.state.store.get(task_id))

    async def ListTasks(
        self, request: pb.ListTasksRequest, context: grpc.aio.ServicerContext
    ) -> Any:
        return pb.TaskList(tasks=[task_message(b) for b in self.state.store.buffers()])

    async def DeleteTask(self, request: pb.TaskRef, context: grpc.aio.ServicerContext) -> Any:
        return await self._answered(context, "DeleteTask", self._delete_task(request.task_id))

    async def _delete_task(self, task_id: str) -> pb.Deleted:
        await asyncio.to_thread(self.state.store.delete_task, task_id)
        self.state.refresh_gauges()
        return pb.Deleted(task_id=task_id)

    # -- demos ----------------------------------------------------------------------------

    async def ListDemos(self, request: pb.TaskRef, context: grpc.aio.ServicerContext) -> Any:
        return await self._answered(context, "ListDemos", self._list_demos(request.task_id))

    async def _list_demos(self, task_id: str) -> pb.DemoList:
        demos = self.state.store.get(task_id).demos
        summaries = [
            pb.DemoSummary(demo_id=d.demo_id, steps=d.steps, created_at=d.created_at) for d in demos
        ]
        return pb.DemoList(task_id=task_id, demos=summaries)

    async def DeleteDemo(self, request: pb.DemoRef, context: grpc.aio.ServicerContext) -> Any:
        return await self._answered(context, "DeleteDemo", self._delete_demo(request))

    async def _delete_demo(self, request: pb.DemoRef) -> pb.Deleted:
        await asyncio.to_thread(self.state.store.delete_demo, request.task_id, request.demo_id)
        self.state.refresh_gauges()
        return pb.Deleted(task_id=request.task_id, demo_id=request.demo_id)

    async def UploadDemo(
        self, request_iterator: AsyncIterator[pb.DemoUpload], context: grpc.aio.ServicerContext
    ) -> Any:
        return await self._answered(context, "UploadDemo", self._upload(request_iterator))

    async def _upload(self, messages: AsyncIterator[pb.DemoUpload]) -> pb.StoredDemo:
        state = self.state
        header = await _header(messages)
        incarnation = state.store.get(header.task_id).info.incarnation  # before any steps
        key = header.idempotency_key or None
        if (problem := idempotency_key_problem(key)) is not None:
            raise InvalidArgument(problem)
        if header.steps <= 0:
            raise InvalidArgument(
                f"DemoHeader.steps must be the demo's step count, got {header.steps}"
            )
        if not state.upload_slots.acquire(blocking=False):
            raise ServerBusy(uploads_busy_message(RETRY_AFTER_S))
        try:
            steps, digest = await self._receive(header, messages, hashed=key is not None)
            identity = UploadIdentity(header.task_id, incarnation, key, digest)
            stored = await asyncio.to_thread(
                store_upload, state.store, identity, lambda: self._demo(header, steps)
            )
        finally:
            state.upload_slots.release()
        state.refresh_gauges()
        return _stored_message(header.task_id, stored)

    async def _receive(
        self, header: pb.DemoHeader, messages: AsyncIterator[pb.DemoUpload], hashed: bool
    ) -> tuple[dict[str, list[np.ndarray]], str]:
        """Every step batch by key, and the sha256 of the whole stream (when ``hashed``)."""
        settings = self.state.settings
        digest = hashlib.sha256(header.SerializeToString(deterministic=True))
        steps: dict[str, list[np.ndarray]] = {}
        size = 0
        try:
            async with asyncio.timeout(settings.body_timeout_s):
                async for message in messages:
                    if message.WhichOneof("part") != "steps":
                        raise InvalidArgument(f"{HEADER_FIRST}; got another header or nothing")
                    size += message.ByteSize()
                    if size > settings.max_demo_bytes:
                        raise TooLarge(
                            f"demo upload is over the limit of {settings.max_demo_bytes} bytes"
                        )
                    if hashed:
                        digest.update(message.SerializeToString(deterministic=True))
                    for name, array in protowire.arrays_from(message.steps.arrays).items():
                        steps.setdefault(name, []).append(array)
        except TimeoutError:
            raise TooSlow(
                f"the demo did not arrive within {settings.body_timeout_s:g} s "
                "(RICL_BODY_TIMEOUT_S); send it faster or in a smaller demo"
            ) from None
        return steps, digest.hexdigest() if hashed else ""

    def _demo(self, header: pb.DemoHeader, steps: dict[str, list[np.ndarray]]) -> Demo:
        """In a worker thread: the batches joined along time, checked by the contract (as
        REST, other keys are ignored), then against the step count the header declared."""
        payload = {
            name: _joined(name, batches)
            for name, batches in steps.items()
            if name in schema.DEMO_KEYS
        }
        settings = self.state.settings
        demo = validate_payload(payload, settings.max_demo_steps, settings.max_image_side)
        arrived = len(payload[schema.ACTIONS])
        if arrived != header.steps:
            raise InvalidArgument(
                f"the DemoHeader declared {header.steps} steps but {arrived} arrived; "
                "nothing was stored: send the whole demo again"
            )
        return demo


async def _header(messages: AsyncIterator[pb.DemoUpload]) -> pb.DemoHeader:
    async for message in messages:
        if message.WhichOneof("part") == "header":
            return message.header
        break
    raise InvalidArgument(HEADER_FIRST)


def _joined(name: str, batches: list[np.ndarray]) -> np.ndarray:
    if len(batches) == 1:
        return batches[0]
    try:
        return np.concatenate(batches)
    except ValueError as exc:
        raise DemoError(
            f"{name}: its step batches do not fit together ({exc}); every batch needs the "
            "same shape but for its first (time) axis"
        ) from None


def _stored_message(task_id: str, stored: StoredDemo) -> pb.StoredDemo:
    return pb.StoredDemo(
        task_id=task_id, demo_id=stored.demo_id, steps=stored.steps, created_at=stored.created_at
    )
