"""The object cue (model.cue): a demo's grasp colour, found again in other frames, and the
relative head that reads it, trained and served."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from doubles import TinyEncoder, write_synthetic_demos
from test_model_training import FAST, TINY, quick, train_config

from client import schema
from client.demos import aux_labels_path
from experiments import cue_probe
from model import cue
from model.data import load_demos
from model.dataset import Augment
from model.inference import Predictor
from model.model import RiclConfig, RiclTransformer
from model.train import prime, training_set
from retrieval_store.demo import action_chunk

SIDE = 48
PINK = np.array([250, 140, 215], np.uint8)


def frames_with_square(steps: int, top: int, left: int, colour: np.ndarray) -> np.ndarray:
    """(steps, 3 cameras, SIDE, SIDE, 3): grey frames, an 8 px square of ``colour`` at
    (top, left) in every camera."""
    images = np.full((steps, 3, SIDE, SIDE, 3), 128, np.uint8)
    images[:, :, top : top + 8, left : left + 8] = colour
    return images


def wrist_holding(colour: np.ndarray, steps: int = 10) -> np.ndarray:
    """Wrist frames with ``colour`` filling the space between the fingers."""
    wrist = np.full((steps, SIDE, SIDE, 3), 60, np.uint8)
    rows = slice(int(cue.GRASP_ROWS[0] * SIDE), int(cue.GRASP_ROWS[1] * SIDE) + 1)
    cols = slice(int(cue.GRASP_COLS[0] * SIDE), int(cue.GRASP_COLS[1] * SIDE) + 1)
    wrist[:, rows, cols] = colour
    return wrist


def space(rgb: np.ndarray) -> np.ndarray:
    return cue.colour_space(np.asarray(rgb, np.float32) / 255.0)


def test_each_step_takes_the_colour_of_the_grasp_it_is_in_or_the_next_one() -> None:
    blue = np.array([30, 60, 240], np.uint8)
    wrist = np.concatenate([wrist_holding(PINK), wrist_holding(blue)])  # 20 steps
    wrist[[0, 1, 2, 3, 9, 10, 11]] = 0  # between the grasps the patch shows something else
    gripper = np.zeros(20)
    gripper[4:8] = 1  # the pink one, steps 4-7
    gripper[14:18] = 1  # the blue one, steps 14-17
    colours = cue.grasp_colours(wrist, gripper)
    pink_steps = [0, 3, 4, 7]  # before and during the first grasp
    blue_steps = [8, 13, 14, 17, 19]  # after it, during the second, and after the last
    np.testing.assert_allclose(colours[pink_steps], np.broadcast_to(space(PINK), (4, 3)), atol=1e-5)
    np.testing.assert_allclose(colours[blue_steps], np.broadcast_to(space(blue), (5, 3)), atol=1e-5)


@pytest.mark.parametrize(
    "gripper",
    [np.ones(10), np.zeros(10), np.r_[np.zeros(cue.MIN_CLOSE_STEP - 1), np.ones(8)]],
    ids=["closed-from-the-start", "never-closes", "closes-too-early"],
)
def test_a_demo_that_closes_on_nothing_has_no_grasp_colour(gripper: np.ndarray) -> None:
    assert np.isnan(cue.grasp_colours(wrist_holding(PINK), gripper)).all()


def test_locate_finds_the_square_of_that_colour_lit_or_shaded_and_says_when_it_is_absent() -> None:
    images = frames_with_square(1, top=8, left=32, colour=PINK)
    shaded = frames_with_square(1, top=8, left=32, colour=PINK // 2)
    colours = np.stack([space(PINK), space([30, 60, 240]), [np.nan] * 3])[None]
    found = cue.locate(images, colours.astype(np.float32))  # (1, 3 colours, 3 cameras, 3)
    x, y, share = found[0, 0, 0]
    # the square's centre, column 36 and row 12 of 48, in [-1, 1]
    assert x == pytest.approx(36 / SIDE * 2 - 1, abs=0.05)
    assert y == pytest.approx(12 / SIDE * 2 - 1, abs=0.05)
    assert share > 0.3
    shaded_x, _, shaded_share = cue.locate(shaded, colours[:, :1].astype(np.float32))[0, 0, 0]
    assert shaded_x == pytest.approx(x, abs=0.05) and shaded_share > 0.3  # same hue, darker
    assert found[0, 1, 0, 2] == pytest.approx(0.0, abs=1e-6)  # blue is nowhere
    np.testing.assert_array_equal(found[0, 2], 0.0)  # no colour: no cue


def naive_locate(images: np.ndarray, colours: np.ndarray) -> np.ndarray:
    """model.cue.locate written as its docstring says, every sum over a plain axis."""
    rgb = images[:, :, :: cue.STRIDE, :: cue.STRIDE].astype(np.float64) / 255.0
    shifted = rgb + cue.DARK
    chroma = shifted[..., :2] / shifted.sum(-1, keepdims=True) / cue.CHROMA_SIGMA
    pixels = np.concatenate([chroma, rgb.mean(-1, keepdims=True) / cue.LUMINANCE_SIGMA], -1)
    height, width = pixels.shape[2:4]
    ys = (np.arange(height) + 0.5) / height * 2 - 1
    xs = (np.arange(width) + 0.5) / width * 2 - 1
    absent = ~np.isfinite(colours).all(-1)
    safe = np.where(absent[..., None], 0.0, colours)
    distance = ((pixels[:, None] - safe[:, :, None, None, None, :]) ** 2).sum(-1)
    similarity = np.where(distance < cue.CUTOFF**2, np.exp(-distance / 2), 0.0)
    mass = similarity.sum((-2, -1)) + 1e-12
    x = (similarity.sum(-2) * xs).sum(-1) / mass
    y = (similarity.sum(-1) * ys).sum(-1) / mass
    floor = cue.MASS_FLOOR
    share = np.log(np.maximum(mass / (height * width), floor)) / -np.log(floor) + 1
    out = np.stack([x, y, share], -1)
    out[absent] = 0.0
    return out


def test_locate_is_the_naive_search_computed_faster() -> None:
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (2, 3, SIDE, SIDE, 3), np.uint8)
    images[:, :, 10:20, 5:15] = PINK
    colours = cue.colour_space(rng.random((2, 4, 3)).astype(np.float32))
    colours[:, 0] = cue.colour_space(PINK / 255.0)
    colours[1, 2] = np.nan  # absent: zeros
    found = cue.locate(images, colours)
    np.testing.assert_allclose(found, naive_locate(images, colours), atol=1e-5)
    assert found[0, 0, 0, 2] > 0.5 and (found[1, 2] == 0).all()


def test_the_cue_inputs_are_the_query_cue_and_its_offset_from_the_neighbours() -> None:
    gripper = np.r_[np.zeros(5), np.ones(5)]
    demo = frames_with_square(10, top=8, left=8, colour=PINK)
    demo[:, cue.WRIST] = wrist_holding(PINK)
    stored = cue.step_cues(demo, gripper)  # (10, cameras, STEP_WIDTH)
    assert stored.shape == (10, 3, cue.STEP_WIDTH)
    np.testing.assert_allclose(
        stored[:, :, :3], np.broadcast_to(space(PINK), (10, 3, 3)), atol=1e-5
    )
    no_colour = cue.step_cues(demo, np.ones(10))
    query = frames_with_square(1, top=8, left=32, colour=PINK)  # the object moved right
    inputs = cue.cue_inputs(query, np.stack([stored[0], no_colour[0]])[None])
    assert inputs.shape == (1, 2, cue.INPUT_WIDTH)
    top = cue.locate(query, space(PINK)[None, None])[0, 0, 0]
    np.testing.assert_allclose(inputs[0, 0, :3], top, atol=1e-6)
    offset_x = inputs[0, 0, 9]
    assert offset_x == pytest.approx(top[0] - stored[0, 0, 3], abs=1e-6)
    assert offset_x > 0.5  # the query's object is right of where the demo had it
    assert inputs[0, 0, -1] == 1.0
    np.testing.assert_array_equal(inputs[0, 1], 0.0)  # a neighbour without a colour


CUE = RiclConfig(**{**TINY.__dict__, "chunk_head": "relative", "object_cue": True})


def test_the_object_cue_needs_the_relative_head() -> None:
    with pytest.raises(ValueError, match="relative"):
        RiclTransformer(RiclConfig(**{**TINY.__dict__, "object_cue": True}))


def test_hiding_a_cue_the_network_does_not_read_is_refused(tmp_path: Path) -> None:
    from model.train_cli import main

    with pytest.raises(SystemExit, match="--cue-dropout hides the object cue"):
        main(["prime", "--demos", str(tmp_path), "--out", str(tmp_path / "x"),
              "--chunk-head", "relative", "--cue-dropout", "0.2"])  # fmt: skip


def test_a_cue_reading_head_trains_alone_and_serves_what_it_reads(tmp_path: Path) -> None:
    demos_dir = write_synthetic_demos(tmp_path / "demos", tasks=2, demos_per_task=3, steps=14)
    quick(tmp_path / "ricl", demos_dir, tmp_path / "cache", steps=2)
    encoder = TinyEncoder()
    ckpt = prime(
        [demos_dir], tmp_path / "cue", encoder, encoder.encoder_id, CUE,
        train_config(max_steps=6, seed=0, heads="chunk"), init_from=tmp_path / "ricl",
        cache_dir=tmp_path / "cache", progress=False, **FAST,
    )  # fmt: skip
    assert ckpt.config.object_cue
    assert_batches_carry_the_searched_cues(demos_dir, ckpt, tmp_path / "cache")
    assert_validation_scores_the_served_chunk_and_replay(demos_dir, tmp_path / "cue", tmp_path)
    first = ckpt.model.relative_head.per_neighbour[0]
    cue_columns = first.weight[:, -cue.INPUT_WIDTH :]
    assert cue_columns.abs().sum() > 0
    predictor = Predictor(ckpt, head="chunk")
    demo = np.load(next(demos_dir.glob("*/demo_0000.npz")), allow_pickle=False)
    frames = [demo[f"observation/{c}_image"] for c in ("top", "side", "wrist")]
    stored = predictor.encode_steps(frames, demo["actions"])
    assert stored.shape == (len(demo["actions"]), 3, CUE.stored_feature_dim)
    with pytest.raises(ValueError, match="actions"):
        predictor.encode_steps(frames, demo["actions"][:-1])
    query = SimpleNamespace(
        images=[f[3] for f in frames], state=demo["observation/state"][3], prompt="p"
    )

    horizon = predictor.horizon

    def neighbours(features: np.ndarray) -> list:
        return [
            SimpleNamespace(distance=1.0, actions=action_chunk(demo["actions"], j, horizon),
                            prompt="p", state=demo["observation/state"][j],
                            policy_features=features[j])
            for j in range(CUE.num_neighbours)
        ]  # fmt: skip

    for p in ckpt.model.relative_head.out[-1].parameters():  # a head that has learnt a lot
        torch.nn.init.normal_(p, std=0.5)
    served = predictor.predict([query], [neighbours(stored)])[0].actions
    other = stored.copy()
    other[..., CUE.feature_dim : CUE.feature_dim + 3] = np.float16(np.nan)  # no grasp colour
    assert not np.allclose(served, predictor.predict([query], [neighbours(other)])[0].actions)
    short = stored[..., : CUE.feature_dim]  # features from a store without the cue columns
    with pytest.raises(ValueError, match="policy features"):
        predictor.predict([query], [neighbours(short)])


def assert_batches_carry_the_searched_cues(demos_dir: Path, ckpt, cache: Path) -> None:
    """A batch's cue inputs, precomputed for each row's own neighbours or searched for
    unrelated ones, are what cue.cue_inputs gives for those images and neighbours."""
    encoder = TinyEncoder()
    data = training_set(load_demos(demos_dir, encoder, SIDE, cache), ckpt, train_config())
    data.refresh_features(ckpt.model, progress=False)
    rows = np.arange(len(data))
    for unrelated in (0.0, 1.0):
        batch = data.batch(rows, torch.Generator().manual_seed(1), Augment(False, 0, unrelated))
        near = data.neighbour_rows[rows] if unrelated == 0 else rows_carried(data, batch)
        searched = cue.cue_inputs(data.images(rows), data.step_cues[near])
        np.testing.assert_array_equal(batch.context.cues.numpy(), searched)
    generator = torch.Generator().manual_seed(2)
    dropped = data.batch(rows, generator, Augment(False, cue_dropout=0.5)).context.cues.numpy()
    hidden = (dropped == 0).all((1, 2))  # every neighbour's cue reads absent, as for a push
    assert 0 < hidden.sum() < len(rows)
    kept = data.retrieved_cues[rows[~hidden]]
    np.testing.assert_array_equal(dropped[~hidden], kept)


def assert_validation_scores_the_served_chunk_and_replay(
    demos_dir: Path, ckpt_path: Path, tmp_path: Path
) -> None:
    """experiments.validate: the same rows for both scores, per task and in all."""
    from experiments import validate

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(validate, "make_encoder", lambda spec, runtime: TinyEncoder())
        patch.setattr(validate, "CACHE", tmp_path / "cache")
        scores = validate.served_l1(ckpt_path, demos_dir, queries=12, seed=0)
    tasks = [t for t in scores if t != "all"]
    assert len(tasks) == 2 and scores["all"]["queries"] == 12
    assert sum(scores[t]["queries"] for t in tasks) == 12
    for score in scores.values():
        assert 0 < score["served_l1"] < 10 and 0 < score["replay_l1"] < 10
    assert scores["all"]["served_l1"] != scores["all"]["replay_l1"]


def rows_carried(data, batch) -> np.ndarray:
    """(B, K): the rows whose neighbour features a batch carries (which ones the unrelated
    neighbours augmentation picked)."""
    carried = batch.context.neighbour_features.numpy()
    return np.array(
        [[int(np.flatnonzero((data.features == f).all((1, 2)))[0]) for f in g] for g in carried]
    )


def write_located_demos(folder: Path, demos: int, colour: np.ndarray, seed: int = 0) -> None:
    """Demos whose object is a square of ``colour`` at a random place, its table (x, y)
    recorded as the aux label, and whose gripper closes on it at step 4 (in the wrist view)."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True)
    for i in range(demos):
        top, left = (int(v) for v in rng.integers(4, SIDE - 12, 2))
        frames = frames_with_square(8, top, left, colour)
        frames[:, cue.WRIST] = wrist_holding(colour, 8)
        actions = np.zeros((8, 8), np.float32)
        actions[4:, -1] = 1.0
        aux = np.zeros((8, 5), np.float32)
        aux[:, :2] = [0.3 * (left + 4) / SIDE, 0.3 * (top + 4) / SIDE]
        images = {key: frames[:, i] for i, key in enumerate(schema.IMAGE_KEYS)}
        np.savez(folder / f"demo_{i:04d}.npz", actions=actions, **images)
        np.save(aux_labels_path(folder / f"demo_{i:04d}.npz"), aux)


def test_the_cue_probe_reads_the_object_off_the_cue_and_not_off_a_colour_that_is_absent(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    write_located_demos(tmp_path / "pink", 10, PINK)
    write_located_demos(tmp_path / "grey", 10, np.array([128, 128, 128], np.uint8), seed=1)
    out = tmp_path / "probe.json"
    args = ["--group", f"pink={tmp_path / 'pink'}", "--group", f"grey={tmp_path / 'grey'}"]
    assert cue_probe.main([*args, "--image-size", str(SIDE), "--out", str(out)]) == 0
    results = json.loads(out.read_text())
    pink, grey = results["pink"][f"{cue.CHROMA_SIGMA:g}"], results["grey"][f"{cue.CHROMA_SIGMA:g}"]
    assert pink["demos"] == 10 and pink["steps"] == 40  # the 4 steps before each close
    assert pink["top_cm"] < 0.1 * pink["spread_cm"]
    # a square the colour of the background cannot be told from it: no better than the spread
    assert grey["top_cm"] > 0.5 * grey["spread_cm"]
    assert "| pink |" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        cue_probe.main(["--group", "no-folders"])
