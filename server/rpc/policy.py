"""ricl.v1.Policy: Info, Infer and InferStream over the websocket's engine and checks.

An observation decoded from protobuf goes through the same ``infer_payload`` as a msgpack
one from the websocket, into the same batcher: a robot on gRPC and one on the websocket
can share a forward pass.
"""

from __future__ import annotations

import json
import time
from collections.abc import AsyncIterator
from typing import Any

import grpc
from google.protobuf.struct_pb2 import Struct

from client import protowire
from client.rpc import ricl_pb2 as pb
from client.rpc import ricl_pb2_grpc
from server.routers.infer import infer_payload
from server.rpc.status import abort, answered
from server.state import ServerState

TRANSPORT = "grpc"


def info_message(info: dict[str, Any]) -> pb.ServerInfo:
    """/v1/info as a ServerInfo: the common fields typed, everything in ``metadata``."""
    metadata = Struct()
    metadata.update(json.loads(json.dumps(info, default=str)))
    return pb.ServerInfo(
        server=info["server"],
        version=info["version"],
        policy=info["policy"],
        cameras=info["cameras"],
        image_size=info["image_size"],
        state_dim=info["state_dim"],
        action_dim=info["action_dim"],
        horizon=info["horizon"],
        num_neighbours=info["num_neighbours"],
        encoder=info["encoder"],
        limits=pb.Limits(**info["limits"]),
        auth=info["auth"],
        metadata=metadata,
    )


class PolicyService(ricl_pb2_grpc.PolicyServicer):
    def __init__(self, state: ServerState) -> None:
        self.state = state

    async def Info(self, request: pb.InfoRequest, context: grpc.aio.ServicerContext) -> Any:
        return info_message(self.state.info())

    async def Infer(self, request: bytes, context: grpc.aio.ServicerContext) -> Any:
        reply = await answered(context, self.state.metrics, "Infer", self._infer(request))
        return protowire.to_action_chunk(reply)

    async def InferStream(
        self, request_iterator: AsyncIterator[bytes], context: grpc.aio.ServicerContext
    ) -> None:
        """In order, one at a time; the first refusal ends the stream with its status.
        Read and written through the context, not as an async generator: paired over the
        websocket +0.15 / +0.18 ms against +0.19 / +0.25 ms (bench_transports.txt)."""
        prev_total_ms: float | None = None
        while (observation := await context.read()) is not grpc.aio.EOF:
            started = time.perf_counter()
            try:
                reply = await self._infer(observation)
            except Exception as exc:
                await abort(context, exc, self.state.metrics, "InferStream")
            if prev_total_ms is not None:
                reply["server_timing"]["prev_total_ms"] = prev_total_ms
            await context.write(protowire.to_action_chunk(reply))
            self.state.metrics.requests.labels("grpc InferStream", "OK").inc()
            prev_total_ms = 1e3 * (time.perf_counter() - started)

    async def _infer(self, observation: bytes) -> dict[str, Any]:
        payload = protowire.parsed_observation(observation)  # a bad message: WireError
        return await infer_payload(self.state, payload, None, TRANSPORT)


def add_policy_service(service: PolicyService, server: grpc.aio.Server) -> None:
    """The generated registration, but Infer and InferStream take the serialised
    Observation as it came and parse it in the handler (protowire.parsed_observation), so
    bytes that are no Observation get INVALID_ARGUMENT like any other bad input."""
    serialize = pb.ActionChunk.SerializeToString
    handlers = {
        "Info": grpc.unary_unary_rpc_method_handler(
            service.Info, pb.InfoRequest.FromString, pb.ServerInfo.SerializeToString
        ),
        "Infer": grpc.unary_unary_rpc_method_handler(service.Infer, None, serialize),
        "InferStream": grpc.stream_stream_rpc_method_handler(service.InferStream, None, serialize),
    }
    name = pb.DESCRIPTOR.services_by_name["Policy"].full_name
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(name, handlers),))
    server.add_registered_method_handlers(name, handlers)
