"""A demo's stored frames as images: one step, or a thumbnail strip of evenly spaced steps.

Frames are the images the store keeps (resized with padding to the encoder's size when
uploaded), read from the demo's npz one frame at a time (retrieval_store/frames.py).
"""

from __future__ import annotations

from typing import Annotated, Literal

import numpy as np
from fastapi import APIRouter, Depends, HTTPException, Path, Query, Request
from fastapi.responses import Response
from starlette.concurrency import run_in_threadpool

from retrieval_store.frames import read_frames
from retrieval_store.store import DemoNotFound
from server.auth import require_api_key
from server.images import IMAGE_RESPONSES, encode, fit, image_response, media_type
from server.state import ServerState, StateDep

router = APIRouter(
    prefix="/v1/tasks/{task_id}/demos/{demo_id}",
    tags=["frames"],
    dependencies=[Depends(require_api_key)],
)

Camera = Literal["top", "side", "wrist"]
CameraQuery = Annotated[Camera, Query(description="which camera's frames")]
MAX_FRAME_SIDE = 1024
MAX_STRIP_FRAMES = 32


@router.get("/frames/{step}", response_class=Response, responses=IMAGE_RESPONSES)
async def frame(
    task_id: str,
    demo_id: str,
    step: Annotated[int, Path(ge=0, description="the step, 0 to the demo's steps - 1")],
    request: Request,
    state: StateDep,
    camera: CameraQuery = "top",
    size: Annotated[
        int | None,
        Query(ge=8, le=MAX_FRAME_SIDE, description="longest side at most (never enlarged)"),
    ] = None,
) -> Response:
    """One stored frame, JPEG (default) or PNG by `Accept`."""
    kind = media_type(request.headers.get("accept"))
    total, incarnation = _demo(state, task_id, demo_id)
    _check_step(task_id, demo_id, total, step)

    def make() -> bytes:
        image = _frames(state, task_id, demo_id, camera, [step])[0]
        return encode(fit(image, size), kind)

    key = ("frame", task_id, incarnation, demo_id, camera, step, size)
    return await run_in_threadpool(image_response, request, key, kind, state.image_cache, make)


@router.get("/strip", response_class=Response, responses=IMAGE_RESPONSES)
async def strip(
    task_id: str,
    demo_id: str,
    request: Request,
    state: StateDep,
    camera: CameraQuery = "top",
    frames: Annotated[int, Query(ge=1, le=MAX_STRIP_FRAMES, description="frames in the strip")] = 8,
    height: Annotated[int, Query(ge=8, le=256, description="height of each frame")] = 64,
) -> Response:
    """Evenly spaced frames from first to last side by side; `X-Steps` names their steps."""
    kind = media_type(request.headers.get("accept"))
    total, incarnation = _demo(state, task_id, demo_id)
    steps = strip_steps(total, frames)

    def make() -> bytes:
        images = [fit(image, height) for image in _frames(state, task_id, demo_id, camera, steps)]
        return encode(np.concatenate(images, axis=1), kind)

    key = ("strip", task_id, incarnation, demo_id, camera, frames, height)
    response = await run_in_threadpool(image_response, request, key, kind, state.image_cache, make)
    response.headers["X-Steps"] = ",".join(map(str, steps))
    return response


def strip_steps(steps: int, frames: int) -> list[int]:
    """`frames` steps spread evenly from 0 to the last (fewer when the demo is shorter)."""
    return sorted({round(i * (steps - 1) / max(1, frames - 1)) for i in range(frames)})


def _demo(state: ServerState, task_id: str, demo_id: str) -> tuple[int, str]:
    """The demo's steps and its task's incarnation (in cache keys); 404 if unknown."""
    state.store.demo_file(task_id, demo_id)
    buffer = state.store.get(task_id)
    steps = next(d.steps for d in buffer.demos if d.demo_id == demo_id)
    return steps, buffer.info.incarnation


def _check_step(task_id: str, demo_id: str, total: int, step: int) -> None:
    if step >= total:
        raise HTTPException(
            404,
            f"demo {demo_id!r} of task {task_id!r} has {total} steps (0 to {total - 1}); "
            f"there is no step {step}",
        )


def _frames(
    state: ServerState, task_id: str, demo_id: str, camera: str, steps: list[int]
) -> list[np.ndarray]:
    path = state.store.demo_file(task_id, demo_id)
    try:
        return read_frames(path, f"{camera}_image", steps)
    except FileNotFoundError:  # deleted since the request was checked
        raise DemoNotFound(f"demo {demo_id!r} of task {task_id!r} was just deleted") from None
