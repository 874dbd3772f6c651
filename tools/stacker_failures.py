"""Why does the scripted stacker fail? Runs it like `python stack_env.py demo` and sorts each failed episode,
from the state one step before it ran out of time, into:

  base blocked  an object that is not the tower's first stands on the first slot's footprint (a tetromino: its
                centroid within ScriptedStacker.CLEAR_TETROMINO of the goal; the goal is drawn independently of the
                objects' cells, as in the release)
  tower fell    a sub-goal was achieved earlier in the episode and its object is no longer in place
  unfinished    neither: the tower was still being built (the controller's pace or a dropped object)

    python tools/stacker_failures.py --episodes 100 --episode-length 600 [--shapes tetrominoes]
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import Literal

import torch
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the environment beside this folder
from stack_env import StackEnv  # noqa: E402
from stacker import in_base_way, run_stacker  # noqa: E402
from ppo_stack import ppo_io  # noqa: E402  (tyro's parse errors in one line)

one_line_cli = ppo_io.one_line_cli


@dataclasses.dataclass
class Failures:
    episodes: int = 100
    episode_length: int = 600
    num_objects: int = 3
    num_envs: int = 25
    seed: int = 0
    shapes: Literal["cubes", "tetrominoes"] = "cubes"


def blocked_and_fallen(env: StackEnv) -> tuple[torch.Tensor, torch.Tensor]:
    """Per env, from the current state: another object stands on the first slot's footprint; a tower position
    whose sub-goal was achieved in this episode is no longer in place."""
    st = env._read_state()
    n, K = env.num_envs, env.num_objects
    ordered = st["obj_pos"].gather(1, env.order[..., None].expand(n, K, 3))
    slots = env._slots()
    placed = env._in_slot((ordered - slots).abs(), slots[..., 2], ordered[..., 2])  # the success check
    on_base = in_base_way(env, ordered[:, 1:, :2], cube_margin=0.0)  # a cube on the footprint itself
    standing = ordered[:, 1:, 2] < slots[:, :1, 2] + env._h  # on the table, not on the tower
    return (on_base & standing).any(1), (env.ever_placed & ~placed).any(1)


def main(c: Failures) -> None:
    for name in ("episodes", "episode_length", "num_envs"):
        if getattr(c, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} {getattr(c, name)}: must be >= 1")
    if not 1 <= c.num_objects <= 6:
        raise ValueError(f"--num-objects {c.num_objects}: must be from 1 to 6")
    if not 0 <= c.seed <= 2**32 - 1:
        raise ValueError(f"--seed {c.seed}: must be from 0 to 2**32 - 1")
    env = StackEnv(min(c.num_envs, c.episodes), c.num_objects, c.seed, episode_length=c.episode_length,
                   order="permute", shape=c.shapes)  # as `python stack_env.py demo`

    def label(env):  # one step before the episode may run out of time: 2 base blocked, 1 tower fell, 0 neither
        blocked, fell = blocked_and_fallen(env)
        return torch.where(blocked, 2, fell.long())

    r = run_stacker(env, c.episodes, progress=False, label=label)
    kinds = {"success": 0, "base blocked": 0, "tower fell": 0, "unfinished": 0}
    for success, k in zip(r["episode_successes"], r["labels"]):
        kinds["success" if success else ("unfinished", "tower fell", "base blocked")[k]] += 1
    print(f"scripted stacker, {c.num_objects} {c.shapes}, {c.episode_length} steps, {c.episodes} episodes (seed {c.seed}):")
    for kind, k in kinds.items():
        print(f"  {kind:13s} {k:4d}  ({k / c.episodes:.2f})")


if __name__ == "__main__":
    try:
        main(one_line_cli("stacker_failures.py", lambda: tyro.cli(Failures)))
    except ValueError as e:
        raise SystemExit(f"stacker_failures.py: error: {e}")
    except KeyboardInterrupt:
        print("stacker_failures.py: interrupted", file=sys.stderr)
        raise SystemExit(130)
