from google.protobuf import struct_pb2 as _struct_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Tensor(_message.Message):
    __slots__ = ("dtype", "shape", "data")
    DTYPE_FIELD_NUMBER: _ClassVar[int]
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    dtype: str
    shape: _containers.RepeatedScalarFieldContainer[int]
    data: bytes
    def __init__(self, dtype: _Optional[str] = ..., shape: _Optional[_Iterable[int]] = ..., data: _Optional[bytes] = ...) -> None: ...

class InfoRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class Limits(_message.Message):
    __slots__ = ("max_message_bytes", "max_demo_bytes", "max_demo_steps", "max_tasks", "max_image_side", "max_batch", "max_queue", "max_connections", "max_concurrent_uploads")
    MAX_MESSAGE_BYTES_FIELD_NUMBER: _ClassVar[int]
    MAX_DEMO_BYTES_FIELD_NUMBER: _ClassVar[int]
    MAX_DEMO_STEPS_FIELD_NUMBER: _ClassVar[int]
    MAX_TASKS_FIELD_NUMBER: _ClassVar[int]
    MAX_IMAGE_SIDE_FIELD_NUMBER: _ClassVar[int]
    MAX_BATCH_FIELD_NUMBER: _ClassVar[int]
    MAX_QUEUE_FIELD_NUMBER: _ClassVar[int]
    MAX_CONNECTIONS_FIELD_NUMBER: _ClassVar[int]
    MAX_CONCURRENT_UPLOADS_FIELD_NUMBER: _ClassVar[int]
    max_message_bytes: int
    max_demo_bytes: int
    max_demo_steps: int
    max_tasks: int
    max_image_side: int
    max_batch: int
    max_queue: int
    max_connections: int
    max_concurrent_uploads: int
    def __init__(self, max_message_bytes: _Optional[int] = ..., max_demo_bytes: _Optional[int] = ..., max_demo_steps: _Optional[int] = ..., max_tasks: _Optional[int] = ..., max_image_side: _Optional[int] = ..., max_batch: _Optional[int] = ..., max_queue: _Optional[int] = ..., max_connections: _Optional[int] = ..., max_concurrent_uploads: _Optional[int] = ...) -> None: ...

class ServerInfo(_message.Message):
    __slots__ = ("server", "version", "policy", "cameras", "image_size", "state_dim", "action_dim", "horizon", "num_neighbours", "encoder", "limits", "auth", "metadata")
    SERVER_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    POLICY_FIELD_NUMBER: _ClassVar[int]
    CAMERAS_FIELD_NUMBER: _ClassVar[int]
    IMAGE_SIZE_FIELD_NUMBER: _ClassVar[int]
    STATE_DIM_FIELD_NUMBER: _ClassVar[int]
    ACTION_DIM_FIELD_NUMBER: _ClassVar[int]
    HORIZON_FIELD_NUMBER: _ClassVar[int]
    NUM_NEIGHBOURS_FIELD_NUMBER: _ClassVar[int]
    ENCODER_FIELD_NUMBER: _ClassVar[int]
    LIMITS_FIELD_NUMBER: _ClassVar[int]
    AUTH_FIELD_NUMBER: _ClassVar[int]
    METADATA_FIELD_NUMBER: _ClassVar[int]
    server: str
    version: str
    policy: str
    cameras: _containers.RepeatedScalarFieldContainer[str]
    image_size: int
    state_dim: int
    action_dim: int
    horizon: int
    num_neighbours: int
    encoder: str
    limits: Limits
    auth: bool
    metadata: _struct_pb2.Struct
    def __init__(self, server: _Optional[str] = ..., version: _Optional[str] = ..., policy: _Optional[str] = ..., cameras: _Optional[_Iterable[str]] = ..., image_size: _Optional[int] = ..., state_dim: _Optional[int] = ..., action_dim: _Optional[int] = ..., horizon: _Optional[int] = ..., num_neighbours: _Optional[int] = ..., encoder: _Optional[str] = ..., limits: _Optional[_Union[Limits, _Mapping]] = ..., auth: _Optional[bool] = ..., metadata: _Optional[_Union[_struct_pb2.Struct, _Mapping]] = ...) -> None: ...

