"""The object cue: where the thing a demo's gripper closes on appears in another frame.

A demo says which object its task is about: the one between the fingers when the gripper
closes. Its colour (the median of a patch between the fingers of the wrist camera at that
step, as chromaticity and a weak luminance) is the step's *grasp colour*: each step takes
the grasp it is in, else the next one (so a demo of two objects names the second once the
first is let go). Any frame can then be searched for it: per camera,
the similarity-weighted mean pixel position and the share of pixels that match. The query's
cue, searched with a retrieved neighbour's grasp colour, against that neighbour's own cue
tells a network where the demo's object is now compared to where it was in the demo, for an
object no priming task showed, which the front end trained on priming objects cannot.

Measured on the held-out demos (20 per task, the front end's 96 px frames; a ridge from the
top camera's cue, searched with another demo's grasp colour, to the object's table x, y,
leave 4 demos out, steps before the first close): the pink egg to 0.3 cm, the purple dish
0.2, the squeegee 0.6, the blue block 0.7, where a ridge on the base's front-end features gave
the egg 8.3 cm and the kitchen cup 12. A white object on a white table (the kitchen cup:
17 cm) is not found, nor are objects of one or two pixels, and a demo whose gripper is
closed from its first steps (a push) has no grasp colour: its cue is marked absent.

Everything here is numpy on the front end's input images (model.vision.prepare_images), the
same in training and serving.
"""

from __future__ import annotations

import numpy as np

from client import schema
from client.chunking import GRIPPER_THRESHOLD

WRIST = schema.CAMERAS.index("wrist")
# between the fingers in the wrist camera (fractions of its side; measured on the sim's frames)
GRASP_ROWS = (0.49, 0.69)
GRASP_COLS = (0.45, 0.56)
MIN_CLOSE_STEP = 3  # a gripper closed from the demo's first steps closes on nothing yet
# Colours are compared as chromaticity (r, g of rgb / sum) and luminance, the latter weakly:
# an object's lit and shaded faces differ ~2.5x in brightness but little in hue, and the
# patch between the fingers often holds both (a median of rgb then flips between them).
CHROMA_SIGMA = 0.03
LUMINANCE_SIGMA = 0.3
CUTOFF = 3.0  # sigmas
DARK = 0.02  # added to each channel before the ratio, so near-black pixels have no hue
STRIDE = 2  # pixels searched: every second row and column of the front end's input
MASS_FLOOR = 1e-3  # the matching share below which a cue reads "not seen"
CUE_WIDTH = 3  # a cue, per camera: x, y, share
STEP_WIDTH = 3 + CUE_WIDTH  # columns a stored step adds per camera: grasp colour, its cue
# per neighbour: the query's cue and its offset from the neighbour's, per camera, and present
INPUT_WIDTH = 2 * CUE_WIDTH * len(schema.CAMERAS) + 1


def colour_space(rgb: np.ndarray, chroma_sigma: float = CHROMA_SIGMA) -> np.ndarray:
    """(..., 3) RGB in [0, 1] -> (..., 3) chromaticity r, g and luminance, each divided by
    its sigma, so that similarity is exp(-|a - b|^2 / 2)."""
    red, green, blue = (rgb[..., i] for i in range(3))  # per channel: see locate
    shifted_red, shifted_green = red + DARK, green + DARK
    total = shifted_red + shifted_green + (blue + DARK)
    out = np.empty(rgb.shape, np.float32)
    out[..., 0] = shifted_red / total / chroma_sigma
    out[..., 1] = shifted_green / total / chroma_sigma
    out[..., 2] = (red + green + blue) / 3 / LUMINANCE_SIGMA
    return out


def grasp_colours(
    wrist: np.ndarray, gripper: np.ndarray, chroma_sigma: float = CHROMA_SIGMA
) -> np.ndarray:
    """(T, S, S, 3) uint8 wrist frames and (T,) gripper commands -> (T, 3) float32: per step
    the colour (colour_space) between the fingers when the gripper closes on the object the
    step is about: the grasp it is in, else the next one, else the last. NaN rows in a demo
    with no close at step MIN_CLOSE_STEP or later (one that pushes with a closed gripper)."""
    closed = np.asarray(gripper) > GRIPPER_THRESHOLD
    onsets = np.flatnonzero(closed[1:] & ~closed[:-1]) + 1
    onsets = onsets[onsets >= MIN_CLOSE_STEP]
    if not len(onsets):
        return np.full((len(closed), 3), np.nan, np.float32)
    side_r, side_c = wrist.shape[1:3]
    rows = slice(int(GRASP_ROWS[0] * side_r), int(GRASP_ROWS[1] * side_r))
    cols = slice(int(GRASP_COLS[0] * side_c), int(GRASP_COLS[1] * side_c))
    patches = wrist[onsets][:, rows, cols].reshape(len(onsets), -1, 3) / 255.0
    colours = np.median(colour_space(patches, chroma_sigma), axis=1)  # (onsets, 3)
    begun = np.searchsorted(onsets, np.arange(len(closed)), side="right")  # onsets <= t
    holding = closed & (begun > 0)
    index = np.where(holding, begun - 1, np.minimum(begun, len(onsets) - 1))
    return colours[index].astype(np.float32)


