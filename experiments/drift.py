"""How far the closed loop leaves the demos: the neighbours a rollout actually retrieved,
scored against the demos' aux labels.

    python -m experiments.drift EVAL_DIR DEMOS_DIR [--encoder efficientnet-lite0@160/wrist]
        [--cache-dir DIR] [--out FILE.json]

EVAL_DIR is an in-context evaluation (experiments.mastery: episodes/METHOD/TASK/episode_*.json,
run with --trace); DEMOS_DIR/TASK holds the demos its servers were taught, with aux labels
(sim_client.labels). Per method and task:

  offset mismatch   for every query before the episode's first gripper close, how far (x, y)
                    the hand-to-object offset at the retrieved demo step is from the query's
                    own: what a copied chunk would have to correct. p50 in cm.
  at first close    how far (x, y) the hand is from the object when the gripper first closes
                    (a grasp needs ~1 cm). p50 in cm, and in how many episodes it closed.
                    Tasks done with a closed gripper (the pushes) close at step 0: they have
                    no window before it, and this is their start distance.

With --encoder, also the offset mismatch teacher-forced: every demo step's nearest step of
another demo of its task by that retrieval encoder (leave one demo out, as
experiments.neighbours), before each demo's first close. The gap between the two is how far
the closed loop's states are from the demos' for that retrieval.

Demo ids map to files by upload order: the in-context stage uploads a task's demos in name
order (client.demos.demo_paths) to a fresh store, which numbers them demo-000001, ...
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from client.chunking import first_close
from client.demos import aux_labels_path, demo_paths
from client.schema import GRIPPER_INDEX
from experiments.neighbours import copied_error, nearest_rows, report
from model.data import load_demos
from model.encoders import make_encoder
from model.train import DEFAULT_CACHE_DIR
from sim_client.goals import AUX_DIM
from sim_client.tasks import SCENE_ITEMS

# sim_client.tasks.aux_labels: the goal's aux target (the task's primary object first), the
# scene items' slots, then the TCP
OBJECT_XY = slice(0, 2)
TCP_COLUMN = AUX_DIM + 3 * len(SCENE_ITEMS)
TCP_XY = slice(TCP_COLUMN, TCP_COLUMN + 2)


def hand_to_object(aux: np.ndarray) -> np.ndarray:
    """(T, aux) labels -> (T, 2) object minus TCP, metres."""
    return aux[:, OBJECT_XY] - aux[:, TCP_XY]


def demo_offsets(task_demos: Path) -> dict[str, np.ndarray]:
    """demo id -> (T, 2) hand-to-object offsets of that uploaded demo."""
    offsets = {}
    for number, path in enumerate(demo_paths(task_demos), start=1):
        aux_file = aux_labels_path(path)
        if not aux_file.is_file():
            raise SystemExit(f"{path} has no aux labels ({aux_file}); make them with "
                             "python -m sim_client.labels")  # fmt: skip
        offsets[f"demo-{number:06d}"] = hand_to_object(np.load(aux_file, allow_pickle=False))
    return offsets


def episode_figures(
    episode: dict, offsets: dict[str, np.ndarray]
) -> tuple[list[float], float | None]:
    """(offset mismatches in cm of the queries before the first close, hand-object cm at
    the first close or None)."""
    trace = episode.get("trace")
    if not trace:
        raise SystemExit(f"episode {episode.get('episode')} has no trace; evaluate with --trace")
    tcp, target = np.asarray(trace["tcp"]), np.asarray(trace["target"])
    own = target[:, :2] - tcp[:, :2]
    close = first_close(np.asarray(trace["action"])[:, GRIPPER_INDEX])
    mismatches = []
    for query in episode.get("queries", []):
        nearest, step = query.get("nearest"), query["step"]
        if nearest is None or step >= min(close, len(own)):
            continue
        demo = offsets[nearest["demo_id"]]
        copied = demo[min(nearest["step"], len(demo) - 1)]
        mismatches.append(100 * float(np.linalg.norm(own[step] - copied)))
    at_close = 100 * float(np.linalg.norm(own[close])) if close < len(own) else None
    return mismatches, at_close


def closed_loop(episodes: Path, offsets: dict[str, np.ndarray]) -> dict:
    """The figures of one method's episodes on one task; ``offsets`` its demo_offsets."""
    mismatches: list[float] = []
    at_close: list[float] = []
    files = sorted(episodes.glob("episode_*.json"))
    for path in files:
        queries, closed = episode_figures(json.loads(path.read_text()), offsets)
        mismatches += queries
        if closed is not None:
            at_close.append(closed)
    return {
        "episodes": len(files),
        "queries": len(mismatches),
        "mismatch_cm_p50": float(np.median(mismatches)) if mismatches else None,
        "closed": len(at_close),
        "at_first_close_cm_p50": float(np.median(at_close)) if at_close else None,
    }


