"""Build and train a gated RICL-VLA (model.gate): a relative-head RICL-VLA whose unused
transformer is replaced by the base VLA's, plus a context gate trained to say whether the
retrieved demos show the prompt's task.

    python -m model.train gate --ricl CKPT --base CKPT --demos DIR... --out CKPT

Only the gate is trained; the relative head, the front end and the base's weights are
copied as they are, so where the gate follows the demos the network serves exactly what
the relative-head checkpoint serves, and where it declines, exactly what the base serves.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from model import cue
from model.batch import Batch
from model.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from model.data import load_demos
from model.dataset import Augment, TrainingSet
from model.gate import THRESHOLD, novel_prompts
from model.model import RiclTransformer
from model.text import prompt_inputs
from model.train import served_training_set
from retrieval_store.encoder import ImageEncoder

# the relative head's and the front end's tensors: the RICL-VLA's; everything else: the base's
KEPT_FROM_RICL = ("relative_head.", "front_end.", "slot_heads.")  # the front ends must agree
KINDS = ("own", "other task", "novel prompt")  # labels 1, 0, 1
POOL = 256  # another task's steps a query's unrelated neighbours are picked from
FEATURE_VIEWS = 4  # as model.train's frozen-front-end default, so its cached features serve
VALIDATION_EVERY = 5  # every fifth demo's steps are held out of the gate's training


@dataclasses.dataclass
class GateConfig:
    steps: int = 1500
    batch_size: int = 128
    lr: float = 1e-3
    weight_decay: float = 0.01
    seed: int = 0
    novel_prompts: int = 256
    # chance that a novel-prompt context's neighbours show a random grasp colour instead of
    # their own: a new task's object is one no priming task has, and so is its colour
    novel_colours: float = 0.0


def gated_checkpoint(ricl: Checkpoint, base: Checkpoint) -> Checkpoint:
    """A copy of ``ricl`` with a (new) context gate and the base's transformer and chunk head.

    The query's group embedding takes the base's only row, so the transformer over the
    query alone (RiclTransformer.query_alone_chunk) is the base's computation exactly."""
    if ricl.config.chunk_head != "relative" or not ricl.config.object_cue:
        raise ValueError(
            "a gated network starts from a relative-head RICL-VLA that reads the object cue "
            "(model.train prime --chunk-head relative --object-cue)"
        )
    if base.config.num_neighbours:
        raise ValueError(f"{base.path} retrieves: the fallback must be a base VLA")
    if base.norm != ricl.norm:
        raise ValueError("the base and the RICL-VLA normalise states and actions differently")
    ricl_weights, base_weights = ricl.model.state_dict(), base.model.state_dict()
    front_end = [name for name in ricl_weights if name.startswith("front_end.")]
    if any(not torch.equal(ricl_weights[n], base_weights[n]) for n in front_end):
        raise ValueError("the RICL-VLA's front end is not the base's: the network has one for "
                         "both paths (train the RICL-VLA with --freeze-front-end)")  # fmt: skip
    config = dataclasses.replace(ricl.config, context_gate=True)
    model = RiclTransformer(config)
    weights = model.state_dict()
    for name in weights:
        if name.startswith("context_gate."):
            continue
        if name.startswith(KEPT_FROM_RICL):
            weights[name] = ricl_weights[name].clone()
        elif name == "group_emb.weight":
            weights[name] = ricl_weights[name].clone()
            weights[name][-1] = base_weights[name][0]
        else:
            weights[name] = base_weights[name].clone()
    model.load_state_dict(weights)
    meta = dataclasses.replace(ricl.meta, training=dict(ricl.meta.training))
    meta.training["gate_sources"] = {"ricl": _name(ricl), "base": _name(base)}
    return Checkpoint(model.eval(), meta, ricl.norm, ricl.tokenizer, ricl.words)


def _name(ckpt: Checkpoint) -> str | None:
    return Path(ckpt.path).name if ckpt.path else None


