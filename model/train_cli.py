"""The command line of model/train.py (``python -m model.train ...``): argparse over the
library's functions, every default taken from the TrainConfig dataclass."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from model.checkpoint import read_config
from model.data import load_demos
from model.model import CHUNK_HEADS, RiclConfig
from model.train import (
    DEFAULT_CACHE_DIR,
    HEADS,
    LAMBDA_GRID,
    TrainConfig,
    calibrate,
    finetune,
    native_bf16,
    pretrain_front_end,
    prime,
    set_serving,
)
from model.train_gate import GateConfig, train_gate

# The retrieval encoder's runtime when caching demos' embeddings: ONNX Runtime where it applies
# gives the torch module's features (to ~1e-5, tests/test_onnx_encoder.py) ~2.3x faster here.
RUNTIME = "auto"
# The command line's defaults: TrainConfig's, with each subcommand's schedule.
PRIME_DEFAULTS = TrainConfig(epochs=10.0, lr=3e-4, warmup_steps=300)
FINETUNE_DEFAULTS = TrainConfig(epochs=20.0, lr=1e-4, warmup_steps=50)


def _add_train_args(p: argparse.ArgumentParser, defaults: TrainConfig) -> None:
    p.add_argument("--out", required=True, type=Path, help="checkpoint directory to write")
    p.add_argument("--epochs", type=float, default=defaults.epochs)
    p.add_argument("--batch-size", type=int, default=defaults.batch_size)
    p.add_argument("--lr", type=float, default=defaults.lr)
    p.add_argument("--warmup", type=int, default=defaults.warmup_steps)
    p.add_argument("--seed", type=int, default=defaults.seed)
    p.add_argument("--checkpoint-every", type=int, default=defaults.checkpoint_every)
    p.add_argument("--max-steps", type=int, default=defaults.max_steps)
    p.add_argument("--heads", choices=HEADS, default=defaults.heads, help="which heads to train")
    p.add_argument("--chunk-loss-weight", type=float, default=defaults.chunk_loss_weight)
    p.add_argument(
        "--aux-loss-weight",
        type=float,
        default=defaults.aux_loss_weight,
        help="weight of the privileged aux targets (demos with .aux.npy files)",
    )
    p.add_argument(
        "--wrong-prompt",
        type=float,
        default=defaults.wrong_prompt,
        help="chance per context that every group gets another task's prompt",
    )
    p.add_argument("--unrelated-neighbours", type=float, default=defaults.unrelated_neighbours,
                   help="chance per context that the neighbours come from other tasks")  # fmt: skip
    p.add_argument("--state-dropout", type=float, default=defaults.state_dropout,
                   help="chance per context of hiding the query joint positions")  # fmt: skip
    p.add_argument("--cue-dropout", type=float, default=defaults.cue_dropout,
                   help="with --object-cue: chance per context that the neighbours' object "
                        "cues read absent (as for a demo that grasps nothing)")  # fmt: skip
    p.add_argument("--unfinished-index", action="store_true",
                   help="training retrieval picks no demo's steps after its last release; "
                        "the server then retrieves so by default "
                        "(RICL_INDEX_FINISHED_STEPS)")  # fmt: skip
    p.add_argument("--no-shift", action="store_true", help="no random-shift augmentation")
    p.add_argument("--freeze-front-end", action="store_true",
                   help="keep the front end fixed; its features are computed once")  # fmt: skip
    p.add_argument("--wrist-relative", action="store_true",
                   help="wrist camera slot heads: items relative to the hand")  # fmt: skip
    p.add_argument("--feature-views", type=int, default=defaults.feature_views,
                   help="with --freeze-front-end: versions of each step's features "
                   "(one unshifted, the rest randomly shifted)")  # fmt: skip
    p.add_argument("--refresh-every", type=int, default=defaults.refresh_every,
                   help="steps between neighbour-feature refreshes (0: each epoch)")  # fmt: skip
    p.add_argument("--pool-size", type=int, default=defaults.pool_size,
                   help="demos per training retrieval pool (0: the whole task)")  # fmt: skip
    p.add_argument(
        "--fp32",
        action="store_true",
        help="no bfloat16 autocast (the default on CPUs without AVX512-BF16 or AMX)",
    )
    p.add_argument(
        "--cache-dir",
        type=Path,
        default=DEFAULT_CACHE_DIR,
        help="cache of small images and retrieval embeddings (keyed by demo file hash)",
    )
    p.add_argument("--resume", action="store_true", help="continue from OUT's last checkpoint")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")


def _train_config(args: argparse.Namespace) -> TrainConfig:
    return TrainConfig(
        epochs=args.epochs,
        batch_size=args.batch_size,
        lr=args.lr,
        warmup_steps=args.warmup,
        seed=args.seed,
        checkpoint_every=args.checkpoint_every,
        max_steps=args.max_steps,
        heads=args.heads,
        chunk_loss_weight=args.chunk_loss_weight,
        aux_loss_weight=args.aux_loss_weight,
        wrong_prompt=args.wrong_prompt,
        unrelated_neighbours=args.unrelated_neighbours,
        state_dropout=args.state_dropout,
        cue_dropout=args.cue_dropout,
        index_finished=not args.unfinished_index,
        shift=not args.no_shift,
        refresh_every=args.refresh_every,
        pool_size=args.pool_size or None,
        bf16=False if args.fp32 else native_bf16(),
        front_end_steps=getattr(args, "front_end_steps", 0),
        freeze_front_end=args.freeze_front_end,
        feature_views=args.feature_views,
        wrist_relative=args.wrist_relative,
    )


def parse_shard(text: str) -> tuple[int, int]:
    index, sep, count = text.partition("/")
    try:
        shard = int(index), int(count)
    except ValueError:
        shard = (-1, 0)
    if not sep or not 0 <= shard[0] < shard[1]:
        raise argparse.ArgumentTypeError(f"--shard takes I/N with 0 <= I < N, got {text!r}")
    return shard


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m model.train",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("prime", help="train a RICL-VLA (or --base VLA) on priming demos")
    p.add_argument("--demos", required=True, type=Path, nargs="+", help="DIR/<task_id>/demo_*.npz")
    p.add_argument("--base", action="store_true", help="the base VLA: no retrieved groups")
    p.add_argument("--init-from", type=Path, help="start from this checkpoint's weights")
    p.add_argument("--no-interpolation", action="store_true", help="ablate the layer")
    p.add_argument("--chunk-residual", action="store_true",
                   help="the chunk head regresses a correction to the nearest "
                        "neighbour's chunk")  # fmt: skip
    p.add_argument("--chunk-head", choices=CHUNK_HEADS, default="hidden",
                   help="relative: the chunk head reads only the neighbours and how the query "
                        "differs from them (model.relative); with --heads chunk it trains "
                        "alone")  # fmt: skip
    p.add_argument("--object-cue", action="store_true",
                   help="with --chunk-head relative: the head also reads where each "
                        "neighbour's grasped object is in the query's frames "
                        "(model.cue)")  # fmt: skip
    p.add_argument("--interpolation-lambda", type=float, default=10.0,
                   help="w = exp(-lambda d / d_max) in training; serving uses it too")  # fmt: skip
    p.add_argument("--encoder", default="efficientnet-lite0@160", help="retrieval encoder spec")
    p.add_argument("--prompt-encoder", choices=["minilm", "learned"], default="minilm")
    p.add_argument("--num-neighbours", type=int, default=4)
    p.add_argument("--image-size", type=int, default=RiclConfig.image_size)
    p.add_argument("--d-model", type=int, default=RiclConfig.d_model)
    p.add_argument("--n-layers", type=int, default=RiclConfig.n_layers)
    p.add_argument("--n-heads", type=int, default=RiclConfig.n_heads)
    p.add_argument("--fast-scale", type=float, default=10.0)
    p.add_argument("--fast-vocab", type=int, default=1024)
    p.add_argument("--front-end-steps", type=int, default=0,
                   help="first train the front end alone (slot loss) this many steps")  # fmt: skip
    _add_train_args(p, PRIME_DEFAULTS)
    f = sub.add_parser("finetune", help="finetune a checkpoint on one task's demos")
    f.add_argument("--task-demos", required=True, type=Path, help="DIR with task.json + demos")
    f.add_argument("--from", dest="from_checkpoint", required=True, type=Path)
    _add_train_args(f, FINETUNE_DEFAULTS)
    c = sub.add_parser("features", help="fill the demo caches (no training)")
    c.add_argument("--demos", required=True, type=Path, nargs="+", help="DIR/<task_id>/...")
    c.add_argument("--encoder", default="efficientnet-lite0@160",
                   help="retrieval encoder spec; 'none': the small images only")  # fmt: skip
    c.add_argument("--image-size", type=int, default=RiclConfig.image_size)
    c.add_argument("--shard", type=parse_shard, default=(0, 1), help="I/N: every N-th demo from I")
    c.add_argument("--cache-dir", type=Path, default=DEFAULT_CACHE_DIR)
    c.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    e = sub.add_parser("front-end", help="train only the visual front end to locate items")
    e.add_argument("--demos", required=True, type=Path, nargs="+", help="DIR/<task_id>/demo_*")
    e.add_argument("--from", dest="init_from", required=True, type=Path, help="a checkpoint")
    e.add_argument("--out", required=True, type=Path)
    e.add_argument("--steps", type=int, default=3000)
    e.add_argument("--wrist-relative", action="store_true",
                   help="wrist camera slot heads: items relative to the hand")  # fmt: skip
    e.add_argument("--lr", type=float, default=1e-3)
    e.add_argument("--batch-size", type=int, default=64)
    e.add_argument("--cache-dir", type=Path, default=DEFAULT_CACHE_DIR)
    e.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    v = sub.add_parser("serve", help="set a checkpoint's serving defaults (weights untouched)")
    v.add_argument("checkpoint", type=Path)
    v.add_argument("--head", choices=("tokens", "chunk"), help="the action head served")
    v.add_argument("--lambda", dest="lam", type=float, help="the interpolation lambda served")
    v.add_argument("--hide-joints", choices=("yes", "no"),
                   help="serve with the query joints hidden (state dropout)")  # fmt: skip
    v.add_argument("--index-finished", choices=("yes", "no"),
                   help="no: the server's index leaves out demos' steps after their last "
                        "release (RICL_INDEX_FINISHED_STEPS' default)")  # fmt: skip
    v.add_argument("--state-weight", type=float,
                   help="retrieval ranks by image distance + this x the arm's joint distance "
                        "(RICL_RETRIEVAL_STATE_WEIGHT's default; 0: the image alone)")  # fmt: skip
    v.add_argument("--reason", required=True,
                   help="how the values were chosen (recorded in the checkpoint)")  # fmt: skip
    g = sub.add_parser("gate", help="a RICL-VLA with a context gate and the base as fallback "
                       "(model.gate, model.train_gate)")  # fmt: skip
    g.add_argument("--ricl", required=True, type=Path, help="a relative-head cue RICL-VLA")
    g.add_argument("--base", required=True, type=Path, help="the base VLA to fall back on")
    g.add_argument("--demos", required=True, type=Path, nargs="+", help="priming demo dirs")
    g.add_argument("--out", required=True, type=Path)
    g.add_argument("--steps", type=int, default=GateConfig.steps)
    g.add_argument("--batch-size", type=int, default=GateConfig.batch_size)
    g.add_argument("--seed", type=int, default=GateConfig.seed)
    g.add_argument("--novel-colours", type=float, default=GateConfig.novel_colours,
                   help="chance that a novel-prompt context's demos show a random grasp "
                        "colour (model.train_gate.GateConfig)")  # fmt: skip
    g.add_argument("--cache-dir", type=Path, default=DEFAULT_CACHE_DIR)
    g.add_argument("--threads", type=int, default=0)
    k = sub.add_parser("calibrate", help="set the interpolation layer's serving lambda")
    k.add_argument("checkpoint", type=Path)
    k.add_argument("--demos", required=True, type=Path, help="DIR/<task_id>/demo_*.npz")
    k.add_argument("--queries", type=int, default=320, help="steps sampled as queries")
    k.add_argument("--lambdas", type=float, nargs="+", default=list(LAMBDA_GRID))
    k.add_argument("--cache-dir", type=Path, default=DEFAULT_CACHE_DIR)
    k.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    return parser


def main(argv: list[str] | None = None) -> None:
    args = _parser().parse_args(argv)
    if getattr(args, "threads", None):  # serve has no --threads
        torch.set_num_threads(args.threads)

    from model.encoders import make_encoder

    if args.command == "serve":
        hide = None if args.hide_joints is None else args.hide_joints == "yes"
        finished = None if args.index_finished is None else args.index_finished == "yes"
        ckpt = set_serving(
            args.checkpoint, args.reason, args.head, args.lam, hide, finished, args.state_weight
        )
        print(json.dumps(ckpt.meta.serve_choices, indent=2))
        return
    if args.command == "front-end":
        cfg = TrainConfig(lr=args.lr, batch_size=args.batch_size, warmup_steps=100,
                          wrist_relative=args.wrist_relative)  # fmt: skip
        ckpt = pretrain_front_end(
            args.demos, args.init_from, args.out, args.steps, cfg, args.cache_dir
        )
        print(json.dumps(ckpt.meta.training["stages"][-1], indent=2))
        return
    if args.command == "gate":
        spec = read_config(args.ricl)["encoder_spec"]
        cfg = GateConfig(steps=args.steps, batch_size=args.batch_size, seed=args.seed,
                         novel_colours=args.novel_colours)  # fmt: skip
        ckpt = train_gate(args.ricl, args.base, args.demos, args.out,
                          make_encoder(spec, RUNTIME), cfg, cache_dir=args.cache_dir)  # fmt: skip
        print(json.dumps(ckpt.meta.training["gate"], indent=2))
        return
    if args.command == "calibrate":
        spec = read_config(args.checkpoint)["encoder_spec"]
        ckpt = calibrate(
            args.checkpoint,
            args.demos,
            make_encoder(spec, RUNTIME),
            queries=args.queries,
            lambdas=tuple(args.lambdas),
            cache_dir=args.cache_dir,
        )
        print(json.dumps(ckpt.meta.training["calibrations"][-1], indent=2))
        return
    if args.command == "features":
        encoder = None if args.encoder == "none" else make_encoder(args.encoder, RUNTIME)
        demos = load_demos(args.demos, encoder, args.image_size, args.cache_dir, args.shard)
        print(json.dumps({"demos": len(demos), "steps": sum(d.length for d in demos)}))
        return
    if args.command == "prime":
        if args.base and args.chunk_residual:
            raise SystemExit("--chunk-residual corrects a retrieved chunk: the --base VLA has none")
        if args.object_cue and args.chunk_head != "relative":
            raise SystemExit("--object-cue is read by the relative chunk head: add "
                             "--chunk-head relative")  # fmt: skip
        if args.cue_dropout and not args.object_cue:
            raise SystemExit("--cue-dropout hides the object cue: add --object-cue (and "
                             "--chunk-head relative), or drop it")  # fmt: skip
        if args.base and args.chunk_head == "relative":
            raise SystemExit("--chunk-head relative compares the query with neighbours: the "
                             "--base VLA retrieves none")  # fmt: skip
        config = RiclConfig(
            num_neighbours=0 if args.base else args.num_neighbours,
            interpolation=not (args.base or args.no_interpolation),
            interpolation_lambda=args.interpolation_lambda,
            chunk_residual=args.chunk_residual,
            chunk_head=args.chunk_head,
            object_cue=args.object_cue,
            prompt_encoder=args.prompt_encoder,
            image_size=args.image_size,
            d_model=args.d_model,
            n_layers=args.n_layers,
            n_heads=args.n_heads,
        )
        ckpt = prime(
            args.demos,
            args.out,
            make_encoder(args.encoder, RUNTIME),
            args.encoder,
            config,
            _train_config(args),
            init_from=args.init_from,
            fast_scale=args.fast_scale,
            fast_vocab=args.fast_vocab,
            cache_dir=args.cache_dir,
            resume=args.resume,
        )
    else:
        spec = read_config(args.from_checkpoint)["encoder_spec"]
        ckpt = finetune(
            args.task_demos,
            args.from_checkpoint,
            args.out,
            make_encoder(spec, RUNTIME),
            _train_config(args),
            cache_dir=args.cache_dir,
            resume=args.resume,
        )
    print(
        json.dumps(
            {
                "checkpoint": str(args.out),
                "parameters": ckpt.model.num_parameters(),
                **{k: ckpt.meta.training.get(k) for k in ("step", "last_50", "steps_per_s")},
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
