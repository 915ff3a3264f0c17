"""The gRPC face (ricl.v1, proto/ricl/v1/ricl.proto): the same engine, store, batcher, checks
and messages as the websocket and REST, served by grpc.aio on the app's event loop."""