class Observation(_message.Message):
    __slots__ = ("arrays", "prompt", "task")
    class ArraysEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: Tensor
        def __init__(self, key: _Optional[str] = ..., value: _Optional[_Union[Tensor, _Mapping]] = ...) -> None: ...
    ARRAYS_FIELD_NUMBER: _ClassVar[int]
    PROMPT_FIELD_NUMBER: _ClassVar[int]
    TASK_FIELD_NUMBER: _ClassVar[int]
    arrays: _containers.MessageMap[str, Tensor]
    prompt: str
    task: str
    def __init__(self, arrays: _Optional[_Mapping[str, Tensor]] = ..., prompt: _Optional[str] = ..., task: _Optional[str] = ...) -> None: ...

class Neighbour(_message.Message):
    __slots__ = ("demo_id", "step", "distance")
    DEMO_ID_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    DISTANCE_FIELD_NUMBER: _ClassVar[int]
    demo_id: str
    step: int
    distance: float
    def __init__(self, demo_id: _Optional[str] = ..., step: _Optional[int] = ..., distance: _Optional[float] = ...) -> None: ...

class ServerTiming(_message.Message):
    __slots__ = ("infer_ms", "queue_ms", "encode_ms", "retrieval_ms", "policy_ms", "batch_size", "prev_total_ms")
    INFER_MS_FIELD_NUMBER: _ClassVar[int]
    QUEUE_MS_FIELD_NUMBER: _ClassVar[int]
    ENCODE_MS_FIELD_NUMBER: _ClassVar[int]
    RETRIEVAL_MS_FIELD_NUMBER: _ClassVar[int]
    POLICY_MS_FIELD_NUMBER: _ClassVar[int]
    BATCH_SIZE_FIELD_NUMBER: _ClassVar[int]
    PREV_TOTAL_MS_FIELD_NUMBER: _ClassVar[int]
    infer_ms: float
    queue_ms: float
    encode_ms: float
    retrieval_ms: float
    policy_ms: float
    batch_size: int
    prev_total_ms: float
    def __init__(self, infer_ms: _Optional[float] = ..., queue_ms: _Optional[float] = ..., encode_ms: _Optional[float] = ..., retrieval_ms: _Optional[float] = ..., policy_ms: _Optional[float] = ..., batch_size: _Optional[int] = ..., prev_total_ms: _Optional[float] = ...) -> None: ...

