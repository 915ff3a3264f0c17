"""The retrieval store on its own: persistence, atomicity, concurrency, k-NN order."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from conftest import make_demo
from doubles import TinyEncoder

from client import schema
from retrieval_store.demo import DemoError, action_chunk, unfinished_steps, validate_demo
from retrieval_store.images import resize_with_pad
from retrieval_store.store import (
    STAGING_PREFIX,
    InvalidTaskId,
    RetrievalStore,
    TaskNotFound,
)


class CountingEncoder(TinyEncoder):
    """tests/doubles.py's cheap deterministic encoder (4 tokens x 8), named, counting its calls."""

    def __init__(self, name: str = "counting") -> None:
        super().__init__(image_size=32)
        self.encoder_id = name
        self.calls = 0

    def encode(self, images: np.ndarray) -> np.ndarray:
        self.calls += 1
        return super().encode(images)


QUERY_DIM = 4 * 8


def as_demo(raw: dict):
    return validate_demo(
        raw[schema.TOP_IMAGE],
        raw[schema.SIDE_IMAGE],
        raw[schema.WRIST_IMAGE],
        raw[schema.STATE],
        raw[schema.ACTIONS],
    )


@pytest.fixture
def store(tmp_path: Path) -> RetrievalStore:
    store = RetrievalStore(tmp_path, CountingEncoder())
    store.load()
    store.put_task("t", "do it")
    return store


def test_query_returns_nearest_first_with_padded_chunks(store: RetrievalStore) -> None:
    raws = [make_demo(steps=6, size=32, seed=s) for s in range(3)]
    for raw in raws:
        store.add_demo("t", as_demo(raw))
    encoder = store.encoder
    query = encoder.encode(raws[1][schema.TOP_IMAGE][5:6]).reshape(1, -1)
    found = store.get("t").query(query, k=4)[0]
    assert (found[0].demo_id, found[0].step) == ("demo-000002", 5)
    assert found[0].distance == pytest.approx(0.0, abs=0.01)  # features stored as float16
    assert [n.distance for n in found] == sorted(n.distance for n in found)
    np.testing.assert_array_equal(found[0].actions, action_chunk(raws[1][schema.ACTIONS], 5, 15))
    assert found[0].actions[1:, :7].sum() == 0  # past the end: zero joint velocity
    assert (found[0].actions[1:, 7] == raws[1][schema.ACTIONS][-1, 7]).all()
    assert found[0].features.shape == (4, 8)  # the top camera's retrieval features
    assert found[0].policy_features is None  # no policy encoder given


def test_unfinished_steps_end_at_the_last_release() -> None:
    def gripper(*commands: int) -> np.ndarray:
        actions = np.zeros((len(commands), 8), np.float32)
        actions[:, schema.GRIPPER_INDEX] = commands
        return actions

    assert unfinished_steps(gripper(0, 0, 1, 1, 0, 0, 0)) == 5  # up to the step that opens
    assert unfinished_steps(gripper(0, 1, 0, 0, 1, 1, 0, 0)) == 7  # the second release
    assert unfinished_steps(gripper(1, 1, 1, 1)) == 4  # a push: never released
    assert unfinished_steps(gripper(0, 0, 1, 1)) == 4  # closed at the end: nothing finished


def test_an_index_without_finished_steps_never_returns_them(tmp_path: Path) -> None:
    store = RetrievalStore(tmp_path, CountingEncoder(), index_finished=False)
    store.load()
    store.put_task("t", "p")
    raw = make_demo(steps=10, size=32, seed=4)
    raw[schema.ACTIONS][:, 7] = [0, 0, 1, 1, 1, 1, 0, 0, 0, 0]  # released at step 6
    store.add_demo("t", as_demo(raw))
    buffer = store.get("t")
    assert len(buffer.index) == 7 and buffer.num_steps == 10
    # a query at a finished step gets the nearest unfinished one, its chunk from the demo
    query = store.encoder.encode(raw[schema.TOP_IMAGE][9:10]).reshape(1, -1)
    found = buffer.query(query, k=10)[0]
    assert sorted(n.step for n in found) == list(range(7))
    assert found[0].step == 6
    np.testing.assert_array_equal(found[0].actions, action_chunk(raw[schema.ACTIONS], 6, 15))
    # the same demo in a store that indexes every step still returns step 9
    every = RetrievalStore(tmp_path, CountingEncoder())
    every.load()
    assert every.get("t").query(query, k=1)[0][0].step == 9


