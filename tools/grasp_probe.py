"""Which of a trained policy's pinches would hold the cube if it lifted?

Rolls a checkpoint out at stage 1 (deterministic actions). In each environment, the first time the pads have
been closed on the current object for --pinch-steps control steps in a row (the finger gap within 4 mm of the
object's width, the pads' centre within --radius-max of the object's centre), the policy's actions are replaced
by a scripted lift: the scripted stacker's Cartesian controller takes the pads' centre --lift m straight up
with the fingers closing. A pinch held if the object rose more than half of that; one whose episode ended
within LIFT_STEPS of its start, the object not yet that high, is left out (the lift had no time to show). The
pinches are then split by where the pads were on the object and by yaw, with the fraction that held in each group.

    python tools/grasp_probe.py checkpoints/stage1_seed1.pt --envs 256
"""

from __future__ import annotations

import dataclasses
import math
import sys
from pathlib import Path

import numpy as np
import torch
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the trainer beside this folder
import ppo_stack as P  # noqa: E402
import ppo_cli  # noqa: E402  (the trainer's, in the repository root)
from stack_env import GRIP_TOL  # noqa: E402
from stacker import ScriptedStacker, _yaw  # noqa: E402

LIFT_STEPS = 15  # control steps a lift is given to show (a cube that holds rises 5 cm in 7-9 under this controller)


@dataclasses.dataclass
class Probe:
    checkpoint: tyro.conf.Positional[str]
    """a training checkpoint or a policy-only export"""
    envs: int = 256
    """environments, one probed pinch each at most"""
    seed: int = 11
    pinch_steps: int = 5
    """control steps the pads must have been closed on the object before the lift"""
    radius_max: float = 0.05
    """largest distance (m) of the pads' centre from the object's centre that counts as a pinch"""
    lift: float = 0.10
    """height (m) of the scripted lift"""


def lift_action(env, st: dict, kin: dict, goal: torch.Tensor) -> torch.Tensor:
    """The scripted stacker's controller: the pads' centre to `goal`, no rotation, the fingers closing."""
    zeros = torch.zeros_like(kin["grip"])
    return ScriptedStacker.joint_action(env, st["q"], kin["jac"], goal - kin["grip"], zeros, zeros[:, :2])


def pinch_features(env, st: dict, kin: dict, obj: torch.Tensor, quat: torch.Tensor) -> dict[str, torch.Tensor]:
    hand = kin["hand_rot"]
    closing, across = hand[:, :, 1], hand[:, :, 0]  # the fingers slide along the hand's y
    d = kin["grip"] - obj
    yaw = torch.atan2(closing[:, 1], closing[:, 0]) - _yaw(quat)
    w, x, y, z = quat.unbind(-1)
    return {"distance of the pads' centre (m)": d.norm(dim=1),
            "height over the centre (m)": d[:, 2],
            "offset across the pads (m)": (d * across).sum(1).abs(),
            "yaw off a face normal (deg)": (torch.remainder(yaw + math.pi / 4, math.pi / 2) - math.pi / 4).abs() * 180 / math.pi,
            "object's up axis, z": 1 - 2 * (x * x + y * y)}


def check(p: Probe) -> None:
    positive = lambda v: math.isfinite(v) and v > 0  # noqa: E731
    for name, value, ok, allowed in (("envs", p.envs, p.envs >= 1, ">= 1"),
                                     ("pinch-steps", p.pinch_steps, p.pinch_steps >= 1, ">= 1"),
                                     ("radius-max", p.radius_max, positive(p.radius_max), "> 0"),
                                     ("lift", p.lift, positive(p.lift), "> 0"),
                                     ("seed", p.seed, 0 <= p.seed <= 2**32 - 1, "from 0 to 2**32 - 1")):
        if not ok:
            raise ValueError(f"--{name} {value}: must be {allowed}")


