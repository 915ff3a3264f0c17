"""server/policies/ricl.py: the RICL and base policies from tiny checkpoints, through the server."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import TEST_ENCODER, make_demo, observation_from
from doubles import synthetic_actions, write_synthetic_demos
from fastapi.testclient import TestClient

from client import schema
from client.wire import packb, unpackb
from model.checkpoint import load_checkpoint
from model.encoders import make_encoder
from model.inference import Predictor
from model.model import RiclConfig
from model.train import TrainConfig, prime, set_serving
from retrieval_store.demo import action_chunk
from retrieval_store.store import TaskBuffer
from server.app import create_app
from server.policies import make_policy
from server.policies.base import Neighbour, Query
from server.policies.ricl import BasePolicy, RiclPolicy, load_policy
from server.settings import Settings

MSGPACK = {"content-type": "application/msgpack"}


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _train(root: Path, name: str, base: bool) -> Path:
    demos = root / "demos"
    if not demos.exists():
        write_synthetic_demos(demos, tasks=2, demos_per_task=2, steps=10)
    config = RiclConfig(
        num_neighbours=0 if base else 4,
        interpolation=not base,
        image_size=16,
        conv_width=16,
        keypoints=4,
        d_model=32,
        n_layers=1,
        n_heads=2,
        prompt_encoder="minilm",
    )
    prime(
        [demos],
        root / name,
        make_encoder(TEST_ENCODER),
        TEST_ENCODER,
        config,
        TrainConfig(epochs=1, batch_size=4, warmup_steps=1, max_steps=3, bf16=False),
        fast_vocab=256,
        fast_scale=2.0,
        cache_dir=root / "cache",
        progress=False,
    )
    return root / name


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("policy")
    return {"ricl": _train(root, "ricl", base=False), "base": _train(root, "base", base=True)}


def _query_and_neighbours(k: int, feature_dim: int = 40) -> tuple[Query, list[Neighbour]]:
    rng = np.random.default_rng(0)
    features = rng.normal(size=(4, 1280)).astype(np.float32)
    images = tuple(rng.integers(0, 256, (48, 64, 3), dtype=np.uint8) for _ in range(3))
    state = rng.normal(size=8).astype(np.float32)
    query = Query(features=features, state=state, prompt="move", images=images)
    neighbours = [
        Neighbour(
            demo_id=f"demo-{i:06d}",
            step=i,
            distance=float(i),
            actions=rng.uniform(-0.5, 0.5, (15, 8)).astype(np.float32),
            state=rng.normal(size=8).astype(np.float32),
            features=features + i,
            prompt="move",
            policy_features=rng.normal(size=(3, feature_dim)).astype(np.float32),
        )
        for i in range(k)
    ]
    return query, neighbours


def test_load_policy_kinds(checkpoints: dict[str, Path]) -> None:
    ricl = load_policy("ricl", checkpoints["ricl"])
    base = load_policy("base", checkpoints["base"])
    assert isinstance(ricl, RiclPolicy) and ricl.name == "ricl" and ricl.num_neighbours == 4
    assert isinstance(base, BasePolicy) and base.name == "base" and base.num_neighbours == 0
    assert ricl.encoder_spec == TEST_ENCODER and ricl.encoder_id == f"{TEST_ENCODER}/pool2x2"
    assert make_encoder(ricl.encoder_spec).encoder_id == ricl.encoder_id
    with pytest.raises(ValueError, match="base VLA"):
        load_policy("ricl", checkpoints["base"])
    with pytest.raises(ValueError, match="RICL-VLA"):
        load_policy("base", checkpoints["ricl"])
    meta = ricl.metadata()
    assert meta["policy"] == "ricl" and meta["interpolation"] is True and meta["d_max"] > 0
    assert meta["action_head"] == "tokens"  # the checkpoint's serve_head
    assert base.metadata()["interpolation"] is False
    assert ricl.step_encoder is ricl.predictor and base.step_encoder is None
    assert (
        load_policy("ricl", checkpoints["ricl"], action_head="chunk").metadata()["action_head"]
        == "chunk"
    )
    assert meta["hide_joints"] is False
    assert load_policy("base", checkpoints["base"], hide_joints=True).metadata()["hide_joints"]
    assert meta["serving_choices"]["serve_lambda"].startswith("not chosen")


@pytest.mark.parametrize("head", ["tokens", "chunk"])
def test_infer_batch_results_are_wire_safe(checkpoints: dict[str, Path], head: str) -> None:
    policy = load_policy("ricl", checkpoints["ricl"], action_head=head)
    query, neighbours = _query_and_neighbours(4)
    results = policy.infer_batch([query, query], [neighbours, neighbours[:2]])
    for result, used in zip(results, [4, 2], strict=True):
        assert result.actions.shape == (15, 8) and result.actions.dtype == np.float32
        assert np.isfinite(result.actions).all()
        assert 0.0 <= result.info["interpolation_weight"] <= 1.0
        assert isinstance(result.info["decode_ok"], bool)
        assert result.info["neighbours_used"] == used and result.info["action_head"] == head
        assert result.info["differs_from_neighbour"] >= 0.0
        assert all(not isinstance(v, np.ndarray) for v in result.info.values())
    with pytest.raises(ValueError, match="at least one demo step"):
        policy.infer_batch([query], [[]])
    wrong = [dataclasses.replace(n, policy_features=None) for n in neighbours]
    with pytest.raises(ValueError, match="this checkpoint's front end"):
        policy.infer_batch([query], [wrong])
    base = load_policy("base", checkpoints["base"])
    (result,) = base.infer_batch([query], [[]])
    assert result.actions.shape == (15, 8) and result.info["interpolation_weight"] == 0.0


def test_infer_through_the_server(checkpoints: dict[str, Path], tmp_path: Path) -> None:
    settings = Settings(data_dir=tmp_path / "data", policy="ricl", checkpoint=checkpoints["ricl"])
    demos = [make_demo(steps=10, seed=seed) for seed in range(3)]
    for seed, demo in enumerate(demos):  # smooth actions, like the priming data's
        demo[schema.ACTIONS] = synthetic_actions(0, 10, np.random.default_rng(seed))
    with TestClient(create_app(settings)) as client:
        info = client.get("/v1/info").json()
        assert info["policy"] == "ricl" and info["checkpoint"].startswith("ricl@")
        assert info["encoder"] == f"{TEST_ENCODER}/pool2x2" and info["num_neighbours"] == 4
        client.put("/v1/tasks/pick", json={"prompt": "pick up the cube"})
        for demo in demos:
            response = client.post("/v1/tasks/pick/demos", content=packb(demo), headers=MSGPACK)
            assert response.status_code == 201, response.text
        # a query identical to a stored step: d ~ 0 (the store keeps float16 features), w ~ 1,
        # so the interpolation layer hands back the neighbour's chunk (through FAST)
        obs = observation_from(demos[1], 3, prompt="pick up the cube")
        response = client.post("/v1/tasks/pick/infer", content=packb(obs), headers=MSGPACK)
        assert response.status_code == 200, response.text
        reply = unpackb(response.content)
        assert reply["interpolation_weight"] > 0.99
        assert reply["decode_ok"] is True and reply["neighbours"][0]["step"] == 3
        ckpt = load_checkpoint(checkpoints["ricl"])
        chunk = action_chunk(demos[1][schema.ACTIONS], 3, 15)
        tokens = ckpt.tokenizer.encode(ckpt.norm.actions.normalize(chunk))
        expected = ckpt.norm.actions.unnormalize(
            np.clip(ckpt.tokenizer.decode(tokens).chunk, -1, 1)
        )
        np.testing.assert_allclose(reply["actions"], expected, rtol=1e-5, atol=1e-5)
        with client.websocket_connect("/infer?task=pick") as ws:
            metadata = unpackb(ws.receive_bytes())
            assert metadata["policy"] == "ricl" and metadata["d_max"] > 0
            ws.send_bytes(packb(observation_from(demos[0], 5)))
            reply = unpackb(ws.receive_bytes())
            assert np.asarray(reply["actions"]).shape == (15, 8)
            assert 0.0 <= reply["interpolation_weight"] <= 1.0


def test_base_policy_through_the_server(checkpoints: dict[str, Path], tmp_path: Path) -> None:
    settings = Settings(data_dir=tmp_path / "data", policy="base", checkpoint=checkpoints["base"])
    with TestClient(create_app(settings)) as client:
        assert client.get("/v1/info").json()["policy"] == "base"
        client.put("/v1/tasks/pick", json={"prompt": "pick up the cube"})
        demo = make_demo(steps=6, seed=0)
        client.post("/v1/tasks/pick/demos", content=packb(demo), headers=MSGPACK)
        response = client.post(
            "/v1/tasks/pick/infer", content=packb(observation_from(demo, 2)), headers=MSGPACK
        )
        assert response.status_code == 200, response.text
        assert np.asarray(unpackb(response.content)["actions"]).shape == (15, 8)


def test_the_serving_lambda_can_be_overridden(checkpoints: dict[str, Path]) -> None:
    query, neighbours = _query_and_neighbours(4)
    half = 0.5 * load_checkpoint(checkpoints["ricl"]).meta.d_max
    neighbours[0] = dataclasses.replace(neighbours[0], distance=half)
    weights = {}
    for lam in (None, 2.0):
        policy = load_policy("ricl", checkpoints["ricl"], lam)
        (result,) = policy.infer_batch([query], [neighbours])
        weights[lam] = result.info["interpolation_weight"]
        assert policy.metadata()["interpolation_lambda"] == (10.0 if lam is None else lam)
    assert weights[None] == pytest.approx(np.exp(-5.0), rel=1e-5)
    assert weights[2.0] == pytest.approx(np.exp(-1.0), rel=1e-5)
    settings = Settings(policy="ricl", checkpoint=checkpoints["ricl"], interpolation_lambda=2.0)
    policy, _ = make_policy(settings)
    assert policy.metadata()["interpolation_lambda"] == 2.0
    with pytest.raises(ValueError, match="positive"):
        load_policy("ricl", checkpoints["ricl"], -1.0)


def test_hidden_joints_make_the_prediction_independent_of_them(
    checkpoints: dict[str, Path],
) -> None:
    ckpt = load_checkpoint(checkpoints["base"])
    query, _ = _query_and_neighbours(0)
    moved = dataclasses.replace(query, state=query.state + np.r_[np.full(7, 0.3), 0.0])
    regrip = dataclasses.replace(query, state=query.state + np.r_[np.zeros(7), 0.5])

    def chunk(predictor: Predictor, q: Query) -> np.ndarray:
        return predictor.predict([q], [[]])[0].actions

    blind = Predictor(ckpt, head="chunk", hide_joints=True)
    np.testing.assert_array_equal(chunk(blind, query), chunk(blind, moved))
    assert not np.array_equal(chunk(blind, query), chunk(blind, regrip))  # the gripper stays
    seeing = Predictor(ckpt, head="chunk")
    assert not np.array_equal(chunk(seeing, query), chunk(seeing, moved))


def test_speculation_runs_only_where_the_copy_wins_and_changes_nothing(
    checkpoints: dict[str, Path],
) -> None:
    query, neighbours = _query_and_neighbours(4)
    ckpt = load_checkpoint(checkpoints["ricl"])
    drafts = []
    predictor = Predictor(ckpt, head="tokens", draft=8)
    generate = predictor.model.generate
    predictor.model.generate = lambda *a: drafts.append(a[4]) or generate(*a)  # type: ignore[method-assign]
    near = [dataclasses.replace(neighbours[0], distance=0.0), *neighbours[1:]]  # w = 1
    far = [dataclasses.replace(neighbours[0], distance=ckpt.meta.d_max), *neighbours[1:]]
    fast = [predictor.predict([query], [found])[0] for found in (near, far)]
    assert drafts == [8, 0]  # w = exp(-10) < 0.5: plain decoding
    predictor.draft = 0
    for found, sped in zip((near, far), fast, strict=True):
        slow = predictor.predict([query], [found])[0]
        assert sped.tokens == slow.tokens
        assert sped.differs_from_neighbour == slow.differs_from_neighbour
    settings = Settings(policy="ricl", checkpoint=checkpoints["ricl"], speculative_draft=4)
    assert make_policy(settings)[0].metadata()["speculative_draft"] == 4
    with pytest.raises(ValueError, match="draft"):
        Predictor(ckpt, draft=-1)


def test_a_head_the_checkpoint_never_trained_is_refused(checkpoints: dict[str, Path]) -> None:
    ckpt = load_checkpoint(checkpoints["ricl"])
    assert Predictor(ckpt, head="tokens").head == "tokens"  # trained both heads
    ckpt.meta.training["train_config"]["heads"] = "chunk"
    ckpt.meta.serve_head = "tokens"  # a checkpoint never marked for serving says tokens
    assert Predictor(ckpt).head == "chunk"  # unset: the head it trained
    with pytest.raises(ValueError, match=r"trained its chunk head only.*RICL_ACTION_HEAD=chunk"):
        Predictor(ckpt, head="tokens")


def test_the_retrieval_state_weight_comes_from_the_checkpoint_and_reaches_every_query(
    checkpoints: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """serve_state_weight (model.train serve --state-weight) is the server's default,
    RICL_RETRIEVAL_STATE_WEIGHT overrides it, and each query's own state goes with it into
    the task's retrieval (TaskBuffer.query ranks by it: tests/test_store.py)."""
    weighted = tmp_path / "weighted"
    shutil.copytree(checkpoints["ricl"], weighted)
    set_serving(weighted, "a test", state_weight=20.0)
    with pytest.raises(ValueError, match=">= 0"):
        set_serving(weighted, "a test", state_weight=-1.0)
    seen: list[tuple[np.ndarray | None, float]] = []
    query = TaskBuffer.query
    monkeypatch.setattr(
        TaskBuffer,
        "query",
        lambda self, emb, k, states=None, state_weight=0.0: (
            seen.append((states, state_weight)) or query(self, emb, k, states, state_weight)
        ),
    )
    demos = [make_demo(steps=10, seed=seed) for seed in range(2)]
    for checkpoint, setting, expected in [
        (checkpoints["ricl"], None, 0.0),
        (weighted, None, 20.0),
        (weighted, 0.0, 0.0),
        (checkpoints["ricl"], 7.5, 7.5),
    ]:
        settings = Settings(
            data_dir=tmp_path / f"data-{expected}",
            checkpoint=checkpoint,
            retrieval_state_weight=setting,
        )
        with TestClient(create_app(settings)) as client:
            assert client.get("/v1/info").json()["retrieval_state_weight"] == expected
            client.put("/v1/tasks/pick", json={"prompt": "pick up the cube"})
            for demo in demos:
                client.post("/v1/tasks/pick/demos", content=packb(demo), headers=MSGPACK)
            obs = observation_from(demos[1], 3, prompt="pick up the cube")
            seen.clear()
            response = client.post("/v1/tasks/pick/infer", content=packb(obs), headers=MSGPACK)
            assert response.status_code == 200, response.text
            (states, weight), *_ = seen
            assert weight == expected
            np.testing.assert_allclose(states[0], demos[1][schema.STATE][3])


