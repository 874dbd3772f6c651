"""Shared pytest setup: the project's modules import from the repository root (the scripted stacker from tools/), torch uses one thread
(the physics threads are MuJoCo's and the machine has two shared cores)."""

import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")  # offscreen rendering on a headless machine, before anything imports mujoco

import torch

REPO = Path(__file__).resolve().parents[1]
for path in (REPO / "tools", REPO):  # the design's modules, and tools/stacker.py (the scripted stacker)
    if str(path) not in sys.path:
        sys.path.insert(0, str(path))

torch.set_num_threads(1)
