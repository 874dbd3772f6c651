"""Shared pytest setup: the project's modules import from the repository root, torch uses one thread
(the physics threads are MuJoCo's and the machine has two shared cores)."""

import sys
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

torch.set_num_threads(1)
