"""Checkpoints: one directory, loadable with nothing but this file and model.py.

    model.safetensors    network weights
    config.json          {"model": RiclConfig, "d_max", "encoder_id", "encoder_spec", ...}
    norm_stats.json      q01/q99 of state and actions
    fast/                FAST tokenizer (bpe.json, fast.json)
    prompt_words.json    word vocabulary (only for the "learned" prompt encoder)

Written into a temporary sibling directory and renamed into place, so a crash
mid-save leaves the previous checkpoint intact. No pickle.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from safetensors.torch import load_model, save_model

from model.fast import FastTokenizer
from model.model import RiclConfig, RiclTransformer
from model.normalize import NormStats
from model.text import WordVocabulary

TRAINING_ONLY = ("aux_head.", "slot_heads.")  # weights no prediction reads
FORMAT_VERSION = 2  # 2: learned visual front end, chunk head (v3)


@dataclass
class CheckpointMeta:
    d_max: float | None  # largest query-to-nearest-neighbour distance in priming (RICL only)
    encoder_id: str  # retrieval encoder, e.g. efficientnet-lite0@160/pool2x2
    encoder_spec: str  # what model.encoders.make_encoder builds it from
    image_size: int
    horizon: int
    prompt_encoder_id: str  # "all-MiniLM-L6-v2" or "learned-words"
    training: dict[str, Any] = field(default_factory=dict)  # how it was trained (informative)
    # lambda the interpolation layer serves with, set by `model.train calibrate`;
    # None: the lambda it was trained with (RiclConfig.interpolation_lambda)
    serve_lambda: float | None = None
    # the action head the server decodes with by default ("tokens": FAST, the paper's;
    # "chunk": the regressed chunk); chosen by closed-loop measurement
    serve_head: str = "tokens"
    # serve with the query's joint positions hidden (trained with state dropout)
    serve_hide_joints: bool = False
    # whether the server's index holds demos' steps after their last release;
    # None: as its training retrieval did (TrainConfig.index_finished)
    serve_index_finished: bool | None = None
    # retrieval ranks image-nearest steps by image distance + this x the arm's joint distance
    # (retrieval_store TaskBuffer.query); 0: by the image alone, as its training retrieval did
    serve_state_weight: float = 0.0
    # how each serve_* value was chosen, in words ("not chosen": a default nobody measured)
    serve_choices: dict[str, str] = field(default_factory=dict)

    def choice(self, key: str) -> str:
        return self.serve_choices.get(key, "not chosen: the default")

    @property
    def index_finished(self) -> bool:
        """Whether the server's index holds demos' steps after their last release:
        serve_index_finished where set, else as its training retrieval did
        (model.train.TrainConfig.index_finished; True for checkpoints from before it)."""
        if self.serve_index_finished is not None:
            return self.serve_index_finished
        return bool(self.training.get("train_config", {}).get("index_finished", True))

    @property
    def trained_heads(self) -> str:
        """ "both", or the one head its last training run trained ("tokens" or "chunk")."""
        return self.training.get("train_config", {}).get("heads", "both")

    @property
    def default_head(self) -> str:
        """serve_head, unless that head was never trained: then the one that was."""
        return self.serve_head if self.trained_heads == "both" else self.trained_heads

    def check_head_trained(self, head: str) -> None:
        """A head the checkpoint never trained would answer with untrained weights."""
        trained = self.trained_heads
        if trained not in ("both", head):
            raise ValueError(
                f"this checkpoint trained its {trained} head only, so its {head} head would "
                f"answer with untrained weights; serve the {trained} head "
                f"(RICL_ACTION_HEAD={trained}, or leave it unset)"
            )


@dataclass
class Checkpoint:
    model: RiclTransformer
    meta: CheckpointMeta
    norm: NormStats
    tokenizer: FastTokenizer
    words: WordVocabulary | None
    path: Path | None = None

    @property
    def config(self) -> RiclConfig:
        return self.model.config


def save_checkpoint(directory: str | Path, ckpt: Checkpoint) -> Path:
    directory = Path(directory)
    temporary = directory.with_name(f".{directory.name}.saving")
    shutil.rmtree(temporary, ignore_errors=True)
    temporary.mkdir(parents=True)
    save_model(ckpt.model, str(temporary / "model.safetensors"))
    config = {"format_version": FORMAT_VERSION, "model": asdict(ckpt.config), **asdict(ckpt.meta)}
    (temporary / "config.json").write_text(json.dumps(config, indent=2))
    ckpt.norm.save(temporary / "norm_stats.json")
    ckpt.tokenizer.save(temporary / "fast")
    if ckpt.words is not None:
        (temporary / "prompt_words.json").write_text(json.dumps(ckpt.words.words))
    old = directory.with_name(f".{directory.name}.old")
    shutil.rmtree(old, ignore_errors=True)
    if directory.exists():
        directory.rename(old)
    temporary.rename(directory)
    shutil.rmtree(old, ignore_errors=True)
    return directory


def read_config(directory: str | Path) -> dict[str, Any]:
    """A checkpoint's config.json, the one place it is read."""
    directory = Path(directory)
    if not (directory / "config.json").is_file():
        raise FileNotFoundError(
            f"{directory} is not a checkpoint (no config.json); train one "
            "with `python -m model.train prime ...`"
        )
    return json.loads((directory / "config.json").read_text())


def load_checkpoint(directory: str | Path) -> Checkpoint:
    directory = Path(directory)
    raw = read_config(directory)
    if raw.get("format_version") != FORMAT_VERSION:
        raise ValueError(
            f"{directory}: checkpoint format {raw.get('format_version')}, "
            f"this code reads {FORMAT_VERSION}"
        )
    config = RiclConfig(**raw.pop("model"))
    raw.pop("format_version")
    meta = CheckpointMeta(**raw)
    model = RiclTransformer(config)
    missing, unexpected = load_model(model, str(directory / "model.safetensors"), strict=False)
    # the training-only aux heads may be absent (a network trained before they existed)
    if unexpected or any(not name.startswith(TRAINING_ONLY) for name in missing):
        raise ValueError(
            f"{directory}: weights do not fit the network (missing {sorted(missing)}, "
            f"unexpected {sorted(unexpected)})"
        )
    model.eval()
    words_file = directory / "prompt_words.json"
    words = WordVocabulary(json.loads(words_file.read_text())) if words_file.is_file() else None
    return Checkpoint(
        model,
        meta,
        NormStats.load(directory / "norm_stats.json"),
        FastTokenizer.load(directory / "fast"),
        words,
        directory,
    )


def checkpoint_id(directory: str | Path) -> str:
    """Directory name + the first 12 hex digits of the weights' sha256."""
    directory = Path(directory)
    digest = hashlib.sha256((directory / "model.safetensors").read_bytes()).hexdigest()[:12]
    return f"{directory.name}@{digest}"
