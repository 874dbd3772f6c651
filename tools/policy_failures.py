"""Why does a trained policy fail at a stage? Rolls a checkpoint out (deterministic actions, one episode per
environment, the starts of `ppo_stack.py --eval` or, with --start-placed, some with the first objects already in
their slots; the environment eager) and sorts each failed episode, from its state
one step before it ran out of time, into:

  nothing placed  no sub-goal achieved
  base blocked    an object that is not the tower's first stands on the first slot's footprint
  tower fell      a sub-goal was achieved earlier in the episode and its object is no longer in place
  pick missed     neither, and the next object of the order never rose 5 cm above its resting height
  unfinished      neither: the next object was lifted but not placed in time

Beside the kind it marks the failures whose second object of the order was pushed more than 5 cm (xy) from where it
started before the first sub-goal counted (the first carry knocked it), and those whose second object ends below the
table top (knocked off the table); most "pick missed" episodes are these. It then prints, per tower position, in how many episodes its object stood in its slot at some step and in how many
its sub-goal counted (with --sub-goal-clear a placed object's sub-goal waits for the hand to let go and lift clear),
how fast its object moved on the step it first stood in its slot (set down, or swung through it in the hand),
in how many episodes the tower stood complete in its slots on a step that did not end the episode, and for how many
steps (0 by the paper's rule, which ends the episode there; with --hold-last-sub-goal, training's rule, the
episode goes on until the last object is let go and the hand lifted clear), and the success rate by how far (xy) the second object of the order started from the goal: the goal is
drawn independently of the objects' cells (as in the release), so that object may start beside the tower's site.
Last, where the last pick goes: from the step the sub-goal of the tower's next-to-last position counts (the first at
stage 2, the second at stage 3), the hand's distance (xy) to the last object of the order and the fingers' gap, read
0 to 40 steps later (the median over the episodes still running then, and how many have the hand within 5 cm).

    python tools/policy_failures.py checkpoints/stage2_tower_seed1_last.pt --episodes 500 --seed 7
"""

from __future__ import annotations

import dataclasses
import math
import sys
from pathlib import Path
from typing import Optional

import torch
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the trainer beside this folder
import ppo_cli  # noqa: E402  (the trainer's, in the repository root)
import ppo_eval as E  # noqa: E402
import ppo_stack as P  # noqa: E402
from stack_env import TABLE_TOP  # noqa: E402
from stacker_failures import blocked_and_fallen  # noqa: E402

KINDS = ("success", "nothing placed", "base blocked", "tower fell", "pick missed", "unfinished")
LIFTED = 0.05  # m above the resting height: the next object was picked up
PUSHED = 0.05  # m (xy) the second object moved from its start before the first sub-goal: knocked by the first carry
BINS = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.8)  # the second object's start distance from the goal (m, xy)
AFTER = (0, 5, 10, 20, 40)  # steps after the sub-goal before the last pick at which the hand is read
NEAR = 0.05  # m (xy): the hand at the next object


@dataclasses.dataclass
class Failures:
    checkpoint: tyro.conf.Positional[str]
    """a training checkpoint or a policy-only export of a staged curriculum"""
    episodes: int = 500
    seed: int = 7
    stage: int = 2
    """active objects (2 or more: the tower has a second object)"""
    hold_last_sub_goal: bool = False
    """roll out under training's --hold-last-sub-goal rule rather than the paper's (the checkpoint needs a sub-goal
    rule): success then waits until the tower's last object is set down, let go and the hand lifted clear"""
    start_placed: float = 0.0
    """begin this fraction (0 to below 1) of the episodes with the first 1 to stage - 1 objects of the order resting in
    their tower slots and the hand at its start pose (the trainer's --start-placed); 0: --eval's normal starts"""
    observe_slot_rise_max: Optional[float] = None
    """roll out with the trainer's --observe-slot-rise-max (a policy of --observe-current state): the slot height of an
    object above the tower's base read at most this; None: the checkpoint's own setting"""
    episode_length: Optional[int] = None
    """roll out episodes of this many steps instead of the checkpoint's (e.g. 300 beside 150: is a failure at 150
    steps one of pace or of skill?); the starts are the same"""


