"""What docs/RESULTS.md shows, drawn from the evaluation outputs under the work dir's eval/.

docs/results.json                 the five methods x held-out tasks (issue format), the
                                  ablation's ricl-Ndemos methods, the base on the priming
                                  tasks (the gate) and the no-loss check
docs/results/tables.md            per-task and aggregate tables, ablation, no-loss
docs/results/success.png          stacked waypoint bars per task and method
docs/results/aggregate.png        aggregate full-task success and waypoint rates
docs/results/ablation.png         RICL success vs number of retrieval demos
docs/results/retrieval.png        query top images and their 4 retrieved neighbours
docs/results/rollout-TASK.gif     base | RICL, the same initial condition
"""

from __future__ import annotations

import json
from pathlib import Path

import imageio.v3 as iio
import matplotlib
import numpy as np

from experiments.workdir import calibrations
from sim_client import evaluate
from sim_client import tasks as task_lib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

GIF_STRIDE = 3  # keep every 3rd control step (5 Hz) so the gifs stay ~1.5 MB
# model.gate.THRESHOLD, not imported: the experiments' driver imports no torch (a test checks)
GATE_THRESHOLD = 0.5
METHOD_ORDER = ("base", "retrieve-and-play", "ricl", "base-finetuned", "ricl-finetuned")


def ordered(results: evaluate.Results) -> evaluate.Results:
    return {m: results[m] for m in METHOD_ORDER if m in results} | {
        m: c for m, c in results.items() if m not in METHOD_ORDER
    }


def rates(cells: dict[str, dict]) -> tuple[float, float, int]:
    """(full-task success rate, mean waypoint rate, episodes) over a method's tasks."""
    episodes = sum(c["episodes"] for c in cells.values())
    successes = sum(c["successes"] for c in cells.values())
    waypoint_rates = [
        np.mean([count / c["episodes"] for count in c["waypoints"].values()])
        for c in cells.values()
        if c["episodes"] and c["waypoints"]
    ]
    return successes / max(episodes, 1), float(np.mean(waypoint_rates or [0.0])), episodes


def aggregate_table(results: evaluate.Results) -> str:
    lines = [
        "| method | full-task success | mean waypoint rate | episodes |",
        "|---|---|---|---|",
    ]
    for method, cells in results.items():
        success, waypoints, n = rates(cells)
        lines.append(f"| {method} | {100 * success:.1f} % | {100 * waypoints:.1f} % | {n} |")
    return "\n".join(lines) + "\n"


def plot_aggregate(results: evaluate.Results, path: Path) -> None:
    methods = list(results)
    success, waypoints = zip(*[rates(results[m])[:2] for m in methods], strict=True)
    x = np.arange(len(methods))
    fig, ax = plt.subplots(figsize=(6.5, 3.4))
    ax.bar(x - 0.2, 100 * np.array(waypoints), 0.4, label="mean waypoint rate", color="#9ecae1")
    ax.bar(x + 0.2, 100 * np.array(success), 0.4, label="full-task success", color="#08519c")
    ax.set_xticks(x, methods, rotation=15)
    ax.set_ylabel("% of episodes")
    ax.set_ylim(0, 100)
    ax.legend(frameon=False)
    ax.set_title("held-out tasks, aggregate")
    fig.tight_layout()
    fig.savefig(path, dpi=150)
    plt.close(fig)


def latest_calibration(checkpoint: Path) -> dict | None:
    """The last ``model.train calibrate`` record in CHECKPOINT's config, if any."""
    records = calibrations(checkpoint)
    return records[-1] if records else None


def plot_calibration(record: dict, path: Path) -> None:
    """The calibration's error of the interpolated output against lambda, the chosen one
    marked: how much the serving lambda matters, and which side of it is worse."""
    (key,) = [k for k in record if k.endswith("_by_lambda")]
    lambdas, errors = zip(*sorted((float(k), v) for k, v in record[key].items()), strict=True)
    fig, ax = plt.subplots(figsize=(5.5, 3.2))
    ax.plot(lambdas, errors, "o-", color="#08519c")
    chosen = record["serve_lambda"]
    ax.axvline(chosen, color="#999999", linestyle="--", label=f"served lambda = {chosen:g}")
    ax.set_xscale("log")
    ax.set_xlabel("lambda (w = exp(-lambda d / d_max))")
    ax.set_ylabel(key.removesuffix("_by_lambda").replace("_", " "))
    ax.set_title(
        f"{record['head']} head, {record['queries']} queries from {Path(record['demos_dir']).name}"
    )
    ax.legend(frameon=False)
    fig.tight_layout()
    fig.savefig(path, dpi=150)
    plt.close(fig)


