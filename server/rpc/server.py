"""The grpc.aio server: Policy, Tasks, the standard health service and server reflection,
on the app's event loop (started and stopped by the app's lifespan)."""

from __future__ import annotations

import logging

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from client.rpc import ricl_pb2, ricl_pb2_grpc
from server.rpc.policy import PolicyService, add_policy_service
from server.rpc.status import ApiKeyInterceptor
from server.rpc.tasks import TasksService
from server.state import ServerState

log = logging.getLogger("ricl.server")
SERVICES = tuple(
    ricl_pb2.DESCRIPTOR.services_by_name[name].full_name for name in ("Policy", "Tasks")
)
STOP_GRACE_S = 5.0


class GrpcFace:
    """One grpc.aio server over ``state``; ``port`` is the bound one once started."""

    def __init__(self, state: ServerState) -> None:
        self.state = state
        self.health = health.aio.HealthServicer()
        refused = state.metrics.errors.labels("auth").inc
        self.server = grpc.aio.server(
            interceptors=[ApiKeyInterceptor(state.api_keys, refused)],
            # the HTTP face's connection limit, per call here (an open stream holds one):
            # calls beyond it get RESOURCE_EXHAUSTED instead of piling up
            maximum_concurrent_rpcs=state.settings.max_connections,
            options=[
                ("grpc.max_receive_message_length", state.settings.max_message_bytes),
                # Two servers on one port would share its calls silently: fail to bind instead.
                ("grpc.so_reuseport", 0),
            ],
        )
        add_policy_service(PolicyService(state), self.server)
        ricl_pb2_grpc.add_TasksServicer_to_server(TasksService(state), self.server)
        health_pb2_grpc.add_HealthServicer_to_server(self.health, self.server)
        names = (*SERVICES, health.SERVICE_NAME, reflection.SERVICE_NAME)
        reflection.enable_server_reflection(names, self.server)
        self.port = 0

    async def start(self, host: str, port: int) -> int:
        """Bind ``host:port`` (0: any free port) and serve; returns the port bound."""
        try:
            self.port = self.server.add_insecure_port(f"{host}:{port}")
        except RuntimeError as exc:
            raise RuntimeError(
                f"cannot serve gRPC on {host}:{port} ({exc}): is the port taken? Set "
                "RICL_GRPC_PORT to a free port, or to 0 to turn the gRPC face off"
            ) from exc
        await self.server.start()
        for name in ("", *SERVICES):
            await self.health.set(name, health_pb2.HealthCheckResponse.SERVING)
        log.info("gRPC (ricl.v1) on %s:%d", host, self.port)
        return self.port

    async def stop(self, grace_s: float = STOP_GRACE_S) -> None:
        await self.health.enter_graceful_shutdown()
        await self.server.stop(grace_s)
