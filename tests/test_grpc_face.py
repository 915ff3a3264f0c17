"""The gRPC face (ricl.v1) against a live server: the whole flow, every error mapping with
the websocket's and REST's messages, auth, health, reflection, and a robot on gRPC and one
on the websocket in one batch."""

from __future__ import annotations

import socket
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import grpc
import httpx
import numpy as np
import pytest
import websockets.sync.client
from conftest import TEST_ENCODER, make_demo, observation_from
from fastapi.testclient import TestClient
from google.protobuf import json_format
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_live import Served, serving, upload, worker_held
from grpc_reflection.v1alpha.proto_reflection_descriptor_database import (
    ProtoReflectionDescriptorDatabase,
)

from client import protowire, schema, wire
from client.grpc_tasks import demo_header
from client.rpc import ricl_pb2 as pb
from server.app import create_app
from server.auth import AUTH_DETAIL
from server.demo_upload import uploads_busy_message
from server.errors import CLIENT_ERRORS, RETRY_AFTER_S
from server.rpc.status import CODES
from server.settings import Settings

KEY = "grpc-test-key"
TASK = "pick-cube"
PROMPT = "pick up the cube"
Code = grpc.StatusCode
MAX_MESSAGE_BYTES = 2 * 2**20
MAX_DEMO_BYTES = 2**20
BODY_TIMEOUT_S = 1.5


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    """One open server for the module: one inference worker, a queue of two."""
    with serving(
        tmp_path_factory.mktemp("grpc") / "data",
        inference_workers=1,
        max_queue=2,
        max_message_bytes=MAX_MESSAGE_BYTES,
        max_demo_bytes=MAX_DEMO_BYTES,
        body_timeout_s=BODY_TIMEOUT_S,
    ) as server:
        server.tasks.PutTask(pb.PutTaskRequest(task_id=TASK, prompt=PROMPT))
        for seed in range(2):
            server.tasks.UploadDemo(upload(TASK, make_demo(seed=seed), batch_bytes=20_000))
        yield server


