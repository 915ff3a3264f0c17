"""The context gate: whether the retrieved demos show the task the prompt asks for.

The relative chunk head (model.relative) reads no prompt: it adapts whatever demos it is
given to the scene, so with another task's demos under a task's name it does the other
task (docs/RESULTS.md, "no loss": 0 of 230). The gate reads the prompt beside what the
demos show (each neighbour's grasp colour, its chunk, how the query's state and object cue
differ from it) and says whether to follow them. Where it says no, a gated network serves
the chunk of its transformer over the query alone, whose weights are the base VLA's
(``RiclConfig.context_gate``; model.train gate builds such a checkpoint).

Trained with labels, on priming demos (model.train.train_gate): the query's own task's
neighbours (follow: 1), another task's under this task's prompt (do not: 0), and this
task's neighbours under a prompt no priming task has (follow: 1), which is what a new
task looks like: a prompt the base cannot carry out, demos that show it. The synthetic
prompts name objects and goals of no task in the suite (``novel_prompts``).
"""

from __future__ import annotations

import itertools
import random

import torch
import torch.nn as nn

from model import cue

THRESHOLD = 0.5  # a gate probability below this serves the base's chunk
COLOUR_WIDTH = 4  # a neighbour's grasp colour (3) and whether it has one (1)

# Objects, goals and verbs of no task in the suite (sim_client.tasks): a prompt built from
# them is one the base has never been taught, as a new task's is.
NOVEL_OBJECTS = (
    "teal sponge", "grey mug", "black marker", "silver spoon", "banana", "lime",
    "toy car", "tennis ball", "paper bag", "wooden peg", "rubber duck", "blue bottle",
    "lemon", "small plant", "pine cone", "soft toy", "glue stick", "red apple",
)  # fmt: skip
NOVEL_TEMPLATES = (
    "move the {obj} to the {side}",
    "pick up the {obj} and put it in the {place}",
    "put the {obj} on the {place}",
    "lift the {obj}",
    "slide the {obj} {side}",
    "place the {obj} next to the {place}",
    "grab the {obj} and drop it in the {place}",
)
NOVEL_SIDES = ("left", "right", "front", "back")
NOVEL_PLACES = ("basket", "plate", "drawer", "shelf", "pan", "bin", "mat")


def novel_prompts(count: int = 256, seed: int = 0) -> list[str]:
    """``count`` distinct prompts from NOVEL_TEMPLATES, objects, sides and places."""
    every = sorted(
        {
            template.format(obj=obj, side=side, place=place)
            for template, obj, side, place in itertools.product(
                NOVEL_TEMPLATES, NOVEL_OBJECTS, NOVEL_SIDES, NOVEL_PLACES
            )
        }
    )
    return random.Random(seed).sample(every, min(count, len(every)))


class ContextGate(nn.Module):
    """(prompt, neighbours) -> the logit that the neighbours show the prompt's task."""

    def __init__(
        self,
        prompt_dim: int,
        horizon: int,
        action_dim: int,
        state_dim: int,
        hidden: int = 256,
    ) -> None:
        super().__init__()
        self.prompt = nn.Sequential(nn.Linear(prompt_dim, hidden), nn.GELU())
        neighbour_width = horizon * action_dim + state_dim + COLOUR_WIDTH + cue.INPUT_WIDTH
        self.per_neighbour = nn.Sequential(
            nn.Linear(hidden + neighbour_width, hidden),
            nn.GELU(),
            nn.Linear(hidden, hidden),
            nn.GELU(),
        )
        self.out = nn.Linear(hidden, 1)

    def forward(
        self,
        prompt: torch.Tensor,
        neighbour_chunks: torch.Tensor,
        state_offsets: torch.Tensor,
        grasp_colours: torch.Tensor,
        cues: torch.Tensor,
    ) -> torch.Tensor:
        """(B, prompt_dim) the query's prompt, (B, K, horizon, action_dim) chunks, (B, K,
        state_dim) query minus neighbour states, (B, K, 3) grasp colours (NaN: none), (B, K,
        cue.INPUT_WIDTH) object cue inputs -> (B,) logits."""
        present = torch.isfinite(grasp_colours).all(-1, keepdim=True)
        colours = torch.where(present, grasp_colours, torch.zeros_like(grasp_colours))
        neighbours = torch.cat(
            [
                neighbour_chunks.flatten(2).float(),
                state_offsets.float(),
                colours.float(),
                present.float(),
                cues.float(),
            ],
            dim=-1,
        )
        words = self.prompt(prompt.float())[:, None].expand(-1, neighbours.shape[1], -1)
        pooled = self.per_neighbour(torch.cat([words, neighbours], dim=-1)).mean(1)
        return self.out(pooled)[:, 0]
