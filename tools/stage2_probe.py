"""What a policy does at stage 2 after it has placed the first object, and whether a forced release changes it.

Rolls a checkpoint out at stage 2 (two active objects, deterministic actions, one episode per environment). From
the step at which an environment's first object is placed, the policy's actions are replaced for
--release-steps control steps by a release: the fingers' actions +1 and the arm's 0 (the arm holds its targets),
or with --rise the scripted stacker's controller taking the pads' centre that far straight up with the fingers
opening; then the policy acts again. For each number of release steps it prints the stage-2 successes and, at fixed
steps after the first placement, the means of: the hand (finger midpoint) to the second object, the first
object to its slot, the finger gap, and the hand's height over the table.

    python tools/stage2_probe.py checkpoints/stage1_release-net_seed1.pt --release-steps 0 4 8 [--rise 0.1]
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import torch
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the trainer beside this folder
import ppo_stack as P  # noqa: E402
import ppo_eval as E  # noqa: E402  (the trainer's, in the repository root)
import ppo_cli  # noqa: E402  (the trainer's, in the repository root)
from stack_env import TABLE_TOP  # noqa: E402
from stacker import ScriptedStacker  # noqa: E402

AFTER = (0, 5, 10, 20, 40, 60)  # steps after the first placement at which the trace is read
COLUMNS = ("hand to 2nd object (m)", "1st object to its slot (m)", "finger gap (m)", "hand over table (m)",
           "finger targets' gap (m)")  # the targets below the gap: how far the fingers squeeze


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


class Release:
    """Follows the episodes (run_episodes' watch) and releases after the first placement (its steer): when each
    env's first object was placed, the trace of the steps after it, and the scripted release's actions."""

    def __init__(self, n: int, release_steps: int, rise: float):
        self.release_steps, self.rise = release_steps, rise
        self.first_at = torch.full((n,), -1)
        self.lift_goal = torch.zeros(n, 3)  # where a rising release takes the pads' centre
        self.trace: dict[int, list[torch.Tensor]] = {k: [] for k in AFTER}
        self.t = 0

    def watch(self, env, done: torch.Tensor) -> None:
        st = self.st = env._read_state()
        placed_now = env.ever_placed[:, 0] & (self.first_at < 0) & ~done
        self.first_at = torch.where(placed_now, self.t, self.first_at)
        if self.rise > 0:
            self.kin = env.kinematics(st["q"], jacobian=True)
            self.lift_goal[placed_now] = self.kin["grip"][placed_now] + torch.tensor([0.0, 0.0, self.rise])
        self.after = torch.where(self.first_at >= 0, self.t - self.first_at, -1)
        rows = torch.arange(env.num_envs)
        first, second = (st["obj_pos"][rows, env.order[:, k]] for k in (0, 1))
        row = torch.stack(((st["ee"] - second).norm(dim=1), (first - env.goal).norm(dim=1),
                           st["q"][:, 7] + st["q"][:, 8], st["ee"][:, 2] - TABLE_TOP,
                           env.targets[:, 7] + env.targets[:, 8]), 1)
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


def rollout(agent, env, args, release_steps: int, rise: float = 0.0) -> dict:
    """{"success": [N], "placed_first": [N] bool, "trace": {steps after: [k, len(COLUMNS)]}}."""
    release = Release(env.num_envs, release_steps, rise)
    r = E.run_episodes(agent, env, args, 2, frames=[], watch=release.watch, steer=release.steer)
    return {"success": r["success"], "placed_first": release.first_at >= 0,
            "trace": {k: torch.cat(v) for k, v in release.trace.items()}}


def main(p: Probe) -> dict[int, dict]:
    if not p.release_steps or any(k < 0 for k in p.release_steps):
        raise ValueError(f"--release-steps {p.release_steps}: not allowed; use whole numbers >= 0")
    if not 0.0 <= p.rise <= 0.3:
        raise ValueError(f"--rise {p.rise}: not allowed; use a height from 0 to 0.3 m")
    args = ppo_cli.tool_eval_args(p.checkpoint, ["--episodes", str(p.episodes), "--seed", str(p.seed)], stage=2)
    torch.set_num_threads(P.ppo_io.cpu_share(args.torch_threads))
    out = {}
    for k in p.release_steps:
        agent, env, _ = E.load_policy(args)
        r = out[k] = rollout(agent, env, args, k, p.rise)
        print(f"release steps {k}: stage-2 success {int(r['success'].sum())}/{p.episodes}, first object placed in "
              f"{int(r['placed_first'].sum())}")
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