@pytest.fixture(scope="module")
def keyed(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    with serving(tmp_path_factory.mktemp("grpc-keyed") / "data", api_keys=KEY) as server:
        yield server


def observation(step: int = 3, **extra: object) -> dict:
    return {**observation_from(make_demo(seed=0), step), **extra}


def refusal(call: object, *args: object, **kwargs: object) -> grpc.RpcError:
    with pytest.raises(grpc.RpcError) as refused:
        call(*args, **kwargs)  # type: ignore[operator]
    return refused.value


def websocket_answer(url: str, obs: dict, task: str | None = TASK) -> str | dict:
    """What the websocket answers to ``obs``: its text frame, or the decoded reply."""
    path = f"/infer?task={task}" if task else "/infer"
    with websockets.sync.client.connect(url.replace("http", "ws") + path) as socket:
        socket.recv(timeout=10)  # metadata
        socket.send(wire.packb(obs))
        answer = socket.recv(timeout=30)
    return answer if isinstance(answer, str) else wire.unpackb(answer)


# -- the flow ---------------------------------------------------------------------------------


def test_tasks_demos_and_inference_over_grpc(served: Served) -> None:
    task = served.tasks.GetTask(pb.TaskRef(task_id=TASK))
    assert (task.prompt, task.num_demos, task.num_steps) == (PROMPT, 2, 24)
    assert task.index.rows == 24
    assert TASK in [t.task_id for t in served.tasks.ListTasks(pb.ListTasksRequest()).tasks]
    demos = served.tasks.ListDemos(pb.TaskRef(task_id=TASK)).demos
    assert [d.steps for d in demos] == [12, 12]

    chunk = served.policy.Infer(protowire.to_observation(observation(task=TASK)))
    actions = protowire.from_tensor(chunk.actions)
    assert actions.shape == (15, 8) and actions.dtype == np.float32
    assert chunk.task == TASK and chunk.policy == "retrieve-and-play"
    nearest = chunk.neighbours[0]
    assert nearest.demo_id == demos[0].demo_id and nearest.step == 3
    assert nearest.distance < 0.05  # features are stored as float16
    # retrieve-and-play replays the nearest step's chunk: demo 0 from step 3 on
    np.testing.assert_allclose(actions[:9], make_demo(seed=0)[schema.ACTIONS][3:12], atol=1e-6)
    assert chunk.server_timing.infer_ms > 0 and chunk.server_timing.batch_size == 1
    assert not chunk.server_timing.HasField("prev_total_ms")


def test_a_session_on_one_stream_is_answered_in_order(served: Served) -> None:
    steps = [0, 5, 9, 2, 7]
    replies = list(
        served.policy.InferStream(
            iter(protowire.to_observation(observation(s, prompt=PROMPT)) for s in steps)
        )
    )
    assert [r.neighbours[0].step for r in replies] == steps  # the prompt chose the task
    assert not replies[0].server_timing.HasField("prev_total_ms")
    assert all(r.server_timing.prev_total_ms > 0 for r in replies[1:])


def test_info_is_v1_info(served: Served) -> None:
    rest = httpx.get(f"{served.url}/v1/info").json()
    info = served.policy.Info(pb.InfoRequest())
    assert (info.server, info.policy, info.horizon) == ("ricl-serve", rest["policy"], 15)
    assert info.limits.max_message_bytes == MAX_MESSAGE_BYTES == rest["limits"]["max_message_bytes"]
    assert info.image_size == rest["image_size"] and list(info.cameras) == list(schema.CAMERAS)
    assert json_format.MessageToDict(info.metadata) == rest


def test_a_task_is_deleted_over_grpc(served: Served) -> None:
    served.tasks.PutTask(pb.PutTaskRequest(task_id="short-lived", prompt="wave"))
    stored = served.tasks.UploadDemo(upload("short-lived", make_demo(steps=4, seed=5)))
    assert stored.steps == 4 and stored.demo_id.startswith("demo-")
    deleted = served.tasks.DeleteDemo(pb.DemoRef(task_id="short-lived", demo_id=stored.demo_id))
    assert deleted.demo_id == stored.demo_id
    assert served.tasks.GetTask(pb.TaskRef(task_id="short-lived")).num_demos == 0
    served.tasks.DeleteTask(pb.TaskRef(task_id="short-lived"))
    gone = refusal(served.tasks.GetTask, pb.TaskRef(task_id="short-lived"))
    assert gone.code() == Code.NOT_FOUND and "unknown task 'short-lived'" in gone.details()


# -- refusals: the websocket's messages, gRPC's codes -------------------------------------------

BAD_OBSERVATIONS = {
    "missing camera": lambda obs: obs.pop(schema.WRIST_IMAGE),
    "float image": lambda obs: obs.update({schema.TOP_IMAGE: obs[schema.TOP_IMAGE] / 255.0}),
    "state shape": lambda obs: obs.update({schema.STATE: np.zeros(7, np.float32)}),
    "NaN state": lambda obs: obs.update({schema.STATE: np.full(8, np.nan, np.float32)}),
    "unknown keys": lambda obs: obs.pop(schema.STATE),
    "tiny image": lambda obs: obs.update({schema.SIDE_IMAGE: np.zeros((4, 4, 3), np.uint8)}),
    "bad task id": lambda obs: obs.update({schema.TASK: "Not A Task"}),
}


@pytest.mark.parametrize("case", sorted(BAD_OBSERVATIONS))
def test_bad_observations_get_invalid_argument_with_the_websockets_message(
    served: Served, case: str
) -> None:
    obs = observation(task=TASK)
    BAD_OBSERVATIONS[case](obs)
    text_frame = websocket_answer(served.url, obs, task=None)
    assert isinstance(text_frame, str)
    message = protowire.to_observation(obs)
    unary = refusal(served.policy.Infer, message)
    assert (unary.code(), unary.details()) == (Code.INVALID_ARGUMENT, text_frame)
    streamed = refusal(lambda: list(served.policy.InferStream(iter([message]))))
    assert (streamed.code(), streamed.details()) == (Code.INVALID_ARGUMENT, text_frame)


def test_a_malformed_tensor_gets_invalid_argument(served: Served) -> None:
    message = protowire.to_observation(observation(task=TASK))
    message.arrays[schema.STATE].shape[:] = [9]
    refused = refusal(served.policy.Infer, message)
    assert refused.code() == Code.INVALID_ARGUMENT
    assert refused.details().startswith(f"{schema.STATE}: array data is 32 bytes but shape [9]")


def test_bytes_that_are_no_observation_get_invalid_argument_on_both_calls(
    served: Served,
) -> None:
    """The server reads the Observation itself (in place): what protobuf cannot parse is
    the client's mistake, said as such, not an internal error."""
    garbage = b"\x0a\x80"  # an arrays entry whose length is cut short
    for call in (
        served.channel.unary_unary("/ricl.v1.Policy/Infer"),
        lambda raw: list(served.channel.stream_stream("/ricl.v1.Policy/InferStream")(iter([raw]))),
    ):
        refused = refusal(call, garbage)
        assert refused.code() == Code.INVALID_ARGUMENT
        assert refused.details().startswith("not a serialised ricl.v1.Observation")


def test_unknown_or_unselected_tasks_get_not_found(served: Served) -> None:
    unknown = observation(task="no-such-task")
    refused = refusal(served.policy.Infer, protowire.to_observation(unknown))
    assert refused.code() == Code.NOT_FOUND
    assert refused.details() == websocket_answer(served.url, unknown, task=None)
    unselected = observation(prompt="a prompt no task has")
    refused = refusal(served.policy.Infer, protowire.to_observation(unselected))
    assert refused.code() == Code.NOT_FOUND
    assert refused.details() == websocket_answer(served.url, unselected, task=None)
    served.tasks.PutTask(pb.PutTaskRequest(task_id="empty", prompt="nothing yet"))
    empty = refusal(served.policy.Infer, protowire.to_observation(observation(task="empty")))
    assert empty.code() == Code.NOT_FOUND and "has no demos yet" in empty.details()


def test_an_observation_over_the_message_limit_gets_resource_exhausted(served: Served) -> None:
    big = observation(task=TASK)
    big[schema.TOP_IMAGE] = np.zeros((1000, 1000, 3), np.uint8)  # 3 MB > 2 MiB
    assert refusal(served.policy.Infer, protowire.to_observation(big)).code() == (
        Code.RESOURCE_EXHAUSTED
    )
    assert served.policy.Infer(protowire.to_observation(observation(task=TASK))).task == TASK


def test_a_full_queue_gets_resource_exhausted_and_the_queued_are_answered(served: Served) -> None:
    message = protowire.to_observation(observation(task=TASK))
    with ThreadPoolExecutor(4) as pool, worker_held(served) as held:
        accepted = [pool.submit(served.policy.Infer, message)]
        for submitted, queued in [(1, 0), (2, 0), (3, 1), (4, 2)]:
            held.wait_for(submitted, queued)
            if submitted < 4:
                accepted.append(pool.submit(served.policy.Infer, message))
        busy = refusal(served.policy.Infer, message)
        held.release.set()
        answered = [f.result(timeout=30) for f in accepted]
    assert busy.code() == Code.RESOURCE_EXHAUSTED and busy.details().startswith("server busy")
    assert [a.task for a in answered] == [TASK] * 4


def test_a_robot_on_grpc_and_one_on_the_websocket_share_a_batch(served: Served) -> None:
    obs = observation(task=TASK)
    with ThreadPoolExecutor(3) as pool, worker_held(served) as held:
        first = pool.submit(websocket_answer, served.url, obs)
        held.wait_for(submitted=1, queued=0)
        over_grpc = pool.submit(served.policy.Infer, protowire.to_observation(obs))
        held.wait_for(submitted=2, queued=0)
        over_websocket = pool.submit(websocket_answer, served.url, obs)
        held.wait_for(submitted=3, queued=1)
        held.release.set()
        grpc_reply, websocket_reply = over_grpc.result(30), over_websocket.result(30)
        first.result(30)
    assert grpc_reply.server_timing.batch_size == 2
    assert websocket_reply["server_timing"]["batch_size"] == 2
    np.testing.assert_array_equal(
        protowire.from_tensor(grpc_reply.actions), websocket_reply["actions"]
    )


def test_every_refusal_of_the_servers_table_has_a_grpc_code() -> None:
    assert {kind for _, _, kind in CLIENT_ERRORS} == set(CODES)


# -- tasks and uploads: REST's messages, gRPC's codes ---------------------------------------


def test_task_refusals(served: Served) -> None:
    bad_id = refusal(served.tasks.PutTask, pb.PutTaskRequest(task_id="Bad/Id", prompt="x"))
    assert bad_id.code() == Code.INVALID_ARGUMENT and "invalid task id 'Bad/Id'" in bad_id.details()
    no_prompt = refusal(served.tasks.PutTask, pb.PutTaskRequest(task_id="no-prompt"))
    assert no_prompt.code() == Code.INVALID_ARGUMENT and no_prompt.details().startswith("prompt:")
    for call, request in [
        (served.tasks.ListDemos, pb.TaskRef(task_id="nope")),
        (served.tasks.DeleteTask, pb.TaskRef(task_id="nope")),
        (served.tasks.DeleteDemo, pb.DemoRef(task_id=TASK, demo_id="demo-999999")),
    ]:
        assert refusal(call, request).code() == Code.NOT_FOUND


def test_a_bad_demo_gets_invalid_argument_with_the_rest_message(served: Served) -> None:
    demo = make_demo(steps=5)
    demo[schema.STATE] = demo[schema.STATE][:, :7]
    rest = httpx.post(
        f"{served.url}/v1/tasks/{TASK}/demos",
        content=wire.packb(demo),
        headers={"content-type": "application/msgpack"},
    )
    assert rest.status_code == 422
    refused = refusal(served.tasks.UploadDemo, upload(TASK, demo))
    assert (refused.code(), refused.details()) == (Code.INVALID_ARGUMENT, rest.json()["detail"])


def test_keys_other_than_the_demos_are_ignored_as_over_rest(served: Served) -> None:
    demo = make_demo(steps=3, seed=9)
    messages = list(upload(TASK, demo))
    messages[1].steps.arrays["prompt"].CopyFrom(protowire.to_tensor(np.array(["ignored"])))
    messages[1].steps.arrays["extra"].CopyFrom(protowire.to_tensor(np.zeros((5, 2))))
    stored = served.tasks.UploadDemo(iter(messages))
    assert stored.steps == 3
    served.tasks.DeleteDemo(pb.DemoRef(task_id=TASK, demo_id=stored.demo_id))


def test_step_batches_that_do_not_fit_together_are_refused(served: Served) -> None:
    demo, other = make_demo(steps=4), make_demo(steps=4, size=32)
    messages = [
        demo_header(TASK, demo),
        protowire.demo_steps(demo, 0, 2),
        protowire.demo_steps(other, 2, 4),
    ]
    refused = refusal(served.tasks.UploadDemo, iter(messages))
    assert refused.code() == Code.INVALID_ARGUMENT
    assert "its step batches do not fit together" in refused.details()


def test_upload_stream_refusals(served: Served) -> None:
    demo = make_demo(steps=4)
    steps_first = iter(list(upload(TASK, demo))[1:])
    no_header = refusal(served.tasks.UploadDemo, steps_first)
    assert no_header.code() == Code.INVALID_ARGUMENT and "DemoHeader first" in no_header.details()
    unknown = refusal(served.tasks.UploadDemo, upload("nope", demo))
    assert unknown.code() == Code.NOT_FOUND
    bad_key = refusal(served.tasks.UploadDemo, upload(TASK, demo, key="spaces are bad"))
    assert bad_key.code() == Code.INVALID_ARGUMENT and "Idempotency-Key" in bad_key.details()
    too_big = refusal(served.tasks.UploadDemo, upload(TASK, make_demo(steps=40, size=64)))
    assert too_big.code() == Code.RESOURCE_EXHAUSTED
    assert too_big.details() == f"demo upload is over the limit of {MAX_DEMO_BYTES} bytes"


def test_a_stream_that_ends_short_of_the_declared_steps_stores_nothing(served: Served) -> None:
    before = served.tasks.GetTask(pb.TaskRef(task_id=TASK)).num_demos
    short = list(upload(TASK, make_demo(steps=8), batch_bytes=30_000))[:3]
    refused = refusal(served.tasks.UploadDemo, iter(short))
    assert refused.code() == Code.INVALID_ARGUMENT
    assert refused.details().startswith("the DemoHeader declared 8 steps but 2 arrived")
    no_count = [pb.DemoUpload(header=pb.DemoHeader(task_id=TASK)), *short[1:]]
    assert refusal(served.tasks.UploadDemo, iter(no_count)).code() == Code.INVALID_ARGUMENT
    assert served.tasks.GetTask(pb.TaskRef(task_id=TASK)).num_demos == before


def test_a_retry_with_the_same_key_gets_the_stored_demo(served: Served) -> None:
    demo = make_demo(steps=6, seed=7)
    first = served.tasks.UploadDemo(upload(TASK, demo, key="retry-7"))
    again = served.tasks.UploadDemo(upload(TASK, demo, key="retry-7"))
    assert again.demo_id == first.demo_id
    other = refusal(served.tasks.UploadDemo, upload(TASK, make_demo(steps=6, seed=8), "retry-7"))
    assert other.code() == Code.ALREADY_EXISTS
    served.tasks.DeleteDemo(pb.DemoRef(task_id=TASK, demo_id=first.demo_id))


def test_uploads_beyond_the_slots_get_resource_exhausted(served: Served) -> None:
    slots = served.app.state.ricl.upload_slots
    taken = [slots.acquire(blocking=False) for _ in range(2)]
    try:
        busy = refusal(served.tasks.UploadDemo, upload(TASK, make_demo(steps=3)))
    finally:
        for _ in range(sum(taken)):
            slots.release()
    assert busy.code() == Code.RESOURCE_EXHAUSTED
    assert busy.details() == uploads_busy_message(RETRY_AFTER_S)


def test_a_broken_or_slow_stream_stores_nothing_and_loses_no_acknowledged_demo(
    served: Served,
) -> None:
    before = [d.demo_id for d in served.tasks.ListDemos(pb.TaskRef(task_id=TASK)).demos]

    def broken() -> Iterator[pb.DemoUpload]:
        yield from list(upload(TASK, make_demo(steps=8), batch_bytes=30_000))[:2]
        raise ConnectionError("the robot's link dropped")

    assert refusal(served.tasks.UploadDemo, broken()).code() == Code.UNKNOWN

    def slow() -> Iterator[pb.DemoUpload]:
        messages = list(upload(TASK, make_demo(steps=8), batch_bytes=30_000))
        yield from messages[:2]
        time.sleep(BODY_TIMEOUT_S + 0.5)
        yield from messages[2:]

    late = refusal(served.tasks.UploadDemo, slow())
    assert late.code() == Code.DEADLINE_EXCEEDED and "RICL_BODY_TIMEOUT_S" in late.details()
    after = [d.demo_id for d in served.tasks.ListDemos(pb.TaskRef(task_id=TASK)).demos]
    assert after == before
    assert served.app.state.ricl.upload_slots.acquire(blocking=False)  # every slot returned
    served.app.state.ricl.upload_slots.release()


# -- auth, health, reflection -----------------------------------------------------------------

WITH_KEY = (("authorization", f"Api-Key {KEY}"),)


def test_calls_without_the_key_are_unauthenticated(keyed: Served) -> None:
    calls = [
        lambda md: keyed.policy.Info(pb.InfoRequest(), metadata=md),
        lambda md: keyed.tasks.ListTasks(pb.ListTasksRequest(), metadata=md),
        lambda md: keyed.tasks.UploadDemo(upload(TASK, make_demo(steps=2)), metadata=md),
        lambda md: list(keyed.policy.InferStream(iter([pb.Observation()]), metadata=md)),
    ]
    for metadata in [(), (("authorization", "Api-Key wrong"),), (("authorization", KEY),)]:
        for call in calls:
            refused = refusal(call, metadata)
            assert (refused.code(), refused.details()) == (Code.UNAUTHENTICATED, AUTH_DETAIL)
    assert keyed.policy.Info(pb.InfoRequest(), metadata=WITH_KEY).auth
    assert keyed.tasks.ListTasks(pb.ListTasksRequest(), metadata=WITH_KEY).tasks == []


def test_health_is_open_and_serving(keyed: Served) -> None:
    health = health_pb2_grpc.HealthStub(keyed.channel)
    for service in ("", "ricl.v1.Policy", "ricl.v1.Tasks"):
        status = health.Check(health_pb2.HealthCheckRequest(service=service)).status
        assert status == health_pb2.HealthCheckResponse.SERVING
    unknown = refusal(health.Check, health_pb2.HealthCheckRequest(service="no.Such"))
    assert unknown.code() == Code.NOT_FOUND


def test_reflection_describes_the_service_without_the_proto_file(keyed: Served) -> None:
    database = ProtoReflectionDescriptorDatabase(keyed.channel)
    services = set(database.get_services())
    assert {"ricl.v1.Policy", "ricl.v1.Tasks", "grpc.health.v1.Health"} <= services
    found = database.FindFileContainingSymbol("ricl.v1.Policy")
    assert found.name == "ricl/v1/ricl.proto"
    methods = {m.name: m for s in found.service for m in s.method}
    assert methods["InferStream"].client_streaming and methods["InferStream"].server_streaming
    assert methods["UploadDemo"].client_streaming and not methods["UploadDemo"].server_streaming


def test_calls_beyond_the_connection_limit_get_resource_exhausted(tmp_path: Path) -> None:
    import threading

    with serving(tmp_path / "data", max_connections=1) as server:
        server.tasks.PutTask(pb.PutTaskRequest(task_id=TASK, prompt=PROMPT))
        server.tasks.UploadDemo(upload(TASK, make_demo(seed=0), batch_bytes=20_000))
        answered, release = threading.Event(), threading.Event()

        def session() -> Iterator[pb.Observation]:
            yield protowire.to_observation(observation(2, prompt=PROMPT))
            release.wait(30)  # the stream stays open, holding the one slot

        def robot() -> int:
            replies = 0
            for _ in server.policy.InferStream(session()):
                replies += 1
                answered.set()
            return replies

        with ThreadPoolExecutor(1) as pool:
            stream = pool.submit(robot)
            assert answered.wait(30), "the stream was not answered"
            refused = refusal(server.policy.Info, pb.InfoRequest(), timeout=5)
            release.set()
            assert stream.result(timeout=10) == 1
        assert refused.code() == Code.RESOURCE_EXHAUSTED
        assert server.policy.Info(pb.InfoRequest(), timeout=5).version  # the slot is free


def test_port_zero_turns_the_face_off(tmp_path: Path) -> None:
    settings = Settings(
        data_dir=tmp_path, policy="retrieve-and-play", encoder=TEST_ENCODER, grpc_port=0
    )
    with TestClient(create_app(settings)) as client:
        assert client.app.state.grpc_port is None
        assert client.get("/healthz").status_code == 200


def test_a_taken_port_stops_the_start_with_a_hint(tmp_path: Path) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        settings = Settings(
            data_dir=tmp_path, policy="retrieve-and-play", encoder=TEST_ENCODER, grpc_port=port
        )
        with (
            pytest.raises(RuntimeError, match="is the port taken"),
            TestClient(create_app(settings)),
        ):
            pass
