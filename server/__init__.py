"""FastAPI app (server.app:app): REST, websocket, auth, settings, metrics."""
