"""Issue 16, items 4 and 6: no descriptor per demo, resource errors are not corruption, an
upload commits only into the task incarnation it started against, ids are never reused."""

from __future__ import annotations

import errno
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from conftest import make_demo
from test_store import CountingEncoder, as_demo

from retrieval_store import store as store_module
from retrieval_store.store import CORRUPT_PREFIX, RetrievalStore, StoreUnavailable, TaskNotFound

TESTS = Path(__file__).resolve().parent
DEMOS = 40


def open_fds() -> int:
    return len(os.listdir("/proc/self/fd"))


def small_demo(seed: int = 0):
    return as_demo(make_demo(steps=3, size=32, seed=seed))


def filled_store(root: Path, demos: int = DEMOS) -> RetrievalStore:
    store = RetrievalStore(root, CountingEncoder())
    store.load()
    store.put_task("t", "do it")
    for seed in range(demos):
        store.add_demo("t", small_demo(seed))
    return store


def corrupt_entries(root: Path) -> list[Path]:
    return [p for p in root.rglob(f"{CORRUPT_PREFIX}*")]


def test_stored_demos_hold_no_file_descriptors(tmp_path: Path) -> None:
    before = open_fds()
    filled_store(tmp_path)
    after_uploads = open_fds()
    reloaded = RetrievalStore(tmp_path, CountingEncoder())
    reloaded.load()
    assert len(reloaded.get("t").demos) == DEMOS
    assert after_uploads - before < 5, "uploads left descriptors open"
    assert open_fds() - after_uploads < 5, "a reload left a descriptor open per demo"


def test_restart_under_a_low_descriptor_limit_quarantines_nothing(tmp_path: Path) -> None:
    filled_store(tmp_path)
    script = textwrap.dedent(
        f"""
        import os, resource, sys
        sys.path.insert(0, {str(TESTS)!r})
        from test_store import CountingEncoder
        from retrieval_store.store import RetrievalStore, StoreUnavailable
        store = RetrievalStore({str(tmp_path)!r}, CountingEncoder())
        limit = len(os.listdir("/proc/self/fd")) + 12
        resource.setrlimit(resource.RLIMIT_NOFILE, (limit, limit))
        try:
            store.load()
        except StoreUnavailable as exc:
            print("unavailable:", exc)
            sys.exit(3)
        print("demos:", len(store.get("t").demos))
        """
    )
    run = subprocess.run(
        [sys.executable, "-c", script],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=TESTS.parent,
    )
    assert run.returncode in (0, 3), run.stderr
    assert corrupt_entries(tmp_path) == []
    if run.returncode == 0:
        assert f"demos: {DEMOS}" in run.stdout
    again = RetrievalStore(tmp_path, CountingEncoder())
    again.load()
    assert len(again.get("t").demos) == DEMOS


@pytest.mark.parametrize("code", [errno.EMFILE, errno.ENFILE, errno.ENOMEM, errno.ENOSPC])
def test_a_resource_error_at_start_up_is_not_corruption(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, code: int
) -> None:
    filled_store(tmp_path, demos=3)
    real_load = np.load

    def failing_load(path, *args, **kwargs):  # type: ignore[no-untyped-def]
        if str(path).endswith("features.npy"):
            raise OSError(code, os.strerror(code))
        return real_load(path, *args, **kwargs)

    monkeypatch.setattr(store_module.np, "load", failing_load)
    with pytest.raises(StoreUnavailable, match="the data is intact"):
        RetrievalStore(tmp_path, CountingEncoder()).load()
    monkeypatch.undo()
    assert corrupt_entries(tmp_path) == []
    again = RetrievalStore(tmp_path, CountingEncoder())
    again.load()
    assert len(again.get("t").demos) == 3