def test_a_state_weighted_query_prefers_the_step_with_the_arm_where_the_robots_is(
    tmp_path: Path,
) -> None:
    """Two demos whose frames look the same: by the image alone the query's twin wins; with
    the state weight, the step whose joint positions are the query's does, and its distance
    is still the image distance."""
    store = RetrievalStore(tmp_path, CountingEncoder())
    store.load()
    store.put_task("t", "p")
    raw = make_demo(steps=6, size=32, seed=1)
    elsewhere = {k: v.copy() for k, v in raw.items()}
    elsewhere[schema.STATE][:, :7] += 1.0  # the arm 1 rad away at every joint
    store.add_demo("t", as_demo(elsewhere))  # demo 1: the query's own frames, arm elsewhere
    nearby = {k: v.copy() for k, v in raw.items()}
    nearby[schema.TOP_IMAGE] = np.clip(raw[schema.TOP_IMAGE].astype(int) + 8, 0, 255).astype(
        np.uint8
    )  # demo 2: frames a little brighter, the arm where the query's is
    store.add_demo("t", as_demo(nearby))
    buffer = store.get("t")
    query = store.encoder.encode(raw[schema.TOP_IMAGE][3:4]).reshape(1, -1)
    state = raw[schema.STATE][3:4]
    by_image = buffer.query(query, k=1, states=state)[0][0]
    assert (by_image.demo_id, by_image.step) == ("demo-000001", 3)
    assert by_image.distance == pytest.approx(0.0, abs=1e-2)  # float16 features
    weighted = buffer.query(query, k=2, states=state, state_weight=5.0)[0]
    assert (weighted[0].demo_id, weighted[0].step) == ("demo-000002", 3)
    image_only = buffer.query(query, k=2)[0]
    twin = next(n for n in image_only if n.demo_id == "demo-000002" and n.step == 3)
    assert weighted[0].distance == pytest.approx(twin.distance) and twin.distance > 0
    np.testing.assert_array_equal(weighted[0].state, nearby[schema.STATE][3])


class MeanColourSteps:
    """A StepEncoder test double: per camera, the frame's mean colour (3 values)."""

    def __init__(self, name: str = "mean-colour") -> None:
        self.encoder_id = name
        self.calls = 0

    def encode_steps(self, images: list[np.ndarray], actions: np.ndarray) -> np.ndarray:
        self.calls += 1
        return np.stack([im.mean(axis=(1, 2)) for im in images], axis=1).astype(np.float16)


def test_policy_features_are_stored_and_retrieved(tmp_path: Path) -> None:
    steps = MeanColourSteps()
    store = RetrievalStore(tmp_path, CountingEncoder(), policy_encoder=steps)
    store.load()
    store.put_task("t", "p")
    raw = make_demo(steps=5, size=32, seed=3)
    store.add_demo("t", as_demo(raw))
    query = store.encoder.encode(raw[schema.TOP_IMAGE][2:3]).reshape(1, -1)
    nearest = store.get("t").query(query, k=1)[0][0]
    assert nearest.step == 2
    expected = raw[schema.WRIST_IMAGE][2].mean(axis=(0, 1))
    np.testing.assert_allclose(nearest.policy_features[2], expected, rtol=1e-2)
    assert nearest.policy_features.shape == (3, 3)


def test_policy_encoder_change_recomputes_its_features_only(tmp_path: Path) -> None:
    first = RetrievalStore(tmp_path, CountingEncoder("enc"), policy_encoder=MeanColourSteps("a"))
    first.load()
    first.put_task("t", "p")
    first.add_demo("t", as_demo(make_demo(steps=4, size=32)))
    retrieval, policy = CountingEncoder("enc"), MeanColourSteps("b")
    RetrievalStore(tmp_path, retrieval, policy_encoder=policy).load()
    assert (retrieval.calls, policy.calls) == (0, 1)
    again = MeanColourSteps("b")
    RetrievalStore(tmp_path, CountingEncoder("enc"), policy_encoder=again).load()
    assert again.calls == 0  # recorded in meta.json


