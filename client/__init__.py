"""Robot-side client for ricl-serve: numpy, msgpack, websockets and httpx only (no torch)."""
