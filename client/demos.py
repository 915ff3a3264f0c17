"""Demos on disk: our upload format, task directories, and RICL's processed_demo.npz layout.

Our layout (what ``sim_client.collect`` writes, what ``ricl upload`` reads)::

    DIR/<task_id>/task.json        {"task_id": ..., "prompt": ..., "description": ...}
    DIR/<task_id>/demo_0000.npz    one episode: client.schema.DEMO_KEYS + optional prompt

RICL's layout: a folder per demo holding ``processed_demo.npz`` with ``top_image``,
``right_image``, ``wrist_image`` (T,224,224,3) uint8, ``state`` (T,8), ``actions``
(T,8), usually ``prompt``, and precomputed ``*_embeddings`` (ignored: the server
computes its own). Their demo groups are named ``<date>_<words_of_the_prompt>``.
Nothing here unpickles: every ``np.load`` uses ``allow_pickle=False``.
"""

from __future__ import annotations

import json
import os
import re
import tempfile
import zipfile
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from client import contract
from client.contract import DemoError, DemoLimits, task_id_problem
from client.schema import ACTIONS, IMAGE_KEYS, PROMPT, RICL_DEMO_KEYS, STATE

TASK_FILE = "task.json"
DEMO_GLOB = "demo_*.npz"
RICL_DEMO_FILE = "processed_demo.npz"
RICL_KEYS = RICL_DEMO_KEYS
_DATE_PREFIX = re.compile(r"^\d{4}-\d{2}-\d{2}$")

Demo = dict[str, Any]  # DEMO_KEYS -> arrays, optional PROMPT -> str

# One error type for every demo problem, the server's too (the name predates the contract).
DemoFormatError = DemoError


# -- validation -------------------------------------------------------------------------


def validate_demo(
    demo: Mapping[str, Any], source: str | None = None, limits: DemoLimits | None = None
) -> Demo:
    """The contract's check (client.contract.validate_demo: what the server refuses, with
    the same message) plus the optional prompt of a demo file; only our keys are kept.

    Images stay uint8 (T,H,W,3) of any size up to the limit (the server resizes); state and
    actions become float32 (T,8). Raises DemoFormatError naming ``source`` and the problem.
    """
    checked: Demo = contract.validate_demo(demo, limits or contract.DEFAULT_LIMITS, source)
    if demo.get(PROMPT) is not None:
        checked[PROMPT] = _prompt(source or "demo", demo[PROMPT])
    return checked


def _prompt(source: str, value: Any) -> str:
    if isinstance(value, np.ndarray) and value.size == 1:
        value = value.reshape(()).item()
    if isinstance(value, bytes):
        value = value.decode("utf-8")
    if not isinstance(value, str):
        raise DemoFormatError(f"{source}: {PROMPT} must be a string, got {type(value).__name__}")
    return value


# -- our npz files ----------------------------------------------------------------------


def _load_npz(path: Path) -> dict[str, Any]:
    if path.is_file() and not zipfile.is_zipfile(path):
        raise DemoFormatError(f"{path}: not an npz file (an npz is a zip archive from np.savez)")
    try:
        with np.load(path, allow_pickle=False) as npz:
            return {key: npz[key] for key in npz.files}
    except FileNotFoundError:
        raise DemoFormatError(f"{path}: no such file") from None
    except ValueError as exc:  # pickled object arrays, or not an npz at all
        raise DemoFormatError(
            f"{path}: cannot read as an npz without pickle ({exc}); save arrays of numbers "
            "and a plain str prompt with np.savez"
        ) from exc
    except OSError as exc:
        raise DemoFormatError(f"{path}: not a readable npz file ({exc})") from exc


def load_demo(path: str | os.PathLike) -> Demo:
    """Read and validate one demo npz of our format."""
    path = Path(path)
    return validate_demo(_load_npz(path), source=str(path))


def save_demo(path: str | os.PathLike, demo: Mapping[str, Any]) -> Path:
    """Validate and write one demo (np.savez_compressed, atomically: temp file + rename)."""
    path = Path(path)
    checked = validate_demo(demo, source=str(path))
    if PROMPT in checked:
        checked[PROMPT] = np.asarray(checked[PROMPT])  # a unicode array, no pickle needed
    path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile(dir=path.parent, suffix=".npz.tmp", delete=False) as file:
        np.savez_compressed(file, **checked)
        tmp = Path(file.name)
    tmp.chmod(0o644)  # NamedTemporaryFile makes 0600; demo folders are shared (volumes, teams)
    os.replace(tmp, path)
    return path


# -- task directories -------------------------------------------------------------------


@dataclass(frozen=True)
class TaskDir:
    """One task on disk: ``task.json`` and its ``demo_*.npz`` files, sorted by name."""

    path: Path
    task_id: str
    prompt: str | None
    description: str | None
    demo_paths: tuple[Path, ...]

    def demos(self) -> Iterator[Demo]:
        for demo_path in self.demo_paths:
            yield load_demo(demo_path)


