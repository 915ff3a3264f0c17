"""The robot-side gRPC clients against a live server: GrpcPolicy under a ChunkExecutor (one
stream, or unary calls), with the websocket's replies and local refusals; GrpcTasks; the
grpc:// entry points of sim_client.run and the ricl CLI."""

from __future__ import annotations

from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor

import grpc
import numpy as np
import pytest
from conftest import make_demo, observation_from
from grpc_live import Served, serving, worker_held
from live_server import free_port

from client import cli, schema
from client.chunking import AsyncChunkExecutor, ChunkExecutor
from client.contract import DemoError, ObservationError, check_observation
from client.errors import ServerUnreachable
from client.grpc_policy import GrpcPolicy, GrpcServerError
from client.grpc_tasks import GrpcTasks
from client.precheck import ObservationRefused
from client.websocket_policy import WebsocketPolicy

KEY = "robot-key"
TASK = "stack"
PROMPT = "stack the cubes"


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    with serving(tmp_path_factory.mktemp("clients") / "data", api_keys=KEY) as server:
        with GrpcTasks(f"grpc://{server.target}", api_key=KEY) as tasks:
            tasks.put_task(TASK, PROMPT)
            tasks.upload_demo(TASK, make_demo(seed=1))
        yield server


def observation(step: int = 2) -> dict:
    return observation_from(make_demo(seed=1), step)


def grpc_policy(served: Served, **options: object) -> GrpcPolicy:
    return GrpcPolicy(f"grpc://{served.target}", api_key=KEY, task=TASK, **options)


@pytest.mark.parametrize("streaming", [True, False])
def test_a_chunk_executor_drives_a_grpc_policy(served: Served, streaming: bool) -> None:
    with grpc_policy(served, streaming=streaming) as policy:
        assert policy.metadata["server"] == "ricl-serve"
        assert policy.metadata["limits"]["max_image_side"] == schema.MAX_IMAGE_SIDE
        executor = ChunkExecutor(policy)
        actions = [executor.act(observation(step)) for step in range(10)]
    assert all(a.shape == (schema.ACTION_DIM,) for a in actions)
    assert [q.executed for q in executor.queries] == [8, 8]  # its chunks end grasping
    timing = executor.queries[1].result["server_timing"]
    assert ("prev_total_ms" in timing) is streaming


def test_an_async_executor_queries_from_its_worker_thread(served: Served) -> None:
    """The stream's event loop is made on the worker's thread and closed from this one."""
    policy = grpc_policy(served)
    executor = AsyncChunkExecutor(policy, control_hz=15.0)
    actions = [executor.act(observation(step % 10)) for step in range(20)]
    executor.close()
    policy.close()
    assert len(actions) == 20 and len(executor.queries) >= 2
    assert policy._session is None


def test_replies_are_the_websockets(served: Served) -> None:
    ws_url = served.url.replace("http", "ws") + f"/infer?task={TASK}"
    with WebsocketPolicy(ws_url, api_key=KEY) as ws, grpc_policy(served) as policy:
        over_ws, over_grpc = ws.infer(observation()), policy.infer(observation())
        websocket_metadata = {k: v for k, v in ws.get_server_metadata().items() if k != "task"}
        assert policy.get_server_metadata() == websocket_metadata
    assert over_grpc.keys() == over_ws.keys()
    np.testing.assert_array_equal(over_grpc["actions"], over_ws["actions"])
    assert over_grpc["neighbours"] == over_ws["neighbours"]


def test_ricl_keys_get_query_actions_and_their_prompt_picks_the_task(served: Served) -> None:
    obs = observation()
    ricl = {
        "query_top_image": obs[schema.TOP_IMAGE],
        "query_right_image": obs[schema.SIDE_IMAGE],
        "query_wrist_image": obs[schema.WRIST_IMAGE],
        "query_state": obs[schema.STATE],
        "query_prompt": PROMPT,
    }
    with GrpcPolicy(f"grpc://{served.target}", api_key=KEY) as policy:  # no task given
        reply = policy.infer(ricl)
    assert reply["task"] == TASK
    np.testing.assert_array_equal(reply["query_actions"], reply["actions"])


