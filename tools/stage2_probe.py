"""What a policy does at stage 2 after it has placed the first object, or the second on it, and whether a forced
release changes it.

Rolls a checkpoint out at stage 2 (two active objects, deterministic actions, one episode per environment). From
the step at which an environment's first object is placed (--after first), or from the first step at which the tower
stands complete with its second object at rest (--after tower: under training's --hold-last-sub-goal rule, where the
episode goes on until that object is let go and the hand lifted clear), the policy's actions are replaced for
--release-steps control steps by a release: the fingers' actions +1 and the arm's 0 (the arm holds its targets),
or with --rise the scripted stacker's controller taking the pads' centre that far straight up with the fingers
opening; then the policy acts again. For each number of release steps it prints the stage-2 successes and, at fixed
steps after that step, the means of: the hand (finger midpoint) to the second object, the first and the second
object to their slots, the finger gap, the hand's height over the table and the finger targets' gap. With --after
tower it also prints where the second object was held on that step: its xy offset from the first object's centre
and the gap between its bottom and the first object's top.

    python tools/stage2_probe.py checkpoints/stage1_release-net_seed1.pt --release-steps 0 4 8 [--rise 0.1]
    python tools/stage2_probe.py checkpoints/stage2_tower_seed1_last.pt --after tower --release-steps 0 12 --rise 0.12
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import Literal

import torch
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the trainer beside this folder
import ppo_stack as P  # noqa: E402
import ppo_eval as E  # noqa: E402  (the trainer's, in the repository root)
import ppo_cli  # noqa: E402  (the trainer's, in the repository root)
from stack_env import CUBE_SIZE, TABLE_TOP  # noqa: E402
from stacker import ScriptedStacker  # noqa: E402

AFTER = (0, 5, 10, 20, 40, 60)  # steps after the first placement at which the trace is read
COLUMNS = ("hand to 2nd object (m)", "1st object to its slot (m)", "finger gap (m)", "hand over table (m)",
           "finger targets' gap (m)", "2nd object to its slot (m)")  # the targets below the gap: the squeeze


@dataclasses.dataclass
class Probe:
    checkpoint: tyro.conf.Positional[str]
    """a training checkpoint or a policy-only export of a staged curriculum"""
    episodes: int = 200
    seed: int = 7
    release_steps: tuple[int, ...] = (0, 4)
    """lengths of the forced release after the first placement (0: the policy throughout)"""
    rise: float = 0.0
    """with > 0: during the release the pads' centre is taken this far (m) straight up, the fingers opening"""
    after: Literal["first", "tower"] = "first"
    """first: the release starts when the first object is placed (the paper's rule); tower: when the tower stands
    complete with its second object at rest (training's --hold-last-sub-goal rule; the checkpoint needs a sub-goal
    rule), success then counted by that rule"""


class Release:
    """Follows the episodes (run_episodes' watch) and releases after the first placement (its steer): when each
    env's first object was placed, the trace of the steps after it, and the scripted release's actions."""

    def __init__(self, n: int, release_steps: int, rise: float, after: str = "first"):
        self.release_steps, self.rise, self.after_what = release_steps, rise, after
        self.held = torch.full((n, 2), float("nan"))  # --after tower: the second object's xy offset and height gap
        self.first_at = torch.full((n,), -1)
        self.lift_goal = torch.zeros(n, 3)  # where a rising release takes the pads' centre
        self.trace: dict[int, list[torch.Tensor]] = {k: [] for k in AFTER}
        self.t = 0

    def watch(self, env, done: torch.Tensor) -> None:
        st = self.st = env._read_state()
        rows = torch.arange(env.num_envs)
        first, second = (st["obj_pos"][rows, env.order[:, k]] for k in (0, 1))
        slots = env._slots()
        if self.after_what == "first":
            placed_now = env.ever_placed[:, 0] & (self.first_at < 0) & ~done
        else:  # the tower complete, its second object at rest
            ordered = torch.stack((first, second), 1)
            speed = st["obj_linvel"][rows, env.order[:, 1]].norm(dim=1)
            complete = env._in_slot((ordered - slots[:, :2]).abs(), slots[:, :2, 2], ordered[..., 2]).all(1)
            placed_now = complete & (speed <= E.SET_DOWN) & (self.first_at < 0) & ~done
            offset = torch.stack(((second - first)[:, :2].norm(dim=1), second[:, 2] - first[:, 2] - CUBE_SIZE), 1)
            self.held = torch.where(placed_now[:, None], offset, self.held)
        self.first_at = torch.where(placed_now, self.t, self.first_at)
        if self.rise > 0:
            self.kin = env.kinematics(st["q"], jacobian=True)
            self.lift_goal[placed_now] = self.kin["grip"][placed_now] + torch.tensor([0.0, 0.0, self.rise])
        self.after = torch.where(self.first_at >= 0, self.t - self.first_at, -1)
        row = torch.stack(((st["ee"] - second).norm(dim=1), (first - slots[:, 0]).norm(dim=1),
                           st["q"][:, 7] + st["q"][:, 8], st["ee"][:, 2] - TABLE_TOP,
                           env.targets[:, 7] + env.targets[:, 8], (second - slots[:, 1]).norm(dim=1)), 1)
        for k in AFTER:
            self.trace[k].append(row[(self.after == k) & ~done])
        self.t += 1

    def steer(self, env, action: torch.Tensor, done: torch.Tensor) -> torch.Tensor:
        releasing = (self.after >= 0) & (self.after < self.release_steps) & ~done
        if self.rise > 0:
            kin, zeros = self.kin, torch.zeros_like(self.kin["grip"])
            scripted = ScriptedStacker.joint_action(env, self.st["q"], kin["jac"], self.lift_goal - kin["grip"], zeros,
                                                    env.q_high[7:].expand(env.num_envs, 2))
            action[releasing] = scripted[releasing]
        else:
            action[releasing, :7], action[releasing, 7:] = 0.0, 1.0
        return action