def locate(
    images: np.ndarray, colours: np.ndarray, chroma_sigma: float = CHROMA_SIGMA
) -> np.ndarray:
    """(B, cameras, S, S, 3) uint8 frames and (B, K, 3) colours (colour_space) -> (B, K,
    cameras, 3): per colour and camera the matching pixels' mean position (x, y in [-1, 1])
    and how many match (log share, 0 at MASS_FLOOR and below, 1 when every pixel does).
    A NaN colour gives zeros."""
    pixels = images[:, :, ::STRIDE, ::STRIDE].astype(np.float32) / 255.0
    pixels = colour_space(pixels, chroma_sigma)
    height, width = pixels.shape[2:4]
    ys = (np.arange(height, dtype=np.float32) + 0.5) / height * 2 - 1
    xs = (np.arange(width, dtype=np.float32) + 0.5) / width * 2 - 1
    absent = ~np.isfinite(colours).all(-1)  # (B, K)
    safe = np.where(absent[..., None], 0.0, colours).astype(np.float32)
    batch, cameras = pixels.shape[:2]
    flat = pixels.reshape(batch, 1, -1, 3)  # (B, 1, C*H*W, 3)
    # channel by channel: a reduction over a last axis of 3 costs several times more
    distance = sum((flat[..., i] - safe[:, :, None, i]) ** 2 for i in range(3))  # (B, K, CHW)
    # beyond CUTOFF sigmas nothing matches: a large surface a little like the object (the
    # table) would otherwise outweigh the object's few pixels
    similarity = np.where(distance < CUTOFF**2, np.exp(-distance / 2), 0.0)
    similarity = similarity.reshape(batch, -1, cameras, height * width)  # (B, K, C, H*W)
    mass = similarity.sum(-1) + 1e-12
    x = similarity @ np.tile(xs, height) / mass
    y = similarity @ np.repeat(ys, width) / mass
    share = np.log(np.maximum(mass / (height * width), MASS_FLOOR)) / -np.log(MASS_FLOOR) + 1
    out = np.stack([x, y, share], -1).astype(np.float32)
    out[absent] = 0.0
    return out


def step_cues(images: np.ndarray, gripper: np.ndarray) -> np.ndarray:
    """A demo's (T, cameras, S, S, 3) frames and (T,) gripper -> (T, cameras, STEP_WIDTH):
    per step and camera its grasp colour and its own cue searched with it (a store keeps
    these beside the front end's features, so a retrieved step brings its colour along)."""
    colour = grasp_colours(images[:, WRIST], gripper)  # (T, 3)
    cameras = images.shape[1]
    found = locate(images, colour[:, None])[:, 0]
    colours = np.broadcast_to(colour[:, None], (len(colour), cameras, 3))
    return np.concatenate([colours, found], -1).astype(np.float32)


def stored_grasp_colours(step_cues: np.ndarray) -> np.ndarray:
    """Stored (..., cameras, STEP_WIDTH) step cues -> (..., 3) float32 grasp colours (NaN:
    none); every camera's row holds the same colour."""
    return np.ascontiguousarray(step_cues[..., 0, :3], np.float32)


def cue_inputs(query_images: np.ndarray, neighbour_cues: np.ndarray) -> np.ndarray:
    """The query's (B, cameras, S, S, 3) frames and its neighbours' stored (B, K, cameras,
    STEP_WIDTH) cues -> (B, K, INPUT_WIDTH): per neighbour the query's cue searched with that
    neighbour's grasp colour, its offset from the neighbour's own, and whether the colour
    exists (all zeros where it does not)."""
    colours = stored_grasp_colours(neighbour_cues)
    own = neighbour_cues[..., 3:].astype(np.float32)  # (B, K, C, 3)
    found = locate(query_images, colours)  # (B, K, C, 3)
    present = np.isfinite(colours).all(-1)  # (B, K)
    offset = np.where(present[..., None, None], found - own, 0.0)
    batch, k = present.shape
    return np.concatenate(
        [found.reshape(batch, k, -1), offset.reshape(batch, k, -1), present[..., None]], -1
    ).astype(np.float32)