def test_a_bad_observation_is_refused_on_the_robot(served: Served) -> None:
    errors = served.app.state.ricl.metrics.errors.labels("bad_observation")
    before = errors._value.get()
    bad = {**observation(), schema.STATE: [0.0] * 7}
    with grpc_policy(served) as policy, pytest.raises(ObservationRefused) as refused:
        policy.infer(bad)
    with pytest.raises(ObservationError) as expected:
        check_observation(bad)
    assert refused.value.detail == str(expected.value)
    assert errors._value.get() == before  # nothing was sent


def test_a_refusal_ends_the_stream_and_the_next_observation_opens_another(served: Served) -> None:
    with grpc_policy(served) as policy:
        with pytest.raises(GrpcServerError) as refused:
            policy.infer({**observation(), schema.TASK: "no-such-task"})
        assert refused.value.code == grpc.StatusCode.NOT_FOUND
        assert "unknown task 'no-such-task'" in refused.value.detail
        channel = policy._stream_channel
        assert policy.infer(observation())["task"] == TASK
        assert policy._stream_channel is channel  # a new stream, the same connection


def test_a_late_reply_times_out_and_the_session_goes_on(served: Served) -> None:
    with grpc_policy(served, timeout_s=0.5) as policy, worker_held(served) as held:
        with pytest.raises(TimeoutError, match="no reply"):
            policy.infer(observation())
        held.release.set()
        policy.timeout_s = 30.0  # this busy machine may take longer than 0.5 s to answer
        assert policy.infer(observation())["task"] == TASK


def test_keys_and_unreachable_servers(served: Served) -> None:
    with pytest.raises(GrpcServerError) as refused:
        GrpcPolicy(f"grpc://{served.target}", connect_retries=0)
    assert refused.value.code == grpc.StatusCode.UNAUTHENTICATED
    waits: list[float] = []
    with pytest.raises(ServerUnreachable, match="after 3 attempts"):
        GrpcPolicy(
            f"grpc://127.0.0.1:{free_port()}", timeout_s=2, connect_retries=2, sleep=waits.append
        )
    assert waits == [0.5, 1.0]


def test_grpc_tasks_manage_tasks_and_demos(served: Served) -> None:
    with GrpcTasks(f"grpc://{served.target}", api_key=KEY) as tasks:
        created = tasks.put_task("other", "sort the blocks", "a second task")
        assert (created["prompt"], created["num_demos"]) == ("sort the blocks", 0)
        demo = make_demo(steps=30, seed=3)
        stored = tasks.upload_demo("other", demo, batch_bytes=50_000)  # several batches
        assert stored["steps"] == 30 and stored["demo_id"].startswith("demo-")
        assert [d["demo_id"] for d in tasks.list_demos("other")] == [stored["demo_id"]]
        assert tasks.get_task("other")["num_steps"] == 30
        with pytest.raises(DemoError, match="observation/state must have shape"):
            tasks.upload_demo("other", {**demo, schema.STATE: demo[schema.STATE][:, :3]})
        tasks.delete_demo("other", stored["demo_id"])
        tasks.delete_task("other")
        assert "other" not in [t["task_id"] for t in tasks.list_tasks()]
        with pytest.raises(GrpcServerError) as missing:
            tasks.get_task("other")
        assert missing.value.code == grpc.StatusCode.NOT_FOUND


def test_sim_client_run_connects_over_grpc(served: Served) -> None:
    from sim_client.run import connect

    policy = connect(f"grpc://{served.target}", TASK, KEY, timeout_s=5)
    try:
        assert isinstance(policy, GrpcPolicy) and policy.task == TASK
    finally:
        policy.close()


def test_the_ricl_cli_says_it_speaks_rest(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["--server", "grpc://127.0.0.1:50051", "tasks"]) == 2
    assert "the ricl CLI speaks REST" in capsys.readouterr().err


def test_streams_of_several_robots_are_answered_in_order(served: Served) -> None:
    def session(seed: int) -> list[int]:
        with grpc_policy(served) as policy:
            return [policy.infer(observation(s))["neighbours"][0]["step"] for s in (1, 6, 3)]

    with ThreadPoolExecutor(3) as pool:
        assert list(pool.map(session, range(3))) == [[1, 6, 3]] * 3