def rollout(agent, env, args, release_steps: int, rise: float = 0.0, after: str = "first") -> dict:
    """{"success": [N], "placed_first": [N] bool (the release's start reached), "held": [N, 2] (--after tower: the
    second object's xy offset from the first and its bottom's height over the first's top then; NaN elsewhere),
    "trace": {steps after: [k, len(COLUMNS)]}}."""
    release = Release(env.num_envs, release_steps, rise, after)
    r = E.run_episodes(agent, env, args, 2, frames=[], watch=release.watch, steer=release.steer)
    return {"success": r["success"], "placed_first": release.first_at >= 0, "held": release.held,
            "trace": {k: torch.cat(v) for k, v in release.trace.items()}}


def main(p: Probe) -> dict[int, dict]:
    if not p.release_steps or any(k < 0 for k in p.release_steps):
        raise ValueError(f"--release-steps {p.release_steps}: not allowed; use whole numbers >= 0")
    if not 0.0 <= p.rise <= 0.3:
        raise ValueError(f"--rise {p.rise}: not allowed; use a height from 0 to 0.3 m")
    args = ppo_cli.tool_eval_args(p.checkpoint, ["--episodes", str(p.episodes), "--seed", str(p.seed)], stage=2)
    tower = p.after == "tower"
    if tower and args.sub_goal_speed is None and args.sub_goal_clear is None:
        raise ValueError(f"--after tower: CHECKPOINT {p.checkpoint} was trained without --sub-goal-speed or "
                         "--sub-goal-clear, so training's --hold-last-sub-goal rule does not apply; use --after first")
    torch.set_num_threads(P.ppo_io.cpu_share(args.torch_threads))
    rule = "training's --hold-last-sub-goal rule" if tower else "the paper's rule"
    start = "tower complete, its second object at rest" if tower else "first object placed"
    out = {}
    for k in p.release_steps:
        agent, env, _ = E.load_policy(dataclasses.replace(args, eval_rule="standing" if tower else "paper"))
        r = out[k] = rollout(agent, env, args, k, p.rise, p.after)
        print(f"release steps {k}: stage-2 success by {rule} {int(r['success'].sum())}/{p.episodes}, {start} in "
              f"{int(r['placed_first'].sum())}")
        if tower and r["placed_first"].any():
            held = r["held"][r["placed_first"]]
            print(f"  the second object then: {float(held[:, 0].median()):.3f} m (xy, median) from the first's centre, "
                  f"its bottom {float(held[:, 1].median()):.3f} m (median) over the first's top")
        print(f"  {'steps after':>11}  " + "  ".join(f"{c:>26}" for c in COLUMNS) + "  episodes")
        for after, x in r["trace"].items():
            if len(x):
                print(f"  {after:>11}  " + "  ".join(f"{v:>26.3f}" for v in x.mean(0).tolist()) + f"  {len(x):>8}")
    return out


if __name__ == "__main__":
    try:
        probe = P.ppo_io.one_line_cli("stage2_probe.py", lambda: tyro.cli(Probe, description=__doc__.split("\n\n")[0]))
        main(probe)
    except ValueError as e:
        raise SystemExit(f"stage2_probe.py: error: {e}")