def test_features_of_every_camera_written_before_v3_are_cut_to_the_top(tmp_path: Path) -> None:
    store = RetrievalStore(tmp_path, CountingEncoder())
    store.load()
    store.put_task("t", "p")
    raw = make_demo(steps=4, size=32)
    stored = store.add_demo("t", as_demo(raw))
    demo_dir = tmp_path / "tasks" / "t" / "demos" / stored.demo_id
    top = np.load(demo_dir / "features.npy")
    old_layout = np.stack([top, top + 1, top + 2], axis=1)  # (T, 3 cameras, tokens, dim)
    np.save(demo_dir / "features.npy", old_layout)
    reloaded = RetrievalStore(tmp_path, CountingEncoder())
    reloaded.load()
    np.testing.assert_array_equal(reloaded.get("t").demos[0].features, top)
    assert np.load(demo_dir / "features.npy").shape == top.shape


def test_reload_after_restart_and_leftovers_ignored(tmp_path: Path) -> None:
    store = RetrievalStore(tmp_path, CountingEncoder())
    store.load()
    store.put_task("t", "do it")
    store.add_demo("t", as_demo(make_demo(steps=5, size=32)))
    task_dir = tmp_path / "tasks" / "t"
    (task_dir / f"{STAGING_PREFIX}crashed").mkdir()  # an upload killed mid-write
    half = task_dir / "demos" / "demo-000009"  # a demo dir with no meta.json
    half.mkdir()
    (tmp_path / "tasks" / f"{STAGING_PREFIX}newtask").mkdir()

    again = RetrievalStore(tmp_path, CountingEncoder())
    again.load()
    assert again.task_ids() == ["t"]
    assert [d.demo_id for d in again.get("t").demos] == ["demo-000001"]
    assert not (task_dir / f"{STAGING_PREFIX}crashed").exists()


def test_encoder_change_reembeds_from_stored_images(tmp_path: Path) -> None:
    store = RetrievalStore(tmp_path, CountingEncoder("old"))
    store.load()
    store.put_task("t", "p")
    store.add_demo("t", as_demo(make_demo(steps=4, size=32)))
    new_encoder = CountingEncoder("new")
    again = RetrievalStore(tmp_path, new_encoder)
    again.load()
    assert new_encoder.calls > 0
    third = CountingEncoder("new")
    RetrievalStore(tmp_path, third).load()
    assert third.calls == 0  # features were rewritten for "new"


def test_concurrent_uploads_and_queries(store: RetrievalStore) -> None:
    raws = [make_demo(steps=5, size=32, seed=s) for s in range(8)]
    errors: list[BaseException] = []
    stop = threading.Event()
    query = np.zeros((1, QUERY_DIM), np.float32)

    def upload(raw: dict) -> None:
        try:
            store.add_demo("t", as_demo(raw))
        except BaseException as exc:
            errors.append(exc)

    def read() -> None:
        while not stop.is_set():
            buffer = store.get("t")
            hits = buffer.query(query, k=4)[0] if buffer.demos else []
            if len(hits) != min(4, buffer.num_steps):
                errors.append(AssertionError("a query saw a half-built buffer"))

    readers = [threading.Thread(target=read) for _ in range(2)]
    writers = [threading.Thread(target=upload, args=(raw,)) for raw in raws]
    for thread in readers + writers:
        thread.start()
    for thread in writers:
        thread.join()
    stop.set()
    for thread in readers:
        thread.join()
    assert errors == []
    ids = sorted(d.demo_id for d in store.get("t").demos)
    assert ids == [f"demo-{n:06d}" for n in range(1, 9)]


def test_task_deleted_while_querying_keeps_old_buffer_usable(store: RetrievalStore) -> None:
    store.add_demo("t", as_demo(make_demo(steps=5, size=32)))
    held = store.get("t")
    store.delete_task("t")
    assert len(held.query(np.zeros((1, QUERY_DIM), np.float32), k=2)[0]) == 2
    with pytest.raises(TaskNotFound):
        store.get("t")