class ActionChunk(_message.Message):
    __slots__ = ("actions", "task", "policy", "neighbours", "server_timing", "interpolation_weight", "warnings", "action_head", "decode_ok", "decode_problem", "action_tokens", "neighbours_used", "differs_from_neighbour", "context_gate")
    ACTIONS_FIELD_NUMBER: _ClassVar[int]
    TASK_FIELD_NUMBER: _ClassVar[int]
    POLICY_FIELD_NUMBER: _ClassVar[int]
    NEIGHBOURS_FIELD_NUMBER: _ClassVar[int]
    SERVER_TIMING_FIELD_NUMBER: _ClassVar[int]
    INTERPOLATION_WEIGHT_FIELD_NUMBER: _ClassVar[int]
    WARNINGS_FIELD_NUMBER: _ClassVar[int]
    ACTION_HEAD_FIELD_NUMBER: _ClassVar[int]
    DECODE_OK_FIELD_NUMBER: _ClassVar[int]
    DECODE_PROBLEM_FIELD_NUMBER: _ClassVar[int]
    ACTION_TOKENS_FIELD_NUMBER: _ClassVar[int]
    NEIGHBOURS_USED_FIELD_NUMBER: _ClassVar[int]
    DIFFERS_FROM_NEIGHBOUR_FIELD_NUMBER: _ClassVar[int]
    CONTEXT_GATE_FIELD_NUMBER: _ClassVar[int]
    actions: Tensor
    task: str
    policy: str
    neighbours: _containers.RepeatedCompositeFieldContainer[Neighbour]
    server_timing: ServerTiming
    interpolation_weight: float
    warnings: _containers.RepeatedScalarFieldContainer[str]
    action_head: str
    decode_ok: bool
    decode_problem: str
    action_tokens: int
    neighbours_used: int
    differs_from_neighbour: float
    context_gate: float
    def __init__(self, actions: _Optional[_Union[Tensor, _Mapping]] = ..., task: _Optional[str] = ..., policy: _Optional[str] = ..., neighbours: _Optional[_Iterable[_Union[Neighbour, _Mapping]]] = ..., server_timing: _Optional[_Union[ServerTiming, _Mapping]] = ..., interpolation_weight: _Optional[float] = ..., warnings: _Optional[_Iterable[str]] = ..., action_head: _Optional[str] = ..., decode_ok: _Optional[bool] = ..., decode_problem: _Optional[str] = ..., action_tokens: _Optional[int] = ..., neighbours_used: _Optional[int] = ..., differs_from_neighbour: _Optional[float] = ..., context_gate: _Optional[float] = ...) -> None: ...

class PutTaskRequest(_message.Message):
    __slots__ = ("task_id", "prompt", "description")
    TASK_ID_FIELD_NUMBER: _ClassVar[int]
    PROMPT_FIELD_NUMBER: _ClassVar[int]
    DESCRIPTION_FIELD_NUMBER: _ClassVar[int]
    task_id: str
    prompt: str
    description: str
    def __init__(self, task_id: _Optional[str] = ..., prompt: _Optional[str] = ..., description: _Optional[str] = ...) -> None: ...

class TaskRef(_message.Message):
    __slots__ = ("task_id",)
    TASK_ID_FIELD_NUMBER: _ClassVar[int]
    task_id: str
    def __init__(self, task_id: _Optional[str] = ...) -> None: ...

class DemoRef(_message.Message):
    __slots__ = ("task_id", "demo_id")
    TASK_ID_FIELD_NUMBER: _ClassVar[int]
    DEMO_ID_FIELD_NUMBER: _ClassVar[int]
    task_id: str
    demo_id: str
    def __init__(self, task_id: _Optional[str] = ..., demo_id: _Optional[str] = ...) -> None: ...

class ListTasksRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class IndexInfo(_message.Message):
    __slots__ = ("type", "dim", "rows", "sketch_dim", "candidates")
    TYPE_FIELD_NUMBER: _ClassVar[int]
    DIM_FIELD_NUMBER: _ClassVar[int]
    ROWS_FIELD_NUMBER: _ClassVar[int]
    SKETCH_DIM_FIELD_NUMBER: _ClassVar[int]
    CANDIDATES_FIELD_NUMBER: _ClassVar[int]
    type: str
    dim: int
    rows: int
    sketch_dim: int
    candidates: int
    def __init__(self, type: _Optional[str] = ..., dim: _Optional[int] = ..., rows: _Optional[int] = ..., sketch_dim: _Optional[int] = ..., candidates: _Optional[int] = ...) -> None: ...

class Task(_message.Message):
    __slots__ = ("task_id", "prompt", "description", "created_at", "num_demos", "num_steps", "index")
    TASK_ID_FIELD_NUMBER: _ClassVar[int]
    PROMPT_FIELD_NUMBER: _ClassVar[int]
    DESCRIPTION_FIELD_NUMBER: _ClassVar[int]
    CREATED_AT_FIELD_NUMBER: _ClassVar[int]
    NUM_DEMOS_FIELD_NUMBER: _ClassVar[int]
    NUM_STEPS_FIELD_NUMBER: _ClassVar[int]
    INDEX_FIELD_NUMBER: _ClassVar[int]
    task_id: str
    prompt: str
    description: str
    created_at: float
    num_demos: int
    num_steps: int
    index: IndexInfo
    def __init__(self, task_id: _Optional[str] = ..., prompt: _Optional[str] = ..., description: _Optional[str] = ..., created_at: _Optional[float] = ..., num_demos: _Optional[int] = ..., num_steps: _Optional[int] = ..., index: _Optional[_Union[IndexInfo, _Mapping]] = ...) -> None: ...

