"""Stage-1 success of a trained policy, split by how high its goal is, and how its failed episodes failed.

In stage 1 the single active object's goal is drawn at a uniform height between z = 0.193 and 0.45 (the
release's air goal): for a cube, 1.3 to 27 cm above its centre when it rests on the table. This rolls a checkpoint out exactly as
`ppo_stack.py --eval CKPT --eval-stages 1` does (same environments, seeds and deterministic actions, so the
total is the same) and reports the success per band of goal height, with the object's height at the end of the
failed episodes. It follows the current object through every episode and sorts each failed one into:

  lifted      the object was lifted more than 4 cm off the table at some step, but did not reach its goal
  pushed      never lifted, but moved more than 5 cm over the table (knocked or pushed, not grasped)
  untouched   neither: the hand never moved it that far

with the closest the grip point (the pads' centre) came to the object, and how many objects left the table.
It also splits the episodes by the carry: the horizontal distance from where the object starts to its goal.

    python tools/success_by_height.py checkpoints/stage1_seed1.pt --episodes 500 --seed 7
"""

from __future__ import annotations

import dataclasses
import math
import sys
from pathlib import Path

import torch
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the trainer beside this folder
import ppo_stack as P  # noqa: E402
import ppo_eval as E  # noqa: E402  (the trainer's, in the repository root)
import ppo_cli  # noqa: E402  (the trainer's, in the repository root)
from stack_env import TABLE_TOP  # noqa: E402


@dataclasses.dataclass
class Split:
    checkpoint: tyro.conf.Positional[str]
    """a training checkpoint or a policy-only export"""
    episodes: int = 500
    seed: int = 7
    bands: tuple[float, ...] = (0.06, 0.12, 0.20)
    """upper edges (m) of the goal-height bands over a resting object; the last band is open"""
    carry_bands: tuple[float, ...] = (0.2, 0.3, 0.4)
    """upper edges (m) of the bands of horizontal distance from the object's start to its goal; the last is open"""


def by_band(value: torch.Tensor, success: torch.Tensor, lift: torch.Tensor, bands) -> list[dict]:
    """Rows per band (lower < value <= upper): episodes, successes, their rate, mean end lift of the failed ones,
    and the band's mask over the episodes."""
    edges = [-float("inf"), *bands, float("inf")]
    rows = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        m = (value > lo) & (value <= hi)
        failed = m & (success == 0)
        n, k = int(m.sum()), int(success[m].sum())
        rows.append({"band": (lo, hi), "episodes": n, "successes": k, "rate": k / n if n else float("nan"),
                     "failed_lift": float(lift[failed].mean()) if failed.any() else float("nan"), "mask": m})
    return rows


def band_name(lo: float, hi: float) -> str:
    return f"<= {hi:.2f}" if lo == -float("inf") else (f"> {lo:.2f}" if hi == float("inf") else f"{lo:.2f}-{hi:.2f}")


LIFTED, PUSHED = 0.04, 0.05  # m: lifted off the table (a cube tipped onto a corner rises 2.2 cm); moved over it


class Follow:
    """watch(env, done) for ppo_eval.run_episodes: per env, over its episode, the current object's highest lift
    over its resting height, its largest horizontal shift from where it started, its lowest height, and the grip
    point's smallest distance to it."""

    def __init__(self):
        self.start = None

    def __call__(self, env, done: torch.Tensor) -> None:
        st = env._read_state()
        obj = env._current_object(st)
        lift, dist = obj[:, 2] - (TABLE_TOP + env._h), (st["grip"] - obj).norm(dim=1)
        if self.start is None:  # the first step: every extreme starts from it
            inf = torch.full_like(lift, math.inf)
            self.start, self.lift, self.shift, self.low, self.closest = obj[:, :2].clone(), -inf, -inf, inf, inf
        live = ~done
        shift = (obj[:, :2] - self.start).norm(dim=1)
        for name, value, pick in (("lift", lift, torch.maximum), ("shift", shift, torch.maximum),
                                  ("low", obj[:, 2], torch.minimum), ("closest", dist, torch.minimum)):
            old = getattr(self, name)
            setattr(self, name, torch.where(live, pick(old, value), old))


