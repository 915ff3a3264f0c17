"""Robot-side client for ricl-serve: numpy, msgpack, websockets, httpx, tqdm, grpcio and
protobuf only (no torch).

- ``client.websocket_policy.WebsocketPolicy``: the openpi websocket policy client
- ``client.grpc_policy.GrpcPolicy``, ``client.grpc_tasks.GrpcTasks``: the same over gRPC
  (``ricl.v1``; messages in ``client.rpc``, their codec ``client.protowire``)
- ``client.chunking.ChunkExecutor``: RICL's execute-3-then-8 schedule over a policy;
  ``AsyncChunkExecutor`` asks for the next chunk while the current one runs
- ``client.rest.RestClient``: tasks, demo upload, HTTP inference
- ``client.demos``: demo files (ours and RICL's layout); ``client.cli``: the ``ricl`` command
"""