@torch.no_grad()
def main(p: Probe) -> None:
    check(p)
    torch.set_num_threads(1)
    args = ppo_cli.tool_eval_args(p.checkpoint, ["--torch-threads", "1"], stage=1)  # the network checked
    ckpt = P.ppo_io.load_checkpoint(p.checkpoint, "CHECKPOINT")
    env = P.make_env(args, num_envs=p.envs, seed=p.seed, device="cpu", nthread=P.ppo_io.cpu_share(0))
    agent = P.make_agent(args, env).eval()
    agent.load_state_dict(ckpt["agent"])
    P.set_stage(env, args, 1)
    obs, _ = env.reset(seed=p.seed)
    n, rows = env.num_envs, torch.arange(env.num_envs)
    obj_id = env.order[:, 0]  # stage 1: the one active object
    alive = torch.ones(n, dtype=torch.bool)  # still in its first episode
    probed, lifting = torch.zeros(n, dtype=torch.bool), torch.zeros(n, dtype=torch.bool)
    run, z0, rise = torch.zeros(n), torch.zeros(n), torch.full((n,), math.nan)
    lifted_for = torch.zeros(n)  # control steps of lift within the episode
    goal = torch.zeros(n, 3)
    feats: dict[str, torch.Tensor] = {}
    for _ in range(env.episode_length):
        st = env._read_state()
        kin = env.kinematics(st["q"], jacobian=True)
        action = agent.get_action_and_value(obs, deterministic=True)[0].clamp(-1.0, 1.0)
        action = torch.where(lifting[:, None], lift_action(env, st, kin, goal), action)
        obs, _, terminated, truncated, _ = env.step(action)
        alive &= ~(terminated | truncated)
        st = env._read_state()
        kin = env.kinematics(st["q"], jacobian=True)
        obj, quat = st["obj_pos"][rows, obj_id], st["obj_quat"][rows, obj_id]
        rise = torch.where(lifting & alive, obj[:, 2] - z0, rise)
        lifted_for += (lifting & alive).float()
        lifting &= alive
        gap_ok = (st["q"][:, 7] + st["q"][:, 8] - 2 * env._h).abs() <= GRIP_TOL
        pinched = gap_ok & ((kin["grip"] - obj).norm(dim=1) <= p.radius_max)
        run = torch.where(pinched, run + 1, 0)
        start = alive & ~probed & (run >= p.pinch_steps)
        for k, v in pinch_features(env, st, kin, obj, quat).items():
            feats[k] = torch.where(start, v, feats.get(k, torch.full((n,), math.nan)))
        goal = torch.where(start[:, None], kin["grip"] + torch.tensor([0.0, 0.0, p.lift]), goal)
        z0 = torch.where(start, obj[:, 2], z0)
        probed |= start
        lifting |= start
    rose = rise > p.lift / 2  # NaN (never measured) compares false
    measured = probed & ~torch.isnan(rise) & ((lifted_for >= LIFT_STEPS) | rose)
    held = rose[measured].numpy()
    late = int((probed & ~measured).sum())
    print(f"{p.checkpoint}: {int(probed.sum())} of {n} envs pinched the object for {p.pinch_steps} steps; "
          f"{held.mean() if len(held) else math.nan:.2f} of {len(held)} pinches held a {p.lift:.2f} m lift "
          f"({late} left out: the episode ended within {LIFT_STEPS} steps of the lift's start)")
    if not len(held):
        return
    for name, v in feats.items():
        v = v[measured].numpy()
        edges = np.quantile(v, [0, 0.25, 0.5, 0.75, 1.0])
        groups = np.clip(np.searchsorted(edges, v, side="right") - 1, 0, 3)
        cells = [f"[{edges[g]:.3f}, {edges[g + 1]:.3f}]: {held[groups == g].mean():.2f}" for g in range(4) if (groups == g).any()]
        print(f"  {name:34s} " + "   ".join(cells))
    dist = feats["distance of the pads' centre (m)"][measured].numpy()
    for r in (0.015, 0.02, 0.025, 0.03):
        inside = dist <= r
        if inside.any() and (~inside).any():
            print(f"  pads' centre within {r:.3f} m: {inside.sum()} pinches, {held[inside].mean():.2f} held; "
                  f"farther: {held[~inside].mean():.2f} held")


if __name__ == "__main__":
    try:
        main(P.ppo_io.one_line_cli("grasp_probe.py", lambda: tyro.cli(Probe)))
    except ValueError as e:
        raise SystemExit(f"grasp_probe.py: error: {e}")
