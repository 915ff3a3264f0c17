"""Server settings from RICL_* environment variables (pydantic-settings)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Literal

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from client import schema

REPO_ROOT = Path(__file__).resolve().parent.parent
SHIPPED_CHECKPOINT = REPO_ROOT / "checkpoints" / "ricl-default"

PolicyName = Literal["ricl", "base", "retrieve-and-play"]


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="RICL_", extra="ignore")

    data_dir: Path = Field(Path("data"), description="where tasks and their demos live")
    checkpoint: Path | None = Field(
        None, description="RICL-VLA checkpoint directory; default: the one shipped in the repo"
    )
    policy: PolicyName | None = Field(
        None, description="ricl (default when a checkpoint exists), base, or retrieve-and-play"
    )
    interpolation_lambda: float | None = Field(
        None, gt=0, description="the interpolation layer's lambda; default: the checkpoint's"
    )
    action_head: Literal["tokens", "chunk"] | None = Field(
        None,
        description="the RICL-VLA's action head: tokens (FAST, RICL's layer) or chunk "
        "(regressed, REGENT's interpolation); default: the checkpoint's serve_head",
    )
    hide_joints: bool | None = Field(
        None,
        description="act with the query's joint positions hidden (for networks trained with "
        "state dropout); default: the checkpoint's serve_hide_joints",
    )
    speculative_draft: int = Field(
        32,
        ge=0,
        le=128,
        description="tokens head: speculative decoding, up to this many of the nearest "
        "neighbour's aligned tokens verified per forward pass (same tokens as greedy); 0 = off",
    )
    speculative_min_weight: float | None = Field(
        None,
        ge=0,
        le=1,
        description="speculate only on batches whose every interpolation weight is at least "
        "this (at >= 0.5 the copy always wins, so every draft token is kept; far below, "
        "drafts are rejected and each verification pass costs more than it saves); "
        "default: model.inference.DRAFT_MIN_WEIGHT",
    )
    api_keys: str = Field("", description="comma-separated API keys; empty = no auth")
    encoder: str = Field(
        "efficientnet-lite0", description="image encoder when the policy has no checkpoint"
    )
    encoder_runtime: Literal["auto", "torch", "onnxruntime"] = Field(
        "auto",
        description="what runs the retrieval encoder: onnxruntime (the same features as torch, "
        "faster), torch, or auto (onnxruntime where it is installed and the encoder allows)",
    )
    num_neighbours: int = Field(4, ge=1, le=16, description="k of the k-NN query (RICL uses 4)")
    index_finished_steps: bool | None = Field(
        None,
        description="whether retrieval may return a demo's steps after its last release (the "
        "hand rising away from a finished task); false keeps them out of the index; default: "
        "the checkpoint's serve_index_finished, else as its training retrieval did "
        "(retrieve-and-play: true)",
    )
    retrieval_state_weight: float | None = Field(
        None,
        ge=0,
        description="> 0: the 32 steps nearest by image are ranked by image distance + this x "
        "the L2 distance of the arm's joint positions (radians), so a step that looks alike "
        "from the hand with the arm elsewhere loses out; 0: the image alone; default: the "
        "checkpoint's serve_state_weight (retrieve-and-play: 0)",
    )
    horizon: int = Field(schema.HORIZON, ge=1, le=64)
    inference_workers: int = Field(2, ge=1, le=32, description="batches running at once")
    torch_threads: int = Field(
        1,
        ge=1,
        le=64,
        description="torch intra-op threads (per worker; workers x threads <= cores)",
    )
    max_batch: int = Field(8, ge=1, le=256, description="most queries in one forward pass")
    batch_window_ms: float = Field(
        2.0, ge=0, le=100, description="under load, how long a batch waits to fill up"
    )
    max_queue: int = Field(64, ge=1, description="queued queries before 'server busy'")
    max_message_bytes: int = Field(16 * 2**20, description="largest websocket/HTTP infer body")
    max_demo_bytes: int = Field(512 * 2**20, description="largest demo upload body")
    max_demo_steps: int = Field(schema.MAX_DEMO_STEPS, description="longest demo accepted (steps)")
    max_tasks: int = Field(1000, description="most tasks the server holds")
    max_image_side: int = Field(schema.MAX_IMAGE_SIDE, description="largest image side accepted")
    max_concurrent_uploads: int = Field(
        2,
        ge=1,
        description="demo uploads parsed and stored at once (each holds its body and decoded "
        "frames); more get 503 with Retry-After",
    )
    query_log: int = Field(
        50,
        ge=0,
        le=1000,
        description="answered queries kept per task for the console (GET /v1/tasks/{id}/queries "
        "and its feed); 0 turns the log off",
    )
    header_timeout_s: float = Field(
        10.0,
        gt=0,
        description="seconds a connection may take to send a request's headers (idle "
        "connections are closed after it); enforced by `python -m server`",
    )
    body_timeout_s: float = Field(
        120.0, gt=0, description="seconds a request may take to send its whole body (408 after)"
    )
    max_connections: int = Field(
        256,
        ge=1,
        description="open connections (websockets included) before new ones get 503; "
        "on the gRPC face, concurrent calls before new ones get RESOURCE_EXHAUSTED",
    )
    grpc_port: int = Field(
        50051,
        ge=0,
        le=65535,
        description="port of the gRPC face (ricl.v1, beside the websocket, same engine); 0 = off",
    )
    grpc_host: str = Field("127.0.0.1", description="address the gRPC face binds")

    def keys(self) -> frozenset[str]:
        return frozenset(k.strip() for k in self.api_keys.split(",") if k.strip())

    def resolved_checkpoint(self) -> Path | None:
        if self.checkpoint is not None:
            return self.checkpoint
        return SHIPPED_CHECKPOINT if (SHIPPED_CHECKPOINT / "config.json").exists() else None

    def resolved_policy(self) -> PolicyName:
        if self.policy is not None:
            return self.policy
        return "ricl" if self.resolved_checkpoint() is not None else "retrieve-and-play"

    def limits(self) -> dict[str, int]:
        return {
            "max_message_bytes": self.max_message_bytes,
            "max_demo_bytes": self.max_demo_bytes,
            "max_demo_steps": self.max_demo_steps,
            "max_tasks": self.max_tasks,
            "max_image_side": self.max_image_side,
            "max_batch": self.max_batch,
            "max_queue": self.max_queue,
            "max_connections": self.max_connections,
            "max_concurrent_uploads": self.max_concurrent_uploads,
        }


# The clients read their one key from RICL_API_KEY; the server reads its list from
# RICL_API_KEYS. A server started with only the clients' name would run open.
CLIENT_KEY_VARIABLE = "RICL_API_KEY"
SERVER_KEYS_VARIABLE = "RICL_API_KEYS"


def misnamed_key_warning(environ: Mapping[str, str]) -> str | None:
    """A warning when the clients' variable is set for the server but the server's is not."""
    if environ.get(CLIENT_KEY_VARIABLE) and not environ.get(SERVER_KEYS_VARIABLE):
        return (
            f"{CLIENT_KEY_VARIABLE} is set but {SERVER_KEYS_VARIABLE} is not: the server reads "
            f"its keys from {SERVER_KEYS_VARIABLE} (comma-separated) and is running WITHOUT "
            f"auth; {CLIENT_KEY_VARIABLE} is the clients' variable"
        )
    return None
