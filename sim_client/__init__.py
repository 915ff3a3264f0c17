"""The MuJoCo Franka simulation, task suite, experts, demo collection and evaluation."""

import os

# Offscreen rendering on the CPU; must be set before mujoco is first imported.
os.environ.setdefault("MUJOCO_GL", "egl")
