"""Serving-path latency with DROID-sized observations over a real uvicorn websocket.

A 20-demo task is uploaded over REST, then one robot streams observations (three
224x224x3 images + state) and we report p50/p99 of: round trip (client side),
server infer_ms, retrieval_ms, and overhead = round trip - infer_ms (transport,
msgpack, validation). Retrieval alone (FAISS over the task's steps) is timed
separately too.

    .venv/bin/python benchmarks/bench_serving.py [--policy retrieve-and-play] [--queries 300]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
from live_server import running_server
from tqdm import tqdm

from client import schema
from client.rest import RestClient
from client.websocket_policy import WebsocketPolicy
from server.settings import Settings


def synthetic_demo(steps: int, seed: int) -> dict[str, np.ndarray]:
    """A smooth random walk of images and joints: frames change a little each step."""
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 255, (3, 224, 224, 3)).astype(np.int16)
    drift = np.cumsum(rng.integers(-3, 4, (steps, 3, 1, 1, 3)), axis=0)
    frames = np.clip(base[None] + drift, 0, 255).astype(np.uint8)  # (T, 3, 224, 224, 3)
    state = np.cumsum(rng.normal(0, 0.02, (steps, 8)), axis=0).astype(np.float32)
    actions = np.clip(rng.normal(0, 0.3, (steps, 8)), -1, 1).astype(np.float32)
    return {
        schema.TOP_IMAGE: frames[:, 0],
        schema.SIDE_IMAGE: frames[:, 1],
        schema.WRIST_IMAGE: frames[:, 2],
        schema.STATE: state,
        schema.ACTIONS: actions,
    }


def droid_observation(demo: dict[str, np.ndarray], step: int, prompt: str) -> dict:
    """Step ``step`` of a demo as openpi's DROID example sends it (both exterior cameras)."""
    return {
        "observation/exterior_image_1_left": demo[schema.TOP_IMAGE][step],
        "observation/exterior_image_2_left": demo[schema.SIDE_IMAGE][step],
        "observation/wrist_image_left": demo[schema.WRIST_IMAGE][step],
        "observation/joint_position": demo[schema.STATE][step][:7].astype(np.float64),
        "observation/gripper_position": demo[schema.STATE][step][7:].astype(np.float64),
        "prompt": prompt,
    }


def percentiles(values: list[float]) -> str:
    p50, p99 = np.percentile(values, [50, 99])
    return f"p50 {p50:7.2f} ms   p99 {p99:7.2f} ms"


def bench_index(rows: int, dim: int, exact: bool, queries: int = 1000) -> tuple[list[float], float]:
    """k=4 search timings over smooth random-walk embeddings, and recall@4 vs brute force."""
    from retrieval_store.index import StepIndex

    rng = np.random.default_rng(0)
    demos = 20
    walk = np.cumsum(rng.normal(scale=0.05, size=(demos, rows // demos, dim)), axis=1)
    embeddings = [d.astype(np.float32) for d in np.abs(rng.normal(size=(demos, 1, dim))) + walk]
    index = StepIndex(embeddings, exact=exact)
    all_rows = np.concatenate(embeddings)
    probes = all_rows[rng.integers(0, len(all_rows), queries)]
    probes = (probes + rng.normal(scale=0.05, size=probes.shape)).astype(np.float32)
    timings, recalls = [], []
    for probe in probes:
        start = time.perf_counter()
        hits = index.search(probe[None], 4)[0]
        timings.append(1e3 * (time.perf_counter() - start))
        if len(recalls) < 100:
            truth = np.argsort(np.linalg.norm(all_rows - probe, axis=1))[:4]
            recalls.append(len({h.row for h in hits} & set(truth)) / 4)
    return timings, float(np.mean(recalls))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--policy", default="retrieve-and-play")
    parser.add_argument("--checkpoint", default=None)
    parser.add_argument("--demos", type=int, default=20)
    parser.add_argument("--steps", type=int, default=100, help="steps per demo")
    parser.add_argument("--queries", type=int, default=300)
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as data_dir:
        settings = Settings(data_dir=Path(data_dir), policy=args.policy, checkpoint=args.checkpoint)
        with running_server(settings) as url:
            rest = RestClient(url)
            rest.put_task("bench", "pick up the cube")
            demos = [synthetic_demo(args.steps, seed) for seed in range(args.demos)]
            upload_start = time.perf_counter()
            rest.upload_demos("bench", demos, progress=True)
            upload_s = time.perf_counter() - upload_start
            info = rest.info()
            round_trips, infer, retrieval, overhead = [], [], [], []
            probe = synthetic_demo(args.queries, seed=999)
            with WebsocketPolicy(f"{url}/infer?task=bench") as policy:
                for step in tqdm(range(args.queries), desc="queries"):
                    obs = {key: probe[key][step] for key in schema.IMAGE_KEYS}
                    obs[schema.STATE] = probe[schema.STATE][step]
                    start = time.perf_counter()
                    result = policy.infer(obs)
                    total = 1e3 * (time.perf_counter() - start)
                    if step < 10:  # warm-up
                        continue
                    timing = result["server_timing"]
                    round_trips.append(total)
                    infer.append(timing["infer_ms"])
                    retrieval.append(timing["retrieval_ms"])
                    overhead.append(total - timing["infer_ms"])

    rows = args.demos * args.steps
    print(
        f"\npolicy {info['policy']}, encoder {info['encoder']}, {args.demos} demos x "
        f"{args.steps} steps = {rows} indexed steps; {len(round_trips)} queries"
    )
    print(
        f"upload: {upload_s:.1f} s for {args.demos} demos "
        f"({upload_s / args.demos:.2f} s/demo, embedding included)"
    )
    print(f"round trip        {percentiles(round_trips)}")
    print(f"server infer_ms   {percentiles(infer)}")
    print(f"retrieval_ms      {percentiles(retrieval)}   (k-NN + gathering 4 neighbours)")
    print(f"overhead          {percentiles(overhead)}   (round trip - infer_ms)")
    dim = 4 * 1280
    for exact in (False, True):
        timings, recall = bench_index(rows, dim, exact)
        name = "exhaustive L2    " if exact else "sketch + re-rank "
        print(f"{name} {percentiles(timings)}   ({rows} x {dim}, k=4, recall@4 {recall:.3f})")


if __name__ == "__main__":
    main()