def test_validation_messages() -> None:
    raw = make_demo(steps=4, size=32)
    with pytest.raises(DemoError, match="T = 0"):
        validate_demo(*(raw[k][:0] for k in schema.DEMO_KEYS))
    with pytest.raises(InvalidTaskId, match="no slashes"):
        RetrievalStore(Path("/nonexistent"), CountingEncoder()).put_task("../x", "p")


def test_resize_with_pad_keeps_aspect() -> None:
    image = np.full((40, 80, 3), 200, np.uint8)
    out = resize_with_pad(image, 32)
    assert out.shape == (32, 32, 3)
    assert (out[:8] == 0).all() and (out[-8:] == 0).all()  # letterbox bars
    assert (out[9:23] == 200).all()


@pytest.mark.parametrize(
    ("shape", "target"), [((224, 224), 160), ((180, 320), 160), ((6, 9), 8), ((50, 100), 160)]
)
def test_resize_is_torch_bilinear_to_within_one_grey_level(
    shape: tuple[int, int], target: int
) -> None:
    """The store's numpy resize against torch's bilinear (half-pixel centres, no antialias):
    the same interpolation, computed independently; rounding may differ by one level.
    (Scales from 1/2 up: below it a box filter runs first, as torch has none.)"""
    import torch
    import torch.nn.functional as F

    rng = np.random.default_rng(sum(shape) + target)
    image = rng.integers(0, 256, (*shape, 3), dtype=np.uint8)
    out = resize_with_pad(image, target)
    scale = target / max(shape)
    new_h, new_w = max(1, round(shape[0] * scale)), max(1, round(shape[1] * scale))
    reference = (
        F.interpolate(
            torch.from_numpy(image).permute(2, 0, 1)[None].double(),
            size=(new_h, new_w),
            mode="bilinear",
            align_corners=False,
        )[0]
        .permute(1, 2, 0)
        .round()
        .clamp(0, 255)
        .numpy()
    )
    top, left = (target - new_h) // 2, (target - new_w) // 2
    inside = out[top : top + new_h, left : left + new_w].astype(np.float64)
    assert np.abs(inside - reference).max() <= 1
    assert (inside == reference).mean() > 0.999
    assert not out[:top].any() and not out[top + new_h :].any()  # the letterbox stays black


def test_demo_ids_are_never_reused(tmp_path: Path) -> None:
    store = RetrievalStore(tmp_path, CountingEncoder())
    store.load()
    store.put_task("t", "p")
    for _ in range(2):
        store.add_demo("t", as_demo(make_demo(steps=3, size=32)))
    store.delete_demo("t", "demo-000002")
    assert store.add_demo("t", as_demo(make_demo(steps=3, size=32))).demo_id == "demo-000003"
    store.put_task("t", "new prompt")  # an update keeps the counter
    again = RetrievalStore(tmp_path, CountingEncoder())
    again.load()
    assert again.add_demo("t", as_demo(make_demo(steps=3, size=32))).demo_id == "demo-000004"

    # A crash after a demo's rename but before the counter's update: the counter catches up.
    task_json = tmp_path / "tasks" / "t" / "task.json"
    task_json.write_text(task_json.read_text().replace('"next_demo": 5', '"next_demo": 1'))
    third = RetrievalStore(tmp_path, CountingEncoder())
    third.load()
    assert third.add_demo("t", as_demo(make_demo(steps=3, size=32))).demo_id == "demo-000005"


def test_task_ids_must_match_whole(store: RetrievalStore, tmp_path: Path) -> None:
    """`re.match` with '$' let a trailing newline through, in ids and in start-up's scan."""
    with pytest.raises(InvalidTaskId):
        store.put_task("cube\n", "p")
    (tmp_path / "tasks" / "cube\n" / "demos").mkdir(parents=True)
    (tmp_path / "tasks" / "cube\n" / "task.json").write_text('{"prompt": "p"}')
    reloaded = RetrievalStore(tmp_path, CountingEncoder())
    reloaded.load()
    assert reloaded.task_ids() == ["t"]


