"""Images over HTTP: JPEG or PNG chosen by `Accept`, downscaled to a size bound, cached.

Stored demo frames never change (demo ids are never reused, even across a task deleted
and created again), so an encoded frame is cached under its request and answered with an
ETag and a long max-age.
"""

from __future__ import annotations

import hashlib
import io
import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable

import numpy as np
from fastapi import HTTPException, Request
from fastapi.responses import Response
from PIL import Image

JPEG = "image/jpeg"
PNG = "image/png"
IMAGE_TYPES = (JPEG, PNG)  # JPEG first: the answer when a client accepts both equally
JPEG_QUALITY = 85
CACHE_BYTES = 32 * 2**20
# Revalidated every time (ETag): a URL can name another image on another server or data
# directory (ids restart), so no max-age.
CACHE_CONTROL = "private, no-cache"
IMAGE_RESPONSES: dict[int | str, dict] = {
    200: {"content": {JPEG: {}, PNG: {}}, "description": "the image"},
    304: {"description": "not modified (If-None-Match matched the ETag)"},
    406: {"description": "Accept names neither image/jpeg nor image/png"},
}


def media_type(accept: str | None) -> str:
    """image/jpeg or image/png by the `Accept` header (q-values, exact names over
    wildcards); 406 when it accepts neither."""
    if not accept or not accept.strip():
        return JPEG
    ranked = [(_quality(accept, t), t) for t in IMAGE_TYPES]
    best_q, best = max(ranked, key=lambda qt: (qt[0][0], qt[0][1], qt[1] == JPEG))
    if best_q[0] <= 0:
        raise HTTPException(
            406,
            f"Accept {accept!r} allows neither {JPEG} nor {PNG}, the two formats this route "
            f"serves; send 'Accept: {JPEG}' or 'Accept: {PNG}'",
        )
    return best


def _quality(accept: str, wanted: str) -> tuple[float, int]:
    """(q, specificity) of the most specific range of `accept` that matches `wanted`:
    specificity 2 for the exact type, 1 for image/*, 0 for */*; (0, -1) if none does."""
    best: tuple[float, int] = (0.0, -1)
    for part in accept.split(","):
        name, *params = (piece.strip() for piece in part.split(";"))
        specificity = {wanted: 2, "image/*": 1, "*/*": 0}.get(name.lower(), -1)
        if specificity > best[1]:
            best = (_q_value(params), specificity)
    return best


def _q_value(params: list[str]) -> float:
    for param in params:
        key, _, value = param.partition("=")
        if key.strip().lower() == "q":
            try:
                return min(1.0, max(0.0, float(value)))
            except ValueError:
                return 0.0
    return 1.0


def fit(image: np.ndarray, max_side: int | None) -> np.ndarray:
    """Downscaled (area filter, aspect kept) so its longest side is at most `max_side`;
    never enlarged."""
    if max_side is None or max(image.shape[:2]) <= max_side:
        return image
    picture = Image.fromarray(image)
    picture.thumbnail((max_side, max_side), Image.Resampling.BOX)
    return np.asarray(picture)


def encode(image: np.ndarray, kind: str) -> bytes:
    out = io.BytesIO()
    picture = Image.fromarray(np.ascontiguousarray(image))
    if kind == JPEG:
        picture.save(out, "JPEG", quality=JPEG_QUALITY)
    else:
        picture.save(out, "PNG", compress_level=1)  # fast; frames are small
    return out.getvalue()


class EncodedCache:
    """Encoded images by key, least recently used evicted past `max_bytes`; thread-safe
    (sync handlers run in a thread pool)."""

    def __init__(self, max_bytes: int = CACHE_BYTES) -> None:
        self.max_bytes = max_bytes
        self._items: OrderedDict[Hashable, bytes] = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()
        self.hits = 0
        self.misses = 0

    def get_or_make(self, key: Hashable, make: Callable[[], bytes]) -> bytes:
        with self._lock:
            if key in self._items:
                self._items.move_to_end(key)
                self.hits += 1
                return self._items[key]
            self.misses += 1
        data = make()  # outside the lock: two requests for one frame may both encode it
        with self._lock:
            if key not in self._items and len(data) <= self.max_bytes:
                self._items[key] = data
                self._bytes += len(data)
                while self._bytes > self.max_bytes:
                    self._bytes -= len(self._items.popitem(last=False)[1])
        return data


def image_response(
    request: Request, key: Hashable, kind: str, cache: EncodedCache, make: Callable[[], bytes]
) -> Response:
    """The cached or freshly made image, or 304 when the client holds this very one."""
    etag = '"' + hashlib.sha256(repr((key, kind)).encode()).hexdigest()[:32] + '"'
    headers = {"ETag": etag, "Cache-Control": CACHE_CONTROL, "Vary": "Accept, Authorization"}
    if etag in request.headers.get("if-none-match", ""):
        return Response(status_code=304, headers=headers)
    return Response(cache.get_or_make((key, kind), make), media_type=kind, headers=headers)
