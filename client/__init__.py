"""Robot-side client for ricl-serve: numpy, msgpack, websockets, httpx and tqdm only (no torch).

- ``client.websocket_policy.WebsocketPolicy``: the openpi websocket policy client
- ``client.chunking.ChunkExecutor``: RICL's execute-3-then-8 schedule over a policy;
  ``AsyncChunkExecutor`` asks for the next chunk while the current one runs
- ``client.rest.RestClient``: tasks, demo upload, HTTP inference
- ``client.demos``: demo files (ours and RICL's layout); ``client.cli``: the ``ricl`` command
"""
