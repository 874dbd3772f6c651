"""Stage-1 success of a trained policy, split by how high its goal is.

In stage 1 the single active object's goal is drawn at a uniform height between z = 0.193 and 0.45 (the
release's air goal): for a cube, 1.3 to 27 cm above its centre when it rests on the table. This rolls a checkpoint out exactly as
`ppo_stack.py --eval CKPT --eval-stages 1` does (same environments, seeds and deterministic actions, so the
total is the same) and reports the success per band of goal height, with the object's height at the end of the
failed episodes.

    python tools/success_by_height.py checkpoints/cpu_b50warm_seed1.pt --episodes 500 --seed 7
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import torch
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the trainer beside this folder
import ppo_stack as P  # noqa: E402
from stack_env import TABLE_TOP  # noqa: E402


@dataclasses.dataclass
class Split:
    checkpoint: tyro.conf.Positional[str]
    """a training checkpoint or a policy-only export"""
    episodes: int = 500
    seed: int = 7
    bands: tuple[float, ...] = (0.06, 0.12, 0.20)
    """upper edges (m) of the goal-height bands over a resting object; the last band is open"""


def by_height(height: torch.Tensor, success: torch.Tensor, lift: torch.Tensor, bands) -> list[dict]:
    """Rows per band (lower < height <= upper): episodes, successes, mean end lift of the failed ones."""
    edges = [-float("inf"), *bands, float("inf")]
    rows = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        m = (height > lo) & (height <= hi)
        failed = m & (success == 0)
        rows.append({"band": (lo, hi), "episodes": int(m.sum()), "successes": int(success[m].sum()),
                     "failed_lift": float(lift[failed].mean()) if failed.any() else float("nan")})
    return rows


def main(split: Split) -> list[dict]:
    if list(split.bands) != sorted(split.bands):  # --episodes and the rest are checked by parse_args
        raise ValueError(f"--bands {split.bands}: not allowed; use rising bands, each upper edge above the one before")
    args = P.parse_args(["--eval", split.checkpoint, "--episodes", str(split.episodes), "--eval-stages", "1",
                         "--seed", str(split.seed)])
    torch.set_num_threads(P.cpu_share(args.torch_threads))
    agent, env, _ = P.load_policy(args)
    r = P.run_episodes(agent, env, args, 1, frames=[])  # as --eval runs stage 1
    height = r["goal"][:, 2] - (TABLE_TOP + env._h)  # stage 1: the goal is the active object's slot
    rows = by_height(height.cpu(), r["success"].cpu(), r["object_lift"].cpu(), split.bands)
    print(f"{split.checkpoint}: {split.episodes} stage-1 episodes, seed {split.seed}")
    print(f"{'goal height over a resting object (m)':>38}  {'episodes':>8}  {'success':>7}  {'failed: end lift (m)':>20}")
    for row in rows:
        lo, hi = row["band"]
        band = f"<= {hi:.2f}" if lo == -float("inf") else (f"> {lo:.2f}" if hi == float("inf") else f"{lo:.2f}-{hi:.2f}")
        rate = row["successes"] / row["episodes"] if row["episodes"] else float("nan")
        print(f"{band:>38}  {row['episodes']:>8}  {rate:>7.2f}  {row['failed_lift']:>20.3f}")
    total = int(r["success"].sum())
    print(f"all: {total}/{split.episodes} = {total / split.episodes:.2f}")
    return rows


if __name__ == "__main__":
    main(tyro.cli(Split))