def test_a_commit_that_fails_after_the_rename_is_rolled_back(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    store = filled_store(tmp_path, demos=1)
    real_fsync_dir = store_module._fsync_dir

    def out_of_descriptors(path: Path) -> None:
        if path.name == "demos":
            raise OSError(errno.EMFILE, os.strerror(errno.EMFILE))
        real_fsync_dir(path)

    monkeypatch.setattr(store_module, "_fsync_dir", out_of_descriptors)
    with pytest.raises(StoreUnavailable, match="open-file limit"):
        store.add_demo("t", small_demo(1))
    monkeypatch.undo()
    assert [d.demo_id for d in store.get("t").demos] == ["demo-000001"]
    reloaded = RetrievalStore(tmp_path, CountingEncoder())
    reloaded.load()
    assert [d.demo_id for d in reloaded.get("t").demos] == ["demo-000001"]  # not resurrected


def test_a_resource_error_while_staging_is_unavailable(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    store = filled_store(tmp_path, demos=0)

    def disk_full(*args, **kwargs):  # type: ignore[no-untyped-def]
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(store_module, "_save_npy", disk_full)
    with pytest.raises(StoreUnavailable, match="free disk space"):
        store.add_demo("t", small_demo())
    assert store.get("t").demos == ()


class RecreatesTheTask(CountingEncoder):
    """Deletes and re-creates task 't' while the first upload is being embedded."""

    def __init__(self) -> None:
        super().__init__()
        self.store: RetrievalStore | None = None
        self.armed = True

    def encode(self, images: np.ndarray) -> np.ndarray:
        if self.armed and self.store is not None:
            self.armed = False
            self.store.delete_task("t")
            self.store.put_task("t", "a new life")
        return super().encode(images)


def test_an_upload_never_lands_in_a_task_recreated_meanwhile(tmp_path: Path) -> None:
    encoder = RecreatesTheTask()
    store = RetrievalStore(tmp_path, encoder)
    store.load()
    store.put_task("t", "first life")
    encoder.store = store
    with pytest.raises(TaskNotFound, match="deleted"):
        store.add_demo("t", small_demo())
    assert store.get("t").info.prompt == "a new life"
    assert store.get("t").demos == ()
    assert not list((tmp_path / "tasks" / "t").glob(f"{store_module.STAGING_PREFIX}*"))


def test_demo_ids_are_never_reused_across_recreations(tmp_path: Path) -> None:
    store = filled_store(tmp_path, demos=2)
    store.delete_task("t")
    store.put_task("t", "again")
    assert store.add_demo("t", small_demo()).demo_id == "demo-000003"
    store.delete_task("t")
    restarted = RetrievalStore(tmp_path, CountingEncoder())
    restarted.load()
    restarted.put_task("t", "and again")
    assert restarted.add_demo("t", small_demo()).demo_id == "demo-000004"


def test_an_idempotency_key_stores_a_demo_once(tmp_path: Path) -> None:
    store = filled_store(tmp_path, demos=0)
    first = store.add_demo("t", small_demo(), idempotency_key="k1", body_digest="d")
    again = store.add_demo("t", small_demo(), idempotency_key="k1", body_digest="d")
    assert again.demo_id == first.demo_id
    restarted = RetrievalStore(tmp_path, CountingEncoder())
    restarted.load()
    assert restarted.find_upload("t", "k1", "d").demo_id == first.demo_id
    assert len(restarted.get("t").demos) == 1


class BrokenStepEncoder:
    """A policy encoder that fails after the other staging jobs have started."""

    encoder_id = "broken-step-encoder"

    def encode_steps(self, images: list[np.ndarray], actions: np.ndarray) -> np.ndarray:
        raise RuntimeError("the policy front end failed")


def test_a_failing_staging_job_stores_nothing_and_leaves_no_staging(tmp_path: Path) -> None:
    # The policy features, the retrieval embedding and the image write run side by side;
    # one failing must not leave the others' files behind or a demo half stored.
    store = RetrievalStore(tmp_path, CountingEncoder(), policy_encoder=BrokenStepEncoder())
    store.load()
    store.put_task("t", "do it")
    with pytest.raises(RuntimeError, match="front end failed"):
        store.add_demo("t", small_demo())
    assert store.get("t").demos == ()
    task_dir = tmp_path / "tasks" / "t"
    assert not list(task_dir.glob(f"{store_module.STAGING_PREFIX}*"))
    assert not list((task_dir / "demos").iterdir())
    reloaded = RetrievalStore(tmp_path, CountingEncoder())
    reloaded.load()
    assert reloaded.get("t").demos == ()


def test_a_stored_demo_reads_back_as_written(tmp_path: Path) -> None:
    store = RetrievalStore(tmp_path, CountingEncoder())
    store.load()
    store.put_task("t", "do it")
    demo = as_demo(make_demo(steps=4, size=40, seed=3))  # resized to the encoder's 32 px
    stored = store.add_demo("t", demo)
    with np.load(store.demo_file("t", stored.demo_id), allow_pickle=False) as npz:
        assert sorted(npz.files) == ["actions", "side_image", "state", "top_image", "wrist_image"]
        np.testing.assert_array_equal(npz["state"], demo.state)
        np.testing.assert_array_equal(npz["actions"], demo.actions)
        for camera in ("top", "side", "wrist"):
            assert npz[f"{camera}_image"].shape[1:] == (*(2 * [store.encoder.image_size]), 3)