def teacher_forced(task_demos: Path, encoder_spec: str, cache_dir: Path) -> float | None:
    """p50 offset mismatch (cm) of every demo step's leave-one-demo-out nearest step by the
    retrieval encoder, over the steps before each demo's first close (None where the demos
    close at once, as the push tasks do)."""
    encoder = make_encoder(encoder_spec, "auto")
    demos = load_demos(task_demos, encoder, encoder.image_size, cache_dir)
    if len(demos) < 2 or any(d.aux is None for d in demos):
        raise SystemExit(f"{task_demos}: leaving one demo out needs >= 2 demos with aux labels")
    near = nearest_rows([d.retrieval for d in demos])
    offsets = [hand_to_object(d.aux) for d in demos]  # type: ignore[arg-type]
    mismatches = copied_error(offsets, near, "distance")
    before = np.concatenate(
        [np.arange(len(d.actions)) < first_close(d.actions[:, GRIPPER_INDEX]) for d in demos]
    )
    return 100 * float(np.median(mismatches[before])) if before.any() else None


def score(eval_dir: Path, demos_dir: Path, encoder: str | None, cache_dir: Path) -> dict:
    """method -> task -> figures (and "teacher-forced" -> task -> cm with an encoder)."""
    results: dict = {}
    offsets: dict[str, dict[str, np.ndarray]] = {}  # per task, read once for every method
    for method_dir in sorted(p for p in (eval_dir / "episodes").iterdir() if p.is_dir()):
        for task_dir in sorted(p for p in method_dir.iterdir() if p.is_dir()):
            task = task_dir.name
            if task not in offsets:
                offsets[task] = demo_offsets(demos_dir / task)
            results.setdefault(method_dir.name, {})[task] = closed_loop(task_dir, offsets[task])
    if encoder:
        tasks = sorted({t for by_task in results.values() for t in by_task})
        results["teacher-forced"] = {
            t: teacher_forced(demos_dir / t, encoder, cache_dir) for t in tasks
        }
    return results


def _cm(value: float | None) -> str:
    return "-" if value is None else f"{value:.1f}"


def table(results: dict) -> str:
    reference = results.get("teacher-forced", {})
    rows = [
        "| method | task | episodes | offset mismatch before the first close, p50 cm | "
        "teacher-forced, p50 cm | hand to object at the first close, p50 cm (closed) |",
        "|---|---|---|---|---|---|",
    ]
    for method, by_task in results.items():
        if method == "teacher-forced":
            continue
        for task, f in by_task.items():
            rows.append(
                f"| {method} | {task} | {f['episodes']} | {_cm(f['mismatch_cm_p50'])} | "
                f"{_cm(reference.get(task))} | {_cm(f['at_first_close_cm_p50'])} "
                f"({f['closed']}) |"
            )
    return "\n".join(rows) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("eval_dir", type=Path, help="an in-context evaluation: episodes/METHOD/TASK/")
    p.add_argument("demos", type=Path, help="DIR/<task_id>/demo_*.npz with aux labels")
    p.add_argument("--encoder", help="retrieval encoder spec for the teacher-forced column")
    p.add_argument("--cache-dir", type=Path, default=DEFAULT_CACHE_DIR)
    p.add_argument("--out", type=Path, help="write the figures here as JSON")
    a = p.parse_args(argv)
    results = score(a.eval_dir, a.demos, a.encoder, a.cache_dir)
    report(table(results), results, a.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