def check_task_id(task_id: str) -> str:
    problem = task_id_problem(task_id)
    if problem is not None:
        raise DemoFormatError(problem)
    return task_id


def read_task_file(task_dir: str | os.PathLike) -> dict[str, Any]:
    """``task.json`` of a task directory, or {} when there is none."""
    path = Path(task_dir) / TASK_FILE
    if not path.exists():
        return {}
    try:
        info = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise DemoFormatError(f"{path}: not valid JSON ({exc})") from exc
    if not isinstance(info, dict):
        raise DemoFormatError(f"{path}: must hold a JSON object with 'prompt'")
    return info


def write_task_file(
    task_dir: str | os.PathLike, task_id: str, prompt: str, description: str | None = None
) -> Path:
    path = Path(task_dir) / TASK_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    info = {"task_id": check_task_id(task_id), "prompt": prompt, "description": description}
    path.write_text(json.dumps(info, indent=2) + "\n")
    return path


def aux_labels_path(demo_path: str | os.PathLike) -> Path:
    """``demo_0003.npz`` -> ``demo_0003.aux.npy``: a simulator's privileged per-step training
    targets for that demo ((T, k) float32, e.g. where the task's object is), written by
    sim_client.collect; a training-time extra that uploads and policies never see."""
    path = Path(demo_path)
    return path.with_name(f"{path.stem}.aux.npy")


def demo_paths(task_dir: str | os.PathLike) -> list[Path]:
    """The ``demo_*.npz`` files of a task directory, in sorted (name) order."""
    return sorted(Path(task_dir).glob(DEMO_GLOB))


def load_task_dir(task_dir: str | os.PathLike, task_id: str | None = None) -> TaskDir:
    """A task directory; ``task_id`` defaults to task.json's, then to the folder name."""
    path = Path(task_dir)
    if not path.is_dir():
        raise DemoFormatError(f"{path}: no such directory")
    info = read_task_file(path)
    task_id = task_id or info.get("task_id") or path.name
    return TaskDir(
        path=path,
        task_id=check_task_id(task_id),
        prompt=info.get("prompt"),
        description=info.get("description"),
        demo_paths=tuple(demo_paths(path)),
    )


def iter_task_dirs(root: str | os.PathLike) -> Iterator[TaskDir]:
    """Every ``ROOT/<task_id>/`` holding a task.json, in sorted order."""
    for task_file in sorted(Path(root).glob(f"*/{TASK_FILE}")):
        yield load_task_dir(task_file.parent)


# -- RICL's layout ----------------------------------------------------------------------


def ricl_prompt_from_folder(name: str) -> str:
    """RICL's prompt from a demo-group folder name: underscores are spaces, a date prefix goes.

    ``2025-03-09_pick_up_the_bowl`` -> ``pick up the bowl``.
    """
    words = [word for word in name.split("_") if word]
    if words and _DATE_PREFIX.match(words[0]):
        words = words[1:]
    return " ".join(words)


def ricl_demo_paths(root: str | os.PathLike) -> list[Path]:
    """Every ``processed_demo.npz`` under ``root`` (``root`` itself may be one demo folder)."""
    root = Path(root)
    if not root.is_dir():
        raise DemoFormatError(f"{root}: no such directory")
    return sorted(root.rglob(RICL_DEMO_FILE))


def load_ricl_demo(path: str | os.PathLike, prompt: str | None = None) -> Demo:
    """One RICL demo (a folder with processed_demo.npz, or the file) in our format.

    The prompt is ``prompt`` if given, else the npz's ``prompt``, else the name of
    the demo group folder (the demo folder's parent) as RICL derives it.
    """
    path = Path(path)
    if path.is_dir():
        path = path / RICL_DEMO_FILE
    raw = _load_npz(path)
    missing = [key for key in RICL_KEYS if key not in raw]
    if missing:
        raise DemoFormatError(
            f"{path}: missing RICL keys {missing}; a processed_demo.npz holds "
            f"{list(RICL_KEYS)}, this one has {sorted(raw)}"
        )
    demo: dict[str, Any] = {ours: raw[theirs] for theirs, ours in RICL_KEYS.items()}
    if prompt is None and PROMPT in raw:
        prompt = _prompt(str(path), raw[PROMPT])
    if prompt is None:
        prompt = ricl_prompt_from_folder(path.parent.parent.name)
    demo[PROMPT] = prompt
    return validate_demo(demo, source=str(path))


def observation_at(demo: Mapping[str, Any], step: int) -> dict[str, Any]:
    """The observation a robot would have sent at ``step`` of a demo (for smoke tests)."""
    steps = len(demo[ACTIONS])
    if not 0 <= step < steps:
        raise DemoFormatError(f"step {step} is out of range: the demo has {steps} steps")
    obs: dict[str, Any] = {key: np.asarray(demo[key][step]) for key in (*IMAGE_KEYS, STATE)}
    if demo.get(PROMPT):
        obs[PROMPT] = demo[PROMPT]
    return obs
