"""Prompt encoders on held-out prompts: what each one gives the network to work with.

    python -m benchmarks.bench_model_prompts

A representation-level check (no policy is trained): for each held-out task
prompt of the sim suite, the nearest priming prompt under frozen MiniLM
(cosine) and the share of its words that the learned word embedding has never
seen (those map to one shared "unknown" vector), plus MiniLM's encode time.
"""

from __future__ import annotations

import json
import time

import numpy as np

from model.text import MiniLM, WordVocabulary, words
from sim_client import tasks as task_lib


def main() -> None:
    priming = [t.prompt for t in task_lib.tasks_in_split(task_lib.PRIMING)]
    held_out = [t.prompt for t in task_lib.tasks_in_split(task_lib.HELD_OUT)]
    vocabulary = WordVocabulary.fit(priming)
    known = set(vocabulary.words)
    encoder = MiniLM()
    prime_vectors = encoder.embed(priming)
    began = time.perf_counter()
    held_vectors = encoder.embed(held_out)
    encode_ms = 1e3 * (time.perf_counter() - began) / len(held_out)
    rows = []
    for prompt, vector in zip(held_out, held_vectors, strict=True):
        similarity = prime_vectors @ vector
        best = int(np.argmax(similarity))
        prompt_words = words(prompt)
        unknown = [w for w in prompt_words if w not in known]
        rows.append(
            {
                "held_out": prompt,
                "minilm_nearest_priming": priming[best],
                "minilm_cosine": round(float(similarity[best]), 3),
                "unknown_words": unknown,
                "unknown_word_share": round(len(unknown) / len(prompt_words), 3),
            }
        )
    print(
        json.dumps(
            {
                "priming_vocabulary": len(known),
                "minilm_encode_ms_per_prompt": round(encode_ms, 2),
                "held_out": rows,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