def failure_kinds(success: torch.Tensor, lift: torch.Tensor, shift: torch.Tensor, low: torch.Tensor) -> dict:
    """Failed episodes by kind (see the module docstring), and how many of them lost the object off the table."""
    failed = success == 0
    lifted = failed & (lift > LIFTED)
    pushed = failed & ~lifted & (shift > PUSHED)
    return {"failed": int(failed.sum()), "lifted": int(lifted.sum()), "pushed": int(pushed.sum()),
            "untouched": int((failed & ~lifted & ~pushed).sum()), "off_table": int((failed & (low < TABLE_TOP)).sum())}


def main(split: Split) -> dict:
    """{"bands", "carry": the rows of by_band by goal height and by carry, "kinds": failure_kinds of the failures}."""
    for flag, bands in (("--bands", split.bands), ("--carry-bands", split.carry_bands)):
        if not all(map(math.isfinite, bands)) or list(bands) != sorted(set(bands)):  # the rest: tool_eval_args
            raise ValueError(f"{flag} {bands}: not allowed; use rising bands of finite heights, each upper edge above the "
                             "one before")
    args = ppo_cli.tool_eval_args(split.checkpoint, ["--episodes", str(split.episodes), "--seed", str(split.seed)],
                                  stage=1)
    torch.set_num_threads(P.ppo_io.cpu_share(args.torch_threads))
    agent, env, _ = E.load_policy(args)
    follow = Follow()
    r = E.run_episodes(agent, env, args, 1, frames=[], watch=follow)  # as --eval runs stage 1
    height = r["goal"][:, 2] - (TABLE_TOP + env._h)  # stage 1: the goal is the active object's slot
    success = r["success"].cpu()
    by_height = by_band(height.cpu(), success, r["object_lift"].cpu(), split.bands)
    print(f"{split.checkpoint}: {split.episodes} stage-1 episodes, seed {split.seed}")
    print(f"{'goal height over a resting object (m)':>38}  {'episodes':>8}  {'success':>7}  {'failed: end lift (m)':>20}")
    for row in by_height:
        print(f"{band_name(*row['band']):>38}  {row['episodes']:>8}  {row['rate']:>7.2f}  {row['failed_lift']:>20.3f}")
    total = int(r["success"].sum())
    print(f"all: {total}/{split.episodes} = {total / split.episodes:.2f}")
    extremes = follow.lift.cpu(), follow.shift.cpu(), follow.low.cpu()
    kinds = failure_kinds(success, *extremes)
    carry = (r["goal"][:, :2] - follow.start).norm(dim=1).cpu()  # stage 1: from the object's start to its goal
    by_carry = by_band(carry, success, r["object_lift"].cpu(), split.carry_bands)
    print(f"{'carry, start to goal over the table (m)':>38}  {'episodes':>8}  {'success':>7}  {'failed: lifted / pushed':>23}")
    for row in by_carry:
        m = row["mask"]
        k = failure_kinds(success[m], *(x[m] for x in extremes))
        print(f"{band_name(*row['band']):>38}  {row['episodes']:>8}  {row['rate']:>7.2f}  {k['lifted']:>11} / {k['pushed']:<9}")
    closest = follow.closest.cpu()[success == 0]
    print(f"failed {kinds['failed']}: lifted {kinds['lifted']}, pushed {kinds['pushed']}, untouched {kinds['untouched']} "
          f"({kinds['off_table']} left the table); closest grip-object distance in them: median "
          f"{closest.median().item() if len(closest) else float('nan'):.3f} m")
    return {"bands": by_height, "carry": by_carry, "kinds": kinds}


if __name__ == "__main__":
    try:
        main(P.ppo_io.one_line_cli("success_by_height.py", lambda: tyro.cli(Split)))
    except ValueError as e:
        raise SystemExit(f"success_by_height.py: error: {e}")
