"""Evaluation of a trained policy (paper Table 3 columns Acc. and Ep. L.): what `python ppo_stack.py --eval CKPT`
runs. The trainer's command line parses and checks the flags (the checkpoint's settings are the defaults) and
calls evaluate() here; tools/success_by_height.py reuses load_policy() and run_episodes().

    python ppo_stack.py --eval checkpoints/stage1_seed1.pt --episodes 100 [--video eval.gif]
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
from pathlib import Path
from typing import Callable, Optional

import numpy as np
import torch

import ppo_stack as P
from ppo_stack import Agent, Args, EnvFn

SET_DOWN = 0.05  # m/s: the tower's last object this slow on the step that completes it was set down, not passed
# through its slot (the --sub-goal-speed the stage-2 policy trained with for the objects below it)


def evaluate(args: Args, env_fn: EnvFn = P.make_env) -> dict[int, tuple[int, int, float, float, int]]:
    """Success and mean episode length of the deterministic policy at every number of active objects.
    Returns {S: (successes, episodes, mean_length, mean final end-effector distance, successes set down)}: set down,
    the tower's last object moving at most SET_DOWN m/s on the step that completed it (the paper's success also counts
    an object passing through its slot); success by the paper's rule, or with --eval-rule standing by training's
    stricter one; the last printed line is for the checkpoint's stage."""
    P.validate(args)
    torch.set_num_threads(P.ppo_io.cpu_share(args.torch_threads))
    if args.video is not None:
        os.environ.setdefault("MUJOCO_GL", "egl")  # offscreen rendering on a headless machine
    agent, env, trained_stage = load_policy(args, env_fn)
    stages = range(1, args.num_objects + 1) if args.curriculum in P.STAGED_CURRICULA else [args.num_objects]
    if args.eval_stages is not None:
        stages = sorted(set(args.eval_stages))
    frames: list[np.ndarray] = []
    render = None
    if args.video is not None:
        import mujoco

        tiles = min(4, env.num_envs)  # the first envs' episodes side by side, 2 x 2
        size = 480 if tiles == 1 else 240
        renderer = mujoco.Renderer(env.model, size, size)  # one renderer for the whole video
        render = lambda i: env.render(env_id=i, camera="front", renderer=renderer)  # noqa: E731
    results = {}
    rule = "the paper's" if args.eval_rule == "paper" else "the standing rule (set down, let go, the hand clear)"
    print(f"[eval] {args.eval}: {args.episodes} episodes per stage, trained up to stage {trained_stage}; success by "
          f"{rule}")
    print(f"{'objects':>8}  {'success':>16}  {'mean_length':>11}  {'ee_to_object':>12}  {'set down':>8}")
    batches = math.ceil(args.episodes / env.num_envs)  # --num-envs below --episodes: the episodes in batches
    for stage in stages:
        parts = [run_episodes(agent, env, args, stage, frames if b == 0 else [], render if b == 0 else None, batch=b)
                 for b in range(batches)]
        r = {k: torch.cat([p[k] for p in parts])[:args.episodes] for k in ("success", "length", "ee_to_object",
                                                                             "top_speed")}
        down = int(((r["success"] > 0) & (r["top_speed"] <= SET_DOWN)).sum())
        results[stage] = s, n, length, ee_dist, _ = (int(r["success"].sum()), args.episodes, float(r["length"].mean()),
                                                     float(r["ee_to_object"].nanmean()), down)
        print(f"{stage:>8}  {s / n:>6.2f} ({s:>3}/{n:<3})  {length:>11.1f}  {ee_dist:>10.3f} m  {down:>8}")
    if args.video is not None:
        import imageio

        if args.video.lower().endswith(".gif"):  # every other frame at 30 fps: real time, half the size
            imageio.mimwrite(args.video, frames[::2], duration=1000 / 30, loop=0)
        else:
            imageio.mimwrite(args.video, frames, fps=60)  # the control rate
        print(f"[eval] wrote {args.video} ({len(frames)} frames of envs 0-{min(4, args.episodes) - 1})")
    s, n, length, _, _ = results[trained_stage if trained_stage in results else stages[-1]]
    print(f"success_rate: {s / n:.2f} ({s}/{n}) mean_length: {length:.1f}")
    return results