class Watch:
    """Follows run_episodes' episodes: the second object's start distance from the goal, the highest each object rose,
    and each env's failure kind one step before its time ran out."""

    def __init__(self, n: int, K: int, stage: int):
        self.stage = stage  # active objects: the last pick is of tower position stage - 1 (0-based)
        self.start_xy = torch.zeros(n)  # read on the first call
        self.rise = torch.zeros(n, K)  # by tower position, the highest over its resting height
        self.kind = torch.zeros(n, dtype=torch.long)  # index into KINDS (0 until labelled)
        self.in_slot = self.sub_goal = torch.zeros(n, K, dtype=torch.bool)  # by tower position, at any step
        self.start_second = torch.zeros(n, 2)  # the second object's start xy (read on the first call)
        self.pushed = torch.zeros(n)  # how far (xy) it moved from there while no sub-goal had counted
        self.off_table = torch.zeros(n, dtype=torch.bool)  # below the table top one step before the end
        self.entry_speed = torch.full((n, K), float("nan"))  # by tower position: its speed when first in its slot
        self.complete = torch.zeros(n)  # steps at which the tower stood complete and the episode went on
        self.counted_at = torch.full((n,), -1)  # the step the next-to-last position's sub-goal counted (-1: not yet)
        self.hand_xy = torch.full((n, len(AFTER)), float("nan"))  # the hand to the last object (xy), AFTER steps on
        self.gap = torch.full((n, len(AFTER)), float("nan"))  # the finger joints' gap (m) then
        self.t = 0

    def __call__(self, env, done: torch.Tensor) -> None:
        st = env._read_state()
        n, K = env.num_envs, env.num_objects
        ordered = st["obj_pos"].gather(1, env.order[..., None].expand(n, K, 3))
        if self.t == 0:
            self.start_xy = (ordered[:, 1, :2] - env.goal[:, :2]).norm(dim=1)
            self.start_second = ordered[:, 1, :2].clone()
        before = ~done & ~env.ever_placed.any(1)
        moved = (ordered[:, 1, :2] - self.start_second).norm(dim=1)
        self.pushed = torch.where(before, torch.maximum(self.pushed, moved), self.pushed)
        live = ~done[:, None]
        self.rise = torch.where(live, torch.maximum(self.rise, ordered[..., 2] - (TABLE_TOP + env._h)), self.rise)
        slots = env._slots()
        now = live & env._in_slot((ordered - slots).abs(), slots[..., 2], ordered[..., 2])
        speed = st["obj_linvel"].gather(1, env.order[..., None].expand(n, K, 3)).norm(dim=-1)
        self.entry_speed = torch.where(now & ~self.in_slot, speed, self.entry_speed)
        self.in_slot = self.in_slot | now
        self.complete += (live[:, 0] & (now | ~env._active_mask()).all(1)).float()
        self.sub_goal = self.sub_goal | (live & env.ever_placed)
        counted = ~done & env.ever_placed[:, self.stage - 2] & (self.counted_at < 0)
        self.counted_at = torch.where(counted, self.t, self.counted_at)
        hand_xy = (st["ee"][:, :2] - ordered[:, self.stage - 1, :2]).norm(dim=1)
        for i, after in enumerate(AFTER):
            now = ~done & (self.counted_at >= 0) & (self.t - self.counted_at == after)
            self.hand_xy[:, i] = torch.where(now, hand_xy, self.hand_xy[:, i])
            self.gap[:, i] = torch.where(now, st["q"][:, 7] + st["q"][:, 8], self.gap[:, i])
        last = (env.t == env.episode_length - 1) & ~done
        if last.any():
            blocked, fell = blocked_and_fallen(env)
            achieved = env.ever_placed.sum(1)
            following = self.rise.gather(1, achieved.clamp(max=K - 1)[:, None]).squeeze(1)
            kind = torch.where(achieved == 0, 1, torch.where(blocked, 2, torch.where(fell, 3, torch.where(
                following < LIFTED, 4, 5))))
            self.kind = torch.where(last, kind, self.kind)
            self.off_table = torch.where(last, ordered[:, 1, 2] < TABLE_TOP, self.off_table)
        self.t += 1