class GateData:
    """Contexts of the three kinds for the gate, from a served-retrieval TrainingSet."""

    def __init__(self, data: TrainingSet, novel: np.ndarray, novel_colours: float = 0.0) -> None:
        self.data = data
        self.novel_colours = novel_colours
        self.novel = torch.from_numpy(np.asarray(novel, np.float32))
        held_out = np.array([i % VALIDATION_EVERY == 0 for i in range(len(data.demos))])
        self.validation_rows = np.flatnonzero(held_out[data.demo_of_row])
        self.training_rows = np.flatnonzero(~held_out[data.demo_of_row])
        # every step's retrieval features in row order, widened once (~0.9 GB for 44k steps)
        self.retrieval = np.concatenate([d.retrieval for d in data.demos]).astype(np.float32)  # type: ignore[misc]
        last = len(self.retrieval) - 1  # rows are the demos' steps in order: check the end
        assert np.array_equal(self.retrieval[last], data._retrieval(last))
        pool = np.unique(data.neighbour_rows[:, 0]) if data.neighbour_rows is not None else []
        tasks = data.task_of_row[pool]
        self.rows_of_task = [pool[tasks == t] for t in range(len(data.prompt_of_task))]

    def other_task_neighbours(
        self, rows: np.ndarray, generator: torch.Generator, among: list[int] | None = None
    ) -> np.ndarray:
        """(B, K) rows: for each query, the K steps nearest to it (retrieval features) among
        POOL random steps of one other task (``among``: one of these task indices), nearest
        first, as a buffer holding another task's demos under this one's name retrieves
        (the no-loss check)."""
        data, k = self.data, self.data.config.num_neighbours
        tasks = len(self.rows_of_task)
        near = np.empty((len(rows), k), np.int64)
        for i, row in enumerate(rows):
            if among is None:
                shift = int(torch.randint(1, tasks, (1,), generator=generator))
                other = (data.task_of_row[row] + shift) % tasks
            else:
                other = among[int(torch.randint(0, len(among), (1,), generator=generator))]
            candidates = self.rows_of_task[other]
            picks = torch.randint(0, len(candidates), (min(POOL, len(candidates)),),
                                  generator=generator).numpy()  # fmt: skip
            chosen = candidates[picks]
            gaps = self.retrieval[chosen] - self.retrieval[row]
            near[i] = chosen[np.argsort(np.einsum("ij,ij->i", gaps, gaps))[:k]]
        return near

    def batches(
        self, rows: np.ndarray, generator: torch.Generator, among: list[int] | None = None
    ) -> list[Batch]:
        """The three kinds of context for ``rows``, in KINDS order (``among``: the tasks
        the other-task kind draws from; default any other)."""
        plain = Augment(shift=False)
        own = self.data.batch(rows, generator, plain, tokens=False)
        near = self.other_task_neighbours(rows, generator, among)
        other = self.data.batch(rows, generator, plain, tokens=False, near=near)
        novel = self.data.batch(rows, generator, plain, tokens=False)
        picks = torch.randint(0, len(self.novel), (len(rows),), generator=generator)
        novel.context.prompts[:, -1] = self.novel[picks]
        if self.novel_colours > 0:
            recolour(novel.context.grasp_colours, self.novel_colours, generator)
        return [own, other, novel]


def recolour(colours: torch.Tensor | None, chance: float, generator: torch.Generator) -> None:
    """In place: in a share ``chance`` of the rows of (B, K, 3) grasp colours, every colour
    a neighbour has becomes one random colour (uniform RGB, in model.cue's colour space)."""
    if colours is None:
        return
    rows = torch.rand(len(colours), generator=generator) < chance
    rgb = torch.rand(int(rows.sum()), 3, generator=generator).numpy()
    replacement = torch.from_numpy(cue.colour_space(rgb))[:, None]
    chosen = colours[rows]
    colours[rows] = torch.where(torch.isfinite(chosen), replacement.expand_as(chosen), chosen)


LABELS = torch.tensor([1.0, 0.0, 1.0])


def gate_loss(model: RiclTransformer, batches: list[Batch]) -> tuple[torch.Tensor, list[float]]:
    """Mean over the kinds of each kind's binary cross-entropy, and each kind's accuracy."""
    losses, accuracy = [], []
    for batch, label in zip(batches, LABELS, strict=True):
        logits = model.gate_logits(batch.context)
        losses.append(F.binary_cross_entropy_with_logits(logits, torch.full_like(logits, label)))
        follows = logits.sigmoid() >= THRESHOLD
        accuracy.append(float((follows == bool(label)).float().mean()))
    return torch.stack(losses).mean(), accuracy