def load_policy(args: Args, env_fn: EnvFn = P.make_env) -> tuple[Agent, object, int]:
    """The --eval checkpoint's deterministic policy, an environment per episode built from its settings, and the
    stage it trained up to. Success counts by args.eval_rule: the paper's rule, or "standing", training's stricter
    --hold-last-sub-goal rule."""
    ckpt = P.ppo_io.load_checkpoint(args.eval, "--eval")
    # an evaluation: normal starts only, and success by the rule asked for
    normal = dataclasses.replace(args, **dict.fromkeys(P.START_STATE_OPTIONS, 0.0),
                                 hold_last_sub_goal=args.eval_rule == "standing")
    env = env_fn(normal, num_envs=min(args.num_envs, args.episodes), seed=args.seed, device=P.ppo_io.resolve_device(args, 0),
                 nthread=P.ppo_io.cpu_share(args.env_threads))
    agent = P.make_agent(args, env).to(torch.device(env.device))
    if (problem := P.ppo_io.fit_problem(agent, ckpt["agent"])) is not None:  # a damaged or hand-made file
        raise ValueError(f"--eval {args.eval}: {problem}")
    agent.load_state_dict(ckpt["agent"])
    return agent.eval(), env, int(ckpt["curriculum"]["stage"])


@torch.no_grad()
def run_episodes(agent: Agent, env, args: Args, stage: int, frames: list,
                 render: Optional[Callable[[int], np.ndarray]] = None, batch: int = 0,
                 watch: Optional[Callable[[object, torch.Tensor], None]] = None,
                 steer: Optional[Callable[[object, torch.Tensor, torch.Tensor], torch.Tensor]] = None
                 ) -> dict[str, torch.Tensor]:
    """One episode per env at `stage` active objects, reset with seed args.seed + stage (+ 100003 per earlier batch). Per env: success, length, the end-effector's distance to
    the current object and that object's height over its resting height at the episode's end, the speed of the tower's
    last object then (top_speed), and the goal.
    With `render`, frames of the first (up to 4) envs, tiled 2 x 2, are appended until their episodes end
    (an env that finished first shows its last frame). `watch(env, done)` is called before every step (tools that
    follow the episodes, e.g. tools/success_by_height.py); `steer(env, action, done)` may replace the policy's
    actions before they are stepped (tools/stage2_probe.py's scripted release)."""
    P.set_stage(env, args, stage)
    obs, _ = env.reset(seed=args.seed + stage + 100_003 * batch)  # batch b > 0: its own starts
    goal = env.goal.clone()
    n = env.num_envs
    done = torch.zeros(n, dtype=torch.bool, device=obs.device)
    success, length, ee_dist, lift, top_speed = (torch.zeros(n, device=obs.device) for _ in range(5))
    shown = min(4, n) if render is not None else 0
    last = [None] * shown
    for _ in range(env.episode_length + 1):
        if shown and not bool(done[:shown].all()):
            last = [np.asarray(render(i)) if not done[i] else last[i] for i in range(shown)]
            frames.append(last[0] if shown == 1 else tile(last))
        if watch is not None:
            watch(env, done)
        action = agent.get_action_and_value(obs, deterministic=True)[0]
        if steer is not None:
            action = steer(env, action, done)
        obs, _, terminated, truncated, infos = env.step(action)
        new = (terminated | truncated) & ~done
        success = torch.where(new, infos["episode"]["success"].float(), success)
        length = torch.where(new, infos["episode"]["l"].float(), length)
        ee_dist = torch.where(new, infos["episode"]["ee_to_object"].float(), ee_dist)
        lift = torch.where(new, infos["episode"]["object_lift"].float(), lift)
        top_speed = torch.where(new, infos["episode"]["top_speed"].float(), top_speed)
        done |= new
        if bool(done.all()):
            return {"success": success, "length": length, "ee_to_object": ee_dist, "object_lift": lift,
                    "top_speed": top_speed, "goal": goal}
    raise RuntimeError(f"episodes did not end within the episode length {env.episode_length}")


def tile(images: list[np.ndarray]) -> np.ndarray:
    """Up to 4 equal images in a 2 x 2 grid (missing ones black)."""
    blank = np.zeros_like(images[0])
    images = images + [blank] * (4 - len(images))
    return np.concatenate([np.concatenate(images[:2], 1), np.concatenate(images[2:], 1)], 0)


if __name__ == "__main__":
    raise SystemExit("ppo_eval.py: error: this file is the evaluation behind the trainer's command line; run "
                     "python ppo_stack.py --eval CHECKPOINT [--episodes N] [--video FILE]")
