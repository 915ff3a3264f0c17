"""The RICL-VLA and its base VLA behind the Policy contract: a thin adapter over model/."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from model.checkpoint import checkpoint_id, load_checkpoint
from model.inference import Predictor
from server.policies.base import Neighbour, PolicyResult, Query


class RiclPolicy:
    """Retrieval + in-context transformer + action interpolation (``num_neighbours`` = 4)."""

    name = "ricl"

    def __init__(self, predictor: Predictor, checkpoint: Path) -> None:
        self.predictor = predictor
        self.checkpoint = Path(checkpoint)
        self.checkpoint_id = checkpoint_id(checkpoint)
        meta = predictor.ckpt.meta
        self.num_neighbours = predictor.config.num_neighbours
        self.horizon = meta.horizon
        self.encoder_spec = meta.encoder_spec  # the retrieval encoder (model.encoders)
        self.encoder_id = meta.encoder_id
        self.index_finished = meta.index_finished
        self.state_weight = meta.serve_state_weight
        # Retrieved groups carry the front end's features of their images, cached per demo.
        self.step_encoder = predictor if self.num_neighbours else None

    def metadata(self) -> dict[str, Any]:
        cfg, meta = self.predictor.config, self.predictor.ckpt.meta
        return {
            "policy": self.name,
            "horizon": self.horizon,
            "num_neighbours": self.num_neighbours,
            "checkpoint": self.checkpoint_id,
            "encoder": self.encoder_id,
            "encoder_spec": self.encoder_spec,
            "image_size": meta.image_size,
            "prompt_encoder": meta.prompt_encoder_id,
            "model": {
                "parameters": self.predictor.model.num_parameters(),
                "d_model": cfg.d_model,
                "n_layers": cfg.n_layers,
                "front_end_image_size": cfg.image_size,
                "keypoints_per_camera": cfg.keypoints,
                "max_action_tokens": cfg.max_action_tokens,
                "action_vocab": cfg.action_vocab,
                "chunk_head": cfg.chunk_head,
                "object_cue": cfg.object_cue,
                # model.gate: the base's chunk where the demos do not show the prompt's task
                "context_gate": cfg.context_gate,
            },
            "action_head": self.predictor.head,
            "hide_joints": self.predictor.hide_joints,
            "interpolation": self.predictor.interpolates,
            "interpolation_lambda": self.predictor.interpolation_lambda,
            "action_decoding": (
                "FAST length grammar; copies aligned by coefficient"
                if self.predictor.head == "tokens"
                else "regressed chunk; w * neighbour chunk + (1 - w) * network chunk"
            ),
            "speculative_draft": self.predictor.draft,
            "speculative_min_weight": self.predictor.draft_min_weight,
            "d_max": meta.d_max,
            "serving_choices": {
                key: meta.choice(key)
                for key in (
                    "serve_head",
                    "serve_lambda",
                    "serve_hide_joints",
                    "serve_index_finished",
                    "serve_state_weight",
                )
            },
        }

    def infer_batch(
        self,
        queries: list[Query],
        neighbours: list[list[Neighbour]],
    ) -> list[PolicyResult]:
        predictions = self.predictor.predict(queries, neighbours)
        results = []
        for prediction, found in zip(predictions, neighbours, strict=True):
            info: dict[str, Any] = {
                "action_head": prediction.head,
                "interpolation_weight": prediction.interpolation_weight,
                "decode_ok": prediction.decode_ok,
                "action_tokens": len(prediction.tokens),
                "neighbours_used": min(len(found), self.num_neighbours),
            }
            if prediction.differs_from_neighbour is not None:
                info["differs_from_neighbour"] = prediction.differs_from_neighbour
            if prediction.context_gate is not None:
                info["context_gate"] = prediction.context_gate
            if not prediction.decode_ok:
                info["decode_problem"] = prediction.decode_problem
            results.append(PolicyResult(actions=prediction.actions, info=info))
        return results


class BasePolicy(RiclPolicy):
    """The same network trained with no retrieved context: never looks at a task's demos."""

    name = "base"


def load_policy(
    kind: str,
    checkpoint: str | Path,
    interpolation_lambda: float | None = None,
    action_head: str | None = None,
    hide_joints: bool | None = None,
    speculative_draft: int = 0,
    speculative_min_weight: float | None = None,
) -> RiclPolicy:
    """``kind`` "ricl" or "base"; the checkpoint must have been trained as that kind.
    ``interpolation_lambda``, ``action_head`` and ``hide_joints`` override the
    checkpoint's serving defaults; ``speculative_draft`` and ``speculative_min_weight``
    are Predictor's ``draft`` and ``draft_min_weight``."""
    classes = {"ricl": RiclPolicy, "base": BasePolicy}
    if kind not in classes:
        raise ValueError(f"unknown policy {kind!r}; this module serves 'ricl' and 'base'")
    predictor = Predictor(
        load_checkpoint(checkpoint), interpolation_lambda, action_head, hide_joints,
        speculative_draft, speculative_min_weight,
    )  # fmt: skip
    trained_with = predictor.config.num_neighbours
    if kind == "ricl" and trained_with == 0:
        raise ValueError(
            f"{checkpoint} is a base VLA (trained with no retrieved groups); "
            "serve it with RICL_POLICY=base or point RICL_CHECKPOINT at a RICL one"
        )
    if kind == "base" and trained_with > 0:
        raise ValueError(
            f"{checkpoint} is a RICL-VLA ({trained_with} retrieved groups); "
            "the base policy needs a checkpoint from `model.train prime --base`"
        )
    return classes[kind](predictor, Path(checkpoint))
