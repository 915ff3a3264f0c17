"""The web console at /ui: static files from server/ui/, open like /docs (the page holds no
data; everything it shows it fetches from the REST API with the user's key).

Only the files named in CONSOLE_FILES are served (no path parameter reaches the disk), with a
Content-Security-Policy that lets the page talk to this server alone: no CDN, works offline.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import FileResponse

UI_DIR = Path(__file__).resolve().parent.parent / "ui"
CONSOLE_FILES = {
    "index.html": "text/html; charset=utf-8",
    "console.js": "text/javascript; charset=utf-8",
    "console.css": "text/css; charset=utf-8",
}
SECURITY_HEADERS = {
    "Content-Security-Policy": (
        "default-src 'self'; img-src 'self' blob:; connect-src 'self'; "
        "frame-ancestors 'none'; base-uri 'none'; form-action 'none'"
    ),
    "X-Content-Type-Options": "nosniff",
    "Cache-Control": "no-cache",
}

router = APIRouter(tags=["console"], include_in_schema=False)


def _serve(name: str) -> FileResponse:
    return FileResponse(UI_DIR / name, media_type=CONSOLE_FILES[name], headers=SECURITY_HEADERS)


def _route(name: str) -> None:
    def handler() -> FileResponse:
        return _serve(name)

    handler.__name__ = f"console_{name.replace('.', '_')}"
    router.add_api_route(f"/ui/{name}", handler, methods=["GET"])


@router.get("/ui")
@router.get("/ui/")
def console_page() -> FileResponse:
    return _serve("index.html")


for _name in CONSOLE_FILES:
    if _name != "index.html":
        _route(_name)