MAIN_DEMOS = 20  # the main run's buffers: the ablation's last point


def ablation_methods(main: evaluate.Results, ablation: evaluate.Results) -> evaluate.Results:
    """ricl-Ndemos for each N, the main RICL run as ricl-20demos, fewest demos first."""
    methods = dict(ablation)
    if "ricl" in main:
        methods[f"ricl-{MAIN_DEMOS}demos"] = main["ricl"]
    return dict(sorted(methods.items(), key=lambda m: demo_count(m[0])))


def demo_count(method: str) -> int:
    return int(method.removeprefix("ricl-").removesuffix("demos"))


def plot_ablation(methods: evaluate.Results, path: Path) -> None:
    """Aggregate full-task success and mean waypoint rate against the demos uploaded."""
    counts = [demo_count(m) for m in methods]
    success, waypoints = zip(*[rates(c)[:2] for c in methods.values()], strict=True)
    fig, ax = plt.subplots(figsize=(4.2, 3.2))
    ax.plot(counts, 100 * np.array(success), "o-", color="#08519c", label="full-task success")
    ax.plot(counts, 100 * np.array(waypoints), "s--", color="#6baed6", label="mean waypoint rate")
    ax.set_xticks(counts)
    ax.set_xlabel("retrieval demos uploaded per task")
    ax.set_ylabel("% of episodes")
    ax.set_ylim(-5, 105)
    ax.set_title("RICL, held-out tasks", fontsize=9)
    ax.legend(fontsize=7, frameon=False)
    fig.tight_layout()
    fig.savefig(path, dpi=150)
    plt.close(fig)


# --- side-by-side rollouts -------------------------------------------------------------
def _label(frames: np.ndarray, text: str) -> np.ndarray:
    from PIL import Image, ImageDraw

    labelled = []
    for frame in frames:
        image = Image.fromarray(frame)
        ImageDraw.Draw(image).text((4, 2), text, fill=(255, 255, 0))
        labelled.append(np.asarray(image))
    return np.stack(labelled)


def side_by_side(left: Path, right: Path, labels: tuple[str, str], path: Path) -> None:
    """Two episode gifs stacked vertically, frame by frame; the shorter holds its last frame."""
    a, b = (iio.imread(p, index=None)[..., :3] for p in (left, right))
    length = max(len(a), len(b))
    a, b = (np.concatenate([x, np.repeat(x[-1:], length - len(x), 0)]) for x in (a, b))
    a, b = _label(a, labels[0]), _label(b, labels[1])
    frames = np.concatenate([a, b], axis=1)[::GIF_STRIDE, ::2, ::2]  # half size
    iio.imwrite(path, frames, duration=1000 * GIF_STRIDE / 15, loop=0)


def pick_episode(main: Path, task: str) -> int:
    """An episode RICL solved and the base VLA did not, else one RICL got furthest in."""

    def record(method: str, i: int) -> dict:
        return json.loads((main / "episodes" / method / task / f"episode_{i:04d}.json").read_text())

    episodes = sorted((main / "episodes" / "ricl" / task).glob("episode_*.json"))
    scored = []
    for i in range(len(episodes)):
        ricl, base = record("ricl", i), record("base", i)
        scored.append(
            (ricl["success"] and not base["success"], sum(ricl["waypoints"].values()), -i)
        )
    return -max(scored)[2]


def gif_tasks(results: evaluate.Results, count: int = 3) -> list[str]:
    """The tasks where RICL did best (full successes, then waypoints), for the gifs."""
    cells = results.get("ricl", {})
    return sorted(
        cells, key=lambda t: (-cells[t]["successes"], -sum(cells[t]["waypoints"].values()))
    )[:count]