def main(c: Failures) -> dict:
    if c.episodes < 1:
        raise ValueError(f"--episodes {c.episodes}: must be >= 1")
    if c.stage < 2:
        raise ValueError(f"--stage {c.stage}: must be 2 or more (the tower needs a second object)")
    if not 0 <= c.start_placed < 1:
        raise ValueError(f"--start-placed {c.start_placed}: must be >= 0 and < 1 (a fraction of the episodes)")
    if c.episode_length is not None and c.episode_length < 1:
        raise ValueError(f"--episode-length {c.episode_length}: must be >= 1 (or left out: the checkpoint's length)")
    args = ppo_cli.tool_eval_args(c.checkpoint, ["--episodes", str(c.episodes), "--seed", str(c.seed),
                                                 "--no-compile-env"], stage=c.stage)  # eager: no compile wait
    if c.hold_last_sub_goal and args.sub_goal_speed is None and args.sub_goal_clear is None:
        raise ValueError(f"--hold-last-sub-goal: CHECKPOINT {c.checkpoint} was trained without --sub-goal-speed or "
                         "--sub-goal-clear, so no sub-goal is held back; leave the flag out")
    if c.episode_length is not None:
        if P.episode_length_for(args, c.stage) != args.episode_length:
            raise ValueError(f"--episode-length {c.episode_length}: CHECKPOINT {c.checkpoint} scales its episode "
                             f"length with its --horizon-curriculum; leave the flag out")
        args = dataclasses.replace(args, episode_length=c.episode_length)
    if c.observe_slot_rise_max is not None:
        args = dataclasses.replace(args, observe_slot_rise_max=c.observe_slot_rise_max)
        P.validate(args)  # the trainer's check: a height > 0 and <= 0.5, and a policy of --observe-current state
    torch.set_num_threads(P.ppo_io.cpu_share(args.torch_threads))
    def make_env(normal: P.Args, **kw):  # --eval's normal starts, or a fraction of them with objects pre-placed
        return P.make_env(dataclasses.replace(normal, start_placed=c.start_placed), **kw)

    agent, env, _ = E.load_policy(dataclasses.replace(args, eval_rule="standing" if c.hold_last_sub_goal else "paper"),
                                  make_env)
    watch = Watch(env.num_envs, env.num_objects, c.stage)
    r = E.run_episodes(agent, env, args, c.stage, frames=[], watch=watch)
    success = r["success"].bool()
    kind = torch.where(success, 0, watch.kind)
    # the step that completes the tower ends the episode before the watch sees it: every position placed and counted
    top = c.stage - 1  # ... so its last object's entry, if first then, is read from the episode's end (top_speed)
    first_then = success & ~watch.in_slot[:, top]
    watch.entry_speed[:, top] = torch.where(first_then, r["top_speed"], watch.entry_speed[:, top])
    watch.in_slot, watch.sub_goal = watch.in_slot | success[:, None], watch.sub_goal | success[:, None]
    set_down = (watch.entry_speed <= E.SET_DOWN).sum(0)  # NaN (never in its slot) compares false
    rule = "training's --hold-last-sub-goal rule" if c.hold_last_sub_goal else "the paper's rule"
    starts = f", {c.start_placed:.2f} of them with objects pre-placed" if c.start_placed else ""
    print(f"{c.checkpoint}, stage {c.stage}, {c.episodes} episodes of {args.episode_length} steps (seed {c.seed}{starts}), "
          f"success by {rule}:")
    for k, name in enumerate(KINDS):
        count = int((kind == k).sum())
        print(f"  {name:15s} {count:4d}  ({count / c.episodes:.3f})")
    pushed, off = watch.pushed > PUSHED, watch.off_table & ~success
    print(f"  the second object pushed > {PUSHED * 100:.0f} cm before the first sub-goal: {int((pushed & ~success).sum())} "
          f"failed, {int((pushed & success).sum())} successful episodes; below the table top at the end: {int(off.sum())}")
    print("  by tower position: episodes with its object in its slot at some step / with its sub-goal counted; its "
          f"speed on arriving there: median, and at most {E.SET_DOWN} m/s (set down on arrival, not swung through):")
    medians = []
    for k in range(c.stage):
        seen = watch.entry_speed[:, k][~watch.entry_speed[:, k].isnan()]
        medians.append(float(seen.median()) if len(seen) else math.nan)
        print(f"    position {k + 1}  {int(watch.in_slot[:, k].sum()):4d} / {int(watch.sub_goal[:, k].sum()):4d}   "
              f"{medians[-1]:.2f} m/s, set down on arrival in {int(set_down[k])}")
    stood = watch.complete > 0
    print(f"  the tower complete in its slots on a step that did not end the episode: in {int(stood.sum())} episodes, "
          f"for {float(watch.complete[stood].mean()) if stood.any() else 0.0:.1f} steps (mean over those)")
    print("  success by the second object's start distance from the goal (xy):")
    rows = []
    for lo, hi in zip(BINS[:-1], BINS[1:]):
        inside = (watch.start_xy >= lo) & (watch.start_xy < hi)
        if inside.any():
            rate = float(success[inside].float().mean())
            rows.append((lo, hi, int(inside.sum()), rate))
            print(f"    {lo:.1f}-{hi:.1f} m  {int(inside.sum()):4d} episodes  success {rate:.2f}")
    read, counted = ~watch.hand_xy.isnan(), int((watch.counted_at >= 0).sum())
    print(f"  the last pick: after the sub-goal of position {c.stage - 1} (counted in {counted} "
          f"episodes), the hand to the last object (xy, median) / the fingers' gap (median) / the hand within "
          f"{NEAR * 100:.0f} cm, in the episodes still running:")
    next_pick = {"after": list(AFTER), "counted": counted, "episodes": [], "hand_xy": [], "gap": [], "near": []}
    for i, after in enumerate(AFTER):
        xy, gap = watch.hand_xy[read[:, i], i], watch.gap[read[:, i], i]
        row = (int(read[:, i].sum()), float(xy.median()) if len(xy) else math.nan,
               float(gap.median()) if len(gap) else math.nan, int((xy <= NEAR).sum()))
        for key, value in zip(("episodes", "hand_xy", "gap", "near"), row):
            next_pick[key].append(value)
        print(f"    +{after:2d} steps  {row[0]:4d} episodes  {row[1]:.3f} m / {row[2]:.3f} m / {row[3]:4d}")
    return {"next_pick": next_pick, "kinds": {name: int((kind == k).sum()) for k, name in enumerate(KINDS)}, "by_distance": rows,
            "success": success.tolist(), "length": r["length"].tolist(),
            "pushed": {"failed": int((pushed & ~success).sum()), "success": int((pushed & success).sum())},
            "off_table": int(off.sum()),
            "in_slot": watch.in_slot[:, :c.stage].sum(0).tolist(), "sub_goal": watch.sub_goal[:, :c.stage].sum(0).tolist(),
            "entry_speed_median": medians, "set_down": set_down[:c.stage].tolist(),
            "complete_episodes": int(stood.sum()), "complete_steps": watch.complete.tolist()}


if __name__ == "__main__":
    try:
        main(P.ppo_io.one_line_cli("policy_failures.py", lambda: tyro.cli(Failures, description=__doc__.split("\n\n")[0])))
    except ValueError as e:
        raise SystemExit(f"policy_failures.py: error: {e}")