class TaskList(_message.Message):
    __slots__ = ("tasks",)
    TASKS_FIELD_NUMBER: _ClassVar[int]
    tasks: _containers.RepeatedCompositeFieldContainer[Task]
    def __init__(self, tasks: _Optional[_Iterable[_Union[Task, _Mapping]]] = ...) -> None: ...

class Deleted(_message.Message):
    __slots__ = ("task_id", "demo_id")
    TASK_ID_FIELD_NUMBER: _ClassVar[int]
    DEMO_ID_FIELD_NUMBER: _ClassVar[int]
    task_id: str
    demo_id: str
    def __init__(self, task_id: _Optional[str] = ..., demo_id: _Optional[str] = ...) -> None: ...

class DemoHeader(_message.Message):
    __slots__ = ("task_id", "idempotency_key", "steps")
    TASK_ID_FIELD_NUMBER: _ClassVar[int]
    IDEMPOTENCY_KEY_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    task_id: str
    idempotency_key: str
    steps: int
    def __init__(self, task_id: _Optional[str] = ..., idempotency_key: _Optional[str] = ..., steps: _Optional[int] = ...) -> None: ...

class DemoSteps(_message.Message):
    __slots__ = ("arrays",)
    class ArraysEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: Tensor
        def __init__(self, key: _Optional[str] = ..., value: _Optional[_Union[Tensor, _Mapping]] = ...) -> None: ...
    ARRAYS_FIELD_NUMBER: _ClassVar[int]
    arrays: _containers.MessageMap[str, Tensor]
    def __init__(self, arrays: _Optional[_Mapping[str, Tensor]] = ...) -> None: ...

class DemoUpload(_message.Message):
    __slots__ = ("header", "steps")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    header: DemoHeader
    steps: DemoSteps
    def __init__(self, header: _Optional[_Union[DemoHeader, _Mapping]] = ..., steps: _Optional[_Union[DemoSteps, _Mapping]] = ...) -> None: ...

class StoredDemo(_message.Message):
    __slots__ = ("task_id", "demo_id", "steps", "created_at")
    TASK_ID_FIELD_NUMBER: _ClassVar[int]
    DEMO_ID_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    CREATED_AT_FIELD_NUMBER: _ClassVar[int]
    task_id: str
    demo_id: str
    steps: int
    created_at: float
    def __init__(self, task_id: _Optional[str] = ..., demo_id: _Optional[str] = ..., steps: _Optional[int] = ..., created_at: _Optional[float] = ...) -> None: ...

class DemoSummary(_message.Message):
    __slots__ = ("demo_id", "steps", "created_at")
    DEMO_ID_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    CREATED_AT_FIELD_NUMBER: _ClassVar[int]
    demo_id: str
    steps: int
    created_at: float
    def __init__(self, demo_id: _Optional[str] = ..., steps: _Optional[int] = ..., created_at: _Optional[float] = ...) -> None: ...

class DemoList(_message.Message):
    __slots__ = ("task_id", "demos")
    TASK_ID_FIELD_NUMBER: _ClassVar[int]
    DEMOS_FIELD_NUMBER: _ClassVar[int]
    task_id: str
    demos: _containers.RepeatedCompositeFieldContainer[DemoSummary]
    def __init__(self, task_id: _Optional[str] = ..., demos: _Optional[_Iterable[_Union[DemoSummary, _Mapping]]] = ...) -> None: ...