# --- retrieval figure ------------------------------------------------------------------
def retrieval_figure(
    data_dir: Path, encoder_spec: str, tasks: list[str], seed: int, path: Path
) -> None:
    """Row per task: the query's image of the camera the encoder retrieves by (initial
    condition `seed`, episode 0), then its 4 nearest demo steps in the server's buffer, with
    the L2 distance."""
    from model.encoders import make_encoder
    from retrieval_store.encoder import embed_frames, retrieval_cameras, retrieval_embedding
    from retrieval_store.images import resize_batch_with_pad
    from retrieval_store.store import RetrievalStore
    from sim_client.episode import make_env, reset_episode

    encoder = make_encoder(encoder_spec)
    cameras = retrieval_cameras(encoder)
    camera = cameras[0]  # the one shown
    store = RetrievalStore(data_dir, encoder)
    store.load()
    fig, axes = plt.subplots(len(tasks), 5, figsize=(10, 2.2 * len(tasks)), squeeze=False)
    for row, task_name in zip(axes, tasks, strict=True):
        task = task_lib.get_task(task_name)
        env = make_env(task)
        obs, _ = reset_episode(env, task, seed, 0)
        env.close()
        query = obs[f"observation/{camera}_image"]
        views = {
            c: resize_batch_with_pad(obs[f"observation/{c}_image"][None], encoder.image_size)
            for c in cameras
        }
        features = embed_frames(encoder, views)
        neighbours = store.get(task_name).query(retrieval_embedding(features), 4)[0]
        row[0].imshow(query)
        row[0].set_title(f"query: {task_name} ({camera})", fontsize=7)
        for ax, n in zip(row[1:], neighbours, strict=True):
            ax.imshow(store.demo_images(task_name, n.demo_id, camera)[n.step])
            ax.set_title(f"{n.demo_id} step {n.step}, d={n.distance:.1f}", fontsize=7)
        for ax in row:
            ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def query_records(main: Path, method: str, task: str) -> list[dict]:
    queries = []
    for path in sorted((main / "episodes" / method / task).glob("episode_*.json")):
        queries += json.loads(path.read_text())["queries"]
    return queries


def _share(count: int, total: int) -> str:
    return f"{count} ({100 * count / max(total, 1):.0f} %)"


def _percentiles(values: list[float], *qs: int, digits: int = 2) -> str:
    if not values:
        return "-"
    return " / ".join(f"{np.percentile(values, q):.{digits}f}" for q in qs)


def diagnostics_row(method: str, task: str, queries: list[dict]) -> str:
    distance = [q["nearest"]["distance"] for q in queries if "nearest" in q]
    weight = [q["interpolation_weight"] for q in queries if "interpolation_weight" in q]
    differs = [q["differs_from_neighbour"] for q in queries if "differs_from_neighbour" in q]
    heads = sorted({q["action_head"] for q in queries if "action_head" in q})
    failures = sum(1 for q in queries if q.get("decode_ok") is False)
    eights = sum(1 for q in queries if q.get("executed") == 8)
    infer = [q["server_timing"]["infer_ms"] for q in queries if "server_timing" in q]
    gates = [q["context_gate"] for q in queries if "context_gate" in q]
    declined = sum(1 for g in gates if g < GATE_THRESHOLD)
    return (
        f"| {method} | {task} | {'/'.join(heads) or '-'} | {len(queries)} | "
        f"{_percentiles(distance, 10, 50, 90)} | {_percentiles(weight, 10, 50, 90, digits=4)} | "
        f"{_percentiles(differs, 10, 50, 90)} | {_share(failures, len(queries))} | "
        f"{_share(eights, len(queries))} | {_share(declined, len(gates)) if gates else '-'} | "
        f"{_percentiles(infer, 50)} |"
    )


