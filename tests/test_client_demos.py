"""Demo files: our npz format, task directories, RICL's processed_demo.npz importer."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from client import schema
from client.demos import (
    DemoFormatError,
    check_task_id,
    iter_task_dirs,
    load_demo,
    load_ricl_demo,
    load_task_dir,
    observation_at,
    ricl_demo_paths,
    ricl_prompt_from_folder,
    save_demo,
    validate_demo,
    write_task_file,
)


def tiny_demo(steps: int = 5, size: int = 16, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        **{
            key: rng.integers(0, 255, (steps, size, size, 3), dtype=np.uint8)
            for key in schema.IMAGE_KEYS
        },
        schema.STATE: rng.uniform(-1, 1, (steps, 8)),
        schema.ACTIONS: rng.uniform(-1, 1, (steps, 8)),
    }


def ricl_npz(path: Path, steps: int = 4, prompt: str | None = None, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    arrays = {
        name: rng.integers(0, 255, (steps, 224, 224, 3), dtype=np.uint8)
        for name in ("top_image", "right_image", "wrist_image")
    }
    arrays["state"] = rng.uniform(-1, 1, (steps, 8))
    arrays["actions"] = rng.uniform(-1, 1, (steps, 8))
    arrays["top_image_embeddings"] = rng.normal(size=(steps, 16)).astype(np.float32)
    if prompt is not None:
        arrays["prompt"] = np.asarray(prompt)
    path.mkdir(parents=True, exist_ok=True)
    np.savez(path / "processed_demo.npz", **arrays)
    return path


def test_save_and_load_round_trip(tmp_path: Path) -> None:
    demo = {**tiny_demo(), schema.PROMPT: "stack the cubes", "extra": np.zeros(3)}
    path = save_demo(tmp_path / "t" / "demo_0000.npz", demo)
    loaded = load_demo(path)
    assert set(loaded) == {*schema.DEMO_KEYS, schema.PROMPT}  # unknown keys dropped
    assert loaded[schema.PROMPT] == "stack the cubes"
    assert loaded[schema.ACTIONS].dtype == np.float32
    np.testing.assert_array_equal(loaded[schema.TOP_IMAGE], demo[schema.TOP_IMAGE])
    np.testing.assert_allclose(loaded[schema.STATE], demo[schema.STATE], rtol=1e-6)
    assert not list(path.parent.glob("*.tmp"))  # the atomic write left nothing behind
    with np.load(path, allow_pickle=False) as npz:  # readable without pickle
        assert str(npz[schema.PROMPT]) == "stack the cubes"


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda d: d.pop(schema.WRIST_IMAGE), r"missing keys \['observation/wrist_image'\]"),
        (lambda d: d.update({schema.TOP_IMAGE: d[schema.TOP_IMAGE] / 255.0}), "must be uint8"),
        (lambda d: d.update({schema.SIDE_IMAGE: d[schema.SIDE_IMAGE][:, :, :, :1]}), "H, W, 3"),
        (lambda d: d.update({schema.STATE: d[schema.STATE][:, :7]}), r"shape \(T, 8\)"),
        (lambda d: d.update({schema.STATE: d[schema.STATE][:3]}), "has 3 steps but actions has 5"),
        (lambda d: d.update({schema.WRIST_IMAGE: d[schema.WRIST_IMAGE][:4]}), "same number"),
        (lambda d: d.update({schema.ACTIONS: np.full((5, 8), np.nan)}), "NaN"),
        (
            lambda d: d.update({schema.TOP_IMAGE: d[schema.TOP_IMAGE][:, :4, :4]}),
            "sides must be between 8 and",
        ),
        (lambda d: d.update({schema.PROMPT: 3}), "prompt must be a string"),
    ],
)
def test_validation_names_the_problem(change, message: str) -> None:  # type: ignore[no-untyped-def]
    demo = tiny_demo()
    change(demo)
    with pytest.raises(DemoFormatError, match=message):
        validate_demo(demo, source="demo_0003.npz")


def test_empty_demo_refused() -> None:
    demo = {key: value[:0] for key, value in tiny_demo().items()}
    with pytest.raises(DemoFormatError, match="no steps"):
        validate_demo(demo)


def test_ricl_keys_in_our_format_get_a_hint(tmp_path: Path) -> None:
    ricl_npz(tmp_path / "ep0")
    with pytest.raises(DemoFormatError, match="--ricl-layout"):
        load_demo(tmp_path / "ep0" / "processed_demo.npz")


def test_pickled_npz_is_refused_not_unpickled(tmp_path: Path) -> None:
    path = tmp_path / "demo_0000.npz"
    np.savez(path, **tiny_demo(), prompt=np.array([{"a": 1}], dtype=object))
    with pytest.raises(DemoFormatError, match="without pickle"):
        load_demo(path)


def test_not_an_npz(tmp_path: Path) -> None:
    path = tmp_path / "demo_0000.npz"
    path.write_text("hello")
    with pytest.raises(DemoFormatError, match="not an npz file"):
        load_demo(path)


def test_task_dir_lists_demos_sorted(tmp_path: Path) -> None:
    task = tmp_path / "stack-cubes"
    write_task_file(task, "stack-cubes", "stack the cubes", "red on blue")
    for name in ("demo_0002.npz", "demo_0000.npz", "demo_0001.npz"):
        save_demo(task / name, tiny_demo())
    (task / "notes.txt").write_text("not a demo")
    loaded = load_task_dir(task)
    assert loaded.task_id == "stack-cubes"
    assert loaded.prompt == "stack the cubes" and loaded.description == "red on blue"
    assert [p.name for p in loaded.demo_paths] == [
        "demo_0000.npz",
        "demo_0001.npz",
        "demo_0002.npz",
    ]
    assert len(list(loaded.demos())) == 3
    assert json.loads((task / "task.json").read_text())["task_id"] == "stack-cubes"
    write_task_file(tmp_path / "open-drawer", "open-drawer", "open the drawer")
    assert [t.task_id for t in iter_task_dirs(tmp_path)] == ["open-drawer", "stack-cubes"]


def test_task_ids_checked() -> None:
    assert check_task_id("stack-cubes.v2_a") == "stack-cubes.v2_a"
    for bad in ("Stack", "-x", "a/b", "", "x" * 65):
        with pytest.raises(DemoFormatError, match="invalid task id"):
            check_task_id(bad)


def test_ricl_prompt_from_folder_name() -> None:
    assert ricl_prompt_from_folder("2025-03-09_pick_up_the_bowl") == "pick up the bowl"
    assert ricl_prompt_from_folder("pick_up_the_bowl") == "pick up the bowl"


def test_ricl_import_maps_keys_and_prompt(tmp_path: Path) -> None:
    group = tmp_path / "2025-03-09_move_the_idli_plate"
    ricl_npz(group / "ep_b", seed=2)
    ricl_npz(group / "ep_a", seed=1, prompt="move the idli plate to the right")
    paths = ricl_demo_paths(group)
    assert [p.parent.name for p in paths] == ["ep_a", "ep_b"]  # sorted, not directory order

    first = load_ricl_demo(paths[0])
    assert set(first) == {*schema.DEMO_KEYS, schema.PROMPT}  # embeddings dropped
    assert first[schema.PROMPT] == "move the idli plate to the right"  # the npz's own prompt
    raw = np.load(paths[0])
    np.testing.assert_array_equal(first[schema.SIDE_IMAGE], raw["right_image"])
    np.testing.assert_array_equal(first[schema.TOP_IMAGE], raw["top_image"])

    second = load_ricl_demo(paths[1].parent)  # a folder works too
    assert second[schema.PROMPT] == "move the idli plate"  # from the group folder name
    assert load_ricl_demo(paths[1], prompt="given")[schema.PROMPT] == "given"


def test_ricl_import_missing_key(tmp_path: Path) -> None:
    folder = tmp_path / "g" / "ep"
    folder.mkdir(parents=True)
    np.savez(folder / "processed_demo.npz", state=np.zeros((2, 8)))
    with pytest.raises(DemoFormatError, match="missing RICL keys"):
        load_ricl_demo(folder)


def test_observation_at_a_step() -> None:
    demo = {**tiny_demo(), schema.PROMPT: "p"}
    obs = observation_at(demo, 2)
    assert obs[schema.TOP_IMAGE].shape == (16, 16, 3)
    np.testing.assert_array_equal(obs[schema.STATE], demo[schema.STATE][2])
    assert obs[schema.PROMPT] == "p" and schema.ACTIONS not in obs
    with pytest.raises(DemoFormatError, match="out of range"):
        observation_at(demo, 5)