def test_the_server_retrieves_as_the_checkpoint_was_trained_to(
    checkpoints: dict[str, Path], tmp_path: Path
) -> None:
    """A checkpoint trained without finished steps in its retrieval (--unfinished-index)
    is served so by default; RICL_INDEX_FINISHED_STEPS overrides either way."""
    unfinished = tmp_path / "unfinished"
    shutil.copytree(checkpoints["ricl"], unfinished)
    config = json.loads((unfinished / "config.json").read_text())
    assert config["training"]["train_config"]["index_finished"] is True  # trained with them
    config["training"]["train_config"]["index_finished"] = False
    (unfinished / "config.json").write_text(json.dumps(config))
    served = tmp_path / "served-unfinished"  # trained with them, served without (set_serving)
    shutil.copytree(checkpoints["ricl"], served)
    set_serving(served, "a test", index_finished=False)
    cases = [
        (checkpoints["ricl"], None, True),
        (unfinished, None, False),
        (unfinished, True, True),
        (served, None, False),
    ]
    for checkpoint, setting, expected in cases:
        settings = Settings(
            data_dir=tmp_path / "data", checkpoint=checkpoint, index_finished_steps=setting
        )
        with TestClient(create_app(settings)) as client:
            assert client.get("/v1/info").json()["index_finished_steps"] is expected