def diagnostics_table(main: Path, methods: list[str], tasks: list[str]) -> str:
    """Per method and task, over every query of every episode: how near the nearest demo
    step was, how much the interpolation layer leaned on it, how far the network's own
    output was from the neighbour's (tokens head: share of decoded tokens where its argmax
    differs from the copy; chunk head: mean |network - neighbour| of the normalised chunk),
    how decoding went, and with a context gate (model.gate) the queries whose demos it
    declined (the base's chunk served)."""
    lines = [
        "| method | task | head | queries | nearest distance p10 / p50 / p90 | interpolation "
        "weight p10 / p50 / p90 | network vs neighbour p10 / p50 / p90 | decode failures | "
        "8-action queries | demos declined (context gate) | server infer_ms p50 |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for method in methods:
        every_task: list[dict] = []
        for task in tasks:
            queries = query_records(main, method, task)
            if queries:
                lines.append(diagnostics_row(method, task, queries))
                every_task += queries
        if every_task:
            lines.append(diagnostics_row(f"**{method}**", "**all**", every_task))
    return "\n".join(lines) + "\n"


def gate_table(gate: evaluate.Results) -> str:
    """Per head: full-task success over the priming tasks, and the per-task table."""
    return aggregate_table(gate) + "\n" + evaluate.markdown_table(gate)


def is_ablation(method: str) -> bool:
    """ricl-Ndemos: RICL with only N of each task's demos in its buffer."""
    return method.startswith("ricl-") and method.endswith("demos")


def make_all(
    main: Path,
    no_loss: Path,
    gate: Path,
    docs: Path,
    server_data_dir: Path,
    encoder_spec: str,
    eval_seed: int,
    no_loss_tasks: tuple[str, ...],
    serving: dict[str, str] | None = None,
) -> None:
    """``main``: the held-out results (the ablation's ricl-Ndemos methods among them);
    ``gate``: the base on the priming tasks (method "base", or the one its selection.json
    names); ``no_loss``: RICL on priming tasks with unrelated demos in its buffers."""
    out = docs / "results"
    out.mkdir(parents=True, exist_ok=True)
    everything = ordered(evaluate.read_results(main))
    results = {m: c for m, c in everything.items() if m in METHOD_ORDER}
    ablated = {m: c for m, c in everything.items() if is_ablation(m)}
    extra = {m: c for m, c in everything.items() if m not in METHOD_ORDER and m not in ablated}
    gate_results = evaluate.read_results(gate)
    selection_file = gate / "selection.json"
    selection = json.loads(selection_file.read_text()) if selection_file.is_file() else {}
    served = gate_results.get(selection.get("method", "base"), {})  # the base as served
    ablation_results = ablation_methods(results, ablated)
    no_loss_results = evaluate.read_results(no_loss)
    if served:  # the gate ran the same seeded initial conditions
        no_loss_results["base"] = {t: served[t] for t in no_loss_tasks if t in served}
    record = {
        "methods": {**results, **ablation_results},
        "priming": {**gate_results, "base": served},
        "no_loss": no_loss_results,
        "other_heads": extra,
        "serving": serving or {k: selection.get(k) for k in ("serve_head", "schedule")},
    }
    (docs / "results.json").write_text(json.dumps(record, indent=2) + "\n")
    evaluate.plot_results(results, out / "success.png")
    plot_aggregate(results, out / "aggregate.png")
    sections = []
    if gate_results:
        sections.append(
            "## The gate: the base VLA on the priming tasks\n\n" + gate_table(gate_results)
        )
    sections += [
        "## Held-out tasks, aggregate\n\n" + aggregate_table({**results, **extra}),
        "## Held-out tasks, per task\n\n" + evaluate.markdown_table({**results, **extra}),
    ]
    if len(ablation_results) > 1:
        plot_ablation(ablation_results, out / "ablation.png")
        sections.append(
            "## Ablation: retrieval demos per held-out task\n\n"
            + aggregate_table(ablation_results)
            + "\n"
            + evaluate.markdown_table(ablation_results)
        )
    if no_loss_results:
        sections.append(
            "## No loss of capabilities (priming tasks, other tasks' demos in the buffer)\n\n"
            + aggregate_table(no_loss_results)
            + "\n"
            + evaluate.markdown_table(no_loss_results)
        )
    tasks = list(dict.fromkeys(t for cells in results.values() for t in cells))
    methods = [m for m in (*METHOD_ORDER, *extra) if m in everything]
    diagnostics = diagnostics_table(main, methods, tasks)
    sections.append("## Retrieval and decoding during the rollouts\n\n" + diagnostics)
    (out / "tables.md").write_text("\n".join(sections))
    for task in gif_tasks(results):
        if (main / "episodes" / "base" / task / "episode_0000.gif").is_file():  # --video gif
            i = pick_episode(main, task)
            side_by_side(
                main / "episodes" / "base" / task / f"episode_{i:04d}.gif",
                main / "episodes" / "ricl" / task / f"episode_{i:04d}.gif",
                ("base VLA", "RICL-VLA"),
                out / f"rollout-{task}.gif",
            )
    retrieval_figure(
        server_data_dir,
        encoder_spec,
        tasks[:3],
        eval_seed,
        out / "retrieval.png",
    )