@torch.no_grad()
def validate(model: RiclTransformer, gate_data: GateData, batch_size: int, seed: int) -> dict:
    """Each kind's accuracy on the held-out demos' steps (every fourth, to keep it short)."""
    generator = torch.Generator().manual_seed(seed + 7)
    rows = gate_data.validation_rows[::4]
    right = np.zeros(len(KINDS))
    for start in range(0, len(rows), batch_size):
        part = rows[start : start + batch_size]
        _, accuracy = gate_loss(model, gate_data.batches(part, generator))
        right += np.array(accuracy) * len(part)
    return {kind: float(r / len(rows)) for kind, r in zip(KINDS, right, strict=True)}


def train_gate(
    ricl_path: str | Path,
    base_path: str | Path,
    demos_dirs: list[Path],
    out: str | Path,
    encoder: ImageEncoder,
    cfg: GateConfig,
    *,
    cache_dir: str | Path,
    progress: bool = True,
) -> Checkpoint:
    """gated_checkpoint() of the two, its gate trained on ``demos_dirs``, saved to ``out``."""
    ckpt = gated_checkpoint(load_checkpoint(ricl_path), load_checkpoint(base_path))
    if encoder.encoder_id != ckpt.meta.encoder_id:
        raise ValueError(f"the RICL-VLA retrieves with {ckpt.meta.encoder_id} features, "
                         f"the encoder given is {encoder.encoder_id}")  # fmt: skip
    demos = load_demos(demos_dirs, encoder, ckpt.config.image_size, cache_dir)
    data = served_training_set(demos, ckpt, cfg.seed)
    # the front end is frozen: the neighbours' features are the queries' unshifted ones, kept
    # in the cache the relative head's training filled (TrainingSet.cache_query_features)
    data.cache_query_features(ckpt.model, FEATURE_VIEWS, 0, progress, cache_dir)
    assert data.query_features is not None
    data.features = data.query_features[:, 0].copy()
    novel = prompt_inputs(novel_prompts(cfg.novel_prompts, cfg.seed), "minilm", None)
    gate_data = GateData(data, novel, cfg.novel_colours)
    model = ckpt.model
    model.requires_grad_(False)
    assert model.context_gate is not None
    model.context_gate.requires_grad_(True)
    optimizer = torch.optim.AdamW(model.context_gate.parameters(), lr=cfg.lr,
                                  weight_decay=cfg.weight_decay)  # fmt: skip
    rng = np.random.default_rng(cfg.seed)
    history: list[list[float]] = []
    began = time.perf_counter()
    model.train()
    bar = tqdm(range(cfg.steps), desc="gate", unit="step", disable=not progress)
    for step in bar:
        for group in optimizer.param_groups:  # cosine to a tenth
            group["lr"] = cfg.lr * (0.55 + 0.45 * np.cos(np.pi * step / cfg.steps))
        rows = rng.choice(gate_data.training_rows, cfg.batch_size, replace=False)
        generator = torch.Generator().manual_seed(cfg.seed * 1_000_003 + step)
        loss, accuracy = gate_loss(model, gate_data.batches(rows, generator))
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        history.append([float(loss.detach()), *accuracy])
        recent = np.mean(history[-50:], axis=0)
        bar.set_postfix(loss=f"{recent[0]:.3f}", **{k.split()[0]: f"{a:.2f}"
                        for k, a in zip(KINDS, recent[1:], strict=True)})  # fmt: skip
    model.eval()
    held_out = validate(model, gate_data, cfg.batch_size, cfg.seed)
    last = np.mean(history[-50:], axis=0).tolist()
    ckpt.meta.training["gate"] = {
        "config": dataclasses.asdict(cfg),
        "demos_dirs": [Path(p).name for p in demos_dirs],
        "queries": len(data),
        "last_50": dict(zip(("loss", *KINDS), last, strict=True)),
        "validation_accuracy": held_out,
        "seconds": time.perf_counter() - began,
    }
    save_checkpoint(out, ckpt)
    return ckpt