def test_naming_unknown_tasks_leaves_no_lock_behind(store: RetrievalStore) -> None:
    for number in range(50):
        with pytest.raises(TaskNotFound):
            store.delete_task(f"no-such-task-{number}")
        with pytest.raises(TaskNotFound):
            store.delete_demo(f"no-such-task-{number}", "demo-000001")
    store.add_demo("t", as_demo(make_demo(steps=3, size=32)))
    store.delete_task("t")
    assert len(store._task_locks) == 0


def test_a_task_lock_is_shared_while_anyone_waits_for_it(store: RetrievalStore) -> None:
    """The lock is dropped only when its last user lets go: a waiter never gets a fresh
    lock of its own while another thread holds the task's."""
    locks = store._task_locks
    inside, release, second_in = threading.Event(), threading.Event(), threading.Event()

    def first() -> None:
        with locks.hold("t"):
            inside.set()
            release.wait(timeout=30)

    def second() -> None:
        with locks.hold("t"):
            second_in.set()

    threads = [threading.Thread(target=first), threading.Thread(target=second)]
    threads[0].start()
    assert inside.wait(timeout=30)
    threads[1].start()
    _wait_for(lambda: locks._locks["t"][1] == 2)  # the second has joined the first's lock
    assert not second_in.is_set()
    release.set()
    for thread in threads:
        thread.join(timeout=30)
    assert second_in.is_set() and len(locks) == 0


def _wait_for(condition: Callable[[], bool], timeout_s: float = 30.0) -> None:
    """Poll a condition another thread makes true; the timeout only stops a hang."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, "condition never became true"
        time.sleep(0.001)


class WristEncoder(CountingEncoder):
    """The counting encoder, embedding the wrist camera for retrieval (as model.encoders'
    OnCamera does for a spec ending in /wrist)."""

    camera = "wrist"


def test_an_encoder_on_the_wrist_camera_is_given_the_wrist_frames(tmp_path: Path) -> None:
    raws = [make_demo(steps=6, size=32, seed=s) for s in range(2)]
    store = RetrievalStore(tmp_path, WristEncoder("wrist-encoder"))
    store.load()
    store.put_task("t", "p")
    for raw in raws:
        store.add_demo("t", as_demo(raw))
    encoder = store.encoder
    by_wrist = encoder.encode(raws[1][schema.WRIST_IMAGE][4:5]).reshape(1, -1)
    found = store.get("t").query(by_wrist, k=1)[0][0]
    assert (found.demo_id, found.step) == ("demo-000002", 4)
    assert found.distance == pytest.approx(0.0, abs=0.01)
    by_top = encoder.encode(raws[1][schema.TOP_IMAGE][4:5]).reshape(1, -1)
    assert store.get("t").query(by_top, k=1)[0][0].distance > 0.05  # not what was embedded
    # Reloaded under the top camera's encoder (another id), every demo is embedded anew from
    # its stored top frames; back on the wrist one, from the wrist frames again.
    for other, query in ((CountingEncoder("top-encoder"), by_top), (encoder, by_wrist)):
        reloaded = RetrievalStore(tmp_path, other)
        reloaded.load()
        nearest = reloaded.get("t").query(query, k=1)[0][0]
        assert (nearest.demo_id, nearest.step) == ("demo-000002", 4)
        assert nearest.distance == pytest.approx(0.0, abs=0.01)


def test_training_embeds_a_demo_exactly_as_the_store_does(tmp_path: Path) -> None:
    """model.data.encode_retrieval (what training retrieves by) and the store's upload share
    one batched embedding: the same float16 features for the same frames, across batches."""
    from model.data import encode_retrieval
    from retrieval_store.encoder import retrieval_embedding

    raw = make_demo(steps=11, size=32, seed=3)
    store = RetrievalStore(tmp_path, CountingEncoder(), encode_batch=4)  # 3 batches
    store.load()
    store.put_task("t", "p")
    store.add_demo("t", as_demo(raw))
    stored = store.get("t").demos[0].features
    assert store.encoder.calls == 3
    trained = encode_retrieval({"top": raw[schema.TOP_IMAGE]}, CountingEncoder())
    assert trained.dtype == np.float16 and trained.shape == (11, QUERY_DIM)
    np.testing.assert_array_equal(retrieval_embedding(stored).astype(np.float16), trained)
