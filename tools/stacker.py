"""The scripted stacker: a Jacobian controller that stacks the active objects through the policy's own
interface, the proof that the world of stack_env.py is solvable and that its success detection is right;
and the environment's command line:

    python stack_env.py demo --episodes 100 [--num-objects 3] [--active-objects S] [--episode-length 400]
                             [--video stack.mp4]
    python stack_env.py bench [--num-envs 64 256 1024]      # env steps/s against the bare physics rate

(`python tools/stacker.py demo|bench` is the same.) The tests and the tools import ScriptedStacker and
run_stacker from here.
"""

from __future__ import annotations

import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import mujoco
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the environment beside this folder
from stack_env import (ACTION_SCALE, CONTROL_DT, ENV_BYTES, TABLE_TOP, TETROMINO_UNIT, StackEnv, quat_rotate,  # noqa: E402
                       tetromino_of)


# ---------------------------------------------------------------------------------------------------
# The scripted stacker
# ---------------------------------------------------------------------------------------------------
def _rot_z(a: torch.Tensor) -> torch.Tensor:
    c, s, o, i = torch.cos(a), torch.sin(a), torch.zeros_like(a), torch.ones_like(a)
    return torch.stack((c, -s, o, s, c, o, o, o, i), -1).reshape(a.shape + (3, 3))


def hand_down(yaw: torch.Tensor) -> torch.Tensor:
    """The hand's rotation pointing down at `yaw` [N] -> [N, 3, 3]."""
    return _rot_z(yaw) @ torch.diag(torch.tensor([1.0, -1.0, -1.0], device=yaw.device))


def rotation_error(R: torch.Tensor, R_goal: torch.Tensor) -> torch.Tensor:
    """Small-angle rotation vector [N, 3] that turns R towards R_goal (both [N, 3, 3])."""
    return 0.5 * torch.linalg.cross(R, R_goal, dim=1).sum(2)


def damped_least_squares(jac: torch.Tensor, twist: torch.Tensor, damping: float = 0.05) -> torch.Tensor:
    """Joint velocities [N, 7] for a grip twist [N, 6] through the Jacobian [N, 6, 7]: J^T (J J^T + d^2 I)^-1 x."""
    JJt = jac @ jac.transpose(1, 2) + damping ** 2 * torch.eye(6, device=jac.device)
    return (jac.transpose(1, 2) @ torch.linalg.solve(JJt, twist[..., None])).squeeze(-1)


class ScriptedStacker:
    """Picks and stacks the active objects in the episode's order through the policy's own interface:
    9 actions in [-1, 1] that move the joint targets, with the same limits a policy has.

    A Cartesian P controller on the real grip point: joint targets = q + gain * J^+ (way point - grip),
    with the error capped so that the position drives (stiffness 400, damping 80) move at a bounded
    speed; the fingers open or close. One phase tensor per env, no Python loop over environments. A tower's
    base is cleared first: another object standing on (or beside) the first slot is carried to a free cell of the
    reset grid before the tower's first object is picked.
    """

    APPROACH, CLOSE, LIFT, CARRY, LOWER, RELEASE, RETREAT, DONE = range(8)
    GAIN = 3.0  # the drives then close a grip error with a time constant of damping / (stiffness * gain)
    MAX_ERROR = 0.08  # m of grip error acted on at once: caps the speed at ~ 5 * GAIN * MAX_ERROR m/s
    HOVER = 0.05  # m above an object before descending
    GRASP_ABOVE = 0.006  # m of the grip point above the grasp point (the object's centre for cubes) as it closes
    FUNNEL = 3.0  # m of height per m of horizontal error on the way down to a grasp or a slot
    CARRY_Z = TABLE_TOP + 0.12  # carried object's centre clears the cubes on the table
    TOWER_RADIUS = 0.1  # m from the goal within which the pads may touch the tower (a piece's half-length + a finger)
    PAD_CLEARANCE = 0.025  # m of grip height over a top that clears it (the pads reach 1.25 cm below the grip)
    CLEAR_BASE = 0.02  # m beyond the first slot's footprint (per axis) within which another cube is in the way
    CLEAR_TETROMINO = 0.1  # m from the goal within which another tetromino's centroid is in the way
    CLEAR_GOAL = 0.15  # m: a cell that takes a cleared object, from the goal ...
    CLEAR_OBJECTS = {"cubes": 0.1, "tetrominoes": 0.15}  # ... and from every object
    # Where the pads close on each tetromino, from its centroid in its own frame (units of its unit cube), the
    # fingers closing along the piece's y: on the long bar, clear of the foot (L) or the stem (T) that a pad
    # would land on at the centroid (pads 0.5 units wide, fingers open 1.06 units either side of the grip).
    TETROMINO_GRASP = {"L": (-0.25, -0.25), "T": (-1.0, -0.25), "I": (0.0, 0.0)}

    def __init__(self, env: StackEnv):
        self.env, dev = env, env.device
        self.phase = torch.zeros(env.num_envs, dtype=torch.long, device=dev)
        self.k = torch.zeros_like(self.phase)  # tower position being built
        self.timer = torch.zeros_like(self.phase)
        self.yaw = torch.zeros(env.num_envs, device=dev)
        self.hold_at = torch.zeros(env.num_envs, 3, device=dev)
        self.grip_to_object = torch.zeros(env.num_envs, 3, device=dev)
        grasp = [self.TETROMINO_GRASP[tetromino_of(i)] if env.shape == "tetrominoes" else (0.0, 0.0)
                 for i in range(env.num_objects)]
        self.grasp_offset = TETROMINO_UNIT * torch.tensor([(u, v, 0.0) for u, v in grasp], device=dev)  # [K, 3]
        # Clearing the base: an object that is not the tower's first in the first slot's way (the release draws the
        # goal independently of the objects' cells) is first carried to a free cell of the reset grid.
        self.clearing = torch.zeros(env.num_envs, dtype=torch.bool, device=dev)
        self.blocker = torch.zeros_like(self.phase)
        self.park = torch.zeros(env.num_envs, 3, device=dev)
        self.reset()  # the env's current episodes start now

    def reset(self, done: torch.Tensor | None = None) -> None:
        """Start over in the envs whose episodes `done` marks (all by default): the env has reset them already."""
        mask = torch.ones_like(self.phase, dtype=torch.bool) if done is None else done
        for x in (self.phase, self.k, self.timer):
            x[mask] = 0
        if mask.any():
            self._plan_clearing(self.env._read_state(), mask)

    def act(self) -> torch.Tensor:
        env, N = self.env, self.env.num_envs
        rows = torch.arange(N, device=env.device)
        st = env._read_state()
        k = self.k.clamp(max=env.num_objects - 1)
        obj_id = torch.where(self.clearing, self.blocker, env.order[rows, k])
        obj = st["obj_pos"][rows, obj_id]
        grasp_at = obj + quat_rotate(st["obj_quat"][rows, obj_id], self.grasp_offset[obj_id])  # where the pads close
        slot = torch.where(self.clearing[:, None], self.park, env._slots()[rows, k])
        kin = env.kinematics(st["q"], jacobian=True)
        grip, R, jac = kin["grip"], kin["hand_rot"], kin["jac"]
        up = torch.tensor([0.0, 0.0, 1.0], device=env.device)
        ph = self.phase
        self.timer += 1

        # way point of the grip point, per phase
        carry_z = torch.maximum(slot[:, 2] + 2 * env._h + 0.02, torch.full_like(slot[:, 2], self.CARRY_Z))
        # Funnels: descend as the horizontal error shrinks, so approach and descent are one motion.
        def funnel(xy_goal, z_goal, z_top):
            xy_err = (grip[:, :2] - xy_goal).norm(dim=1)
            z = torch.minimum(z_goal + self.FUNNEL * (xy_err - 0.003).clamp(min=0), z_top)
            return torch.cat((xy_goal, z[:, None]), 1)

        # Where the object is let go: over the slot, resting on the object below it (the release's goal height
        # is 1.3 cm above a resting cube's centre, 2.4 cm above a tetromino's), a first tetromino on the table
        # (one that pivoted in the grip is set down level rather than dropped); a single active object is held
        # at its slot, which may be in the air.
        below = st["obj_pos"][rows, env.order[rows, (k - 1).clamp(min=0)]]
        set_down = (env.active_objects > 1) & (env.shape == "tetrominoes")  # for cubes a 1.3 cm drop did better
        on_table = torch.where(set_down, TABLE_TOP + env._h, slot[:, 2])
        seat = torch.cat((slot[:, :2], torch.where(k > 0, below[:, 2] + 2 * env._h, on_table)[:, None]), 1)
        # Leaving the tower, the pads stay above its top until they are clear of its footprint (long pieces)
        near_tower = (k > 0) & ((grip[:, :2] - env.goal[:, :2]).norm(dim=1) < self.TOWER_RADIUS) & (
            (grasp_at[:, :2] - env.goal[:, :2]).norm(dim=1) >= self.TOWER_RADIUS)
        over_tower = torch.where(near_tower, slot[:, 2] - env._h + self.PAD_CLEARANCE, -math.inf)
        approach = funnel(grasp_at[:, :2], grasp_at[:, 2] + self.GRASP_ABOVE, grasp_at[:, 2] + self.HOVER)
        approach[:, 2] = torch.maximum(approach[:, 2], over_tower)
        way = {
            self.APPROACH: approach,
            self.CLOSE: grasp_at + self.GRASP_ABOVE * up,
            self.LIFT: torch.cat((self.hold_at[:, :2], carry_z[:, None]), 1),
            self.CARRY: funnel(seat[:, :2] + self.grip_to_object[:, :2], seat[:, 2] + self.grip_to_object[:, 2] + 0.004, carry_z),
            self.LOWER: seat + self.grip_to_object + 0.004 * up,
            self.RELEASE: self.hold_at,
            self.RETREAT: torch.cat((self.hold_at[:, :2], carry_z[:, None] + 0.03), 1),
            self.DONE: self.hold_at,
        }
        target = torch.zeros_like(grip)
        for phase, point in way.items():
            target = torch.where((ph == phase)[:, None], point, target)

        # transitions on the arm's state
        err = target - grip
        near = lambda tol_xy, tol_z: (err[:, :2].norm(dim=1) < tol_xy) & (err[:, 2].abs() < tol_z)  # noqa: E731
        slow = st["dq"][:, :7].abs().amax(1) < 0.3
        fingers = st["q"][:, 7:].sum(1)
        nxt = ph.clone()
        nxt = torch.where((ph == self.APPROACH) & near(0.006, 0.012), self.CLOSE, nxt)
        nxt = torch.where((ph == self.CLOSE) & (self.timer > 2) & (fingers < 2 * env._h + 0.004), self.LIFT, nxt)
        clear = obj[:, 2] > TABLE_TOP + 3 * env._h  # above the objects standing on the table
        nxt = torch.where((ph == self.LIFT) & clear, self.CARRY, nxt)
        nxt = torch.where((ph == self.CARRY) & near(0.006, 0.01), self.LOWER, nxt)
        nxt = torch.where((ph == self.LOWER) & ((near(0.005, 0.005) & slow) | (self.timer > 8)), self.RELEASE, nxt)
        nxt = torch.where((ph == self.RELEASE) & (fingers > 2 * env._h + 0.012), self.RETREAT, nxt)
        retreated = (ph == self.RETREAT) & (grip[:, 2] > obj[:, 2] + env._h + 0.025)
        last = (self.k + 1 >= env.active_objects) & ~self.clearing
        nxt = torch.where(retreated & last, self.DONE, nxt)
        nxt = torch.where(retreated & ~last, self.APPROACH, nxt)
        self.k = torch.where(retreated & ~last & ~self.clearing, self.k + 1, self.k)
        self.clearing &= ~retreated  # the base is clear: the tower's first object is next
        dropped = ((ph == self.LIFT) | (ph == self.CARRY) | (ph == self.LOWER)) & ((grasp_at - grip).norm(dim=1) > 0.05)
        nxt = torch.where(dropped, self.APPROACH, nxt)  # go back for it
        grasped = (nxt == self.LIFT) & (ph == self.CLOSE)
        self.grip_to_object = torch.where(grasped[:, None], grip - obj, self.grip_to_object)
        changed = nxt != ph
        self.hold_at = torch.where(changed[:, None], grip, self.hold_at)
        self.timer = torch.where(changed, 0, self.timer)
        self.phase = nxt

        # yaw: fingers close across the object's faces (cube: any face pair, nearest to the hand's yaw)
        obj_yaw = _yaw(st["obj_quat"][rows, obj_id])
        hand_yaw = torch.atan2(R[:, 1, 0], R[:, 0, 0])
        period = math.pi / 2 if env.shape == "cubes" else math.pi
        yaw_goal = obj_yaw + period * torch.round((hand_yaw - obj_yaw) / period)
        aim = self.phase == self.APPROACH
        self.yaw = torch.where(aim, yaw_goal, torch.where(changed, hand_yaw, self.yaw))
        rot_err = rotation_error(R, hand_down(self.yaw))

        closed = (self.phase >= self.CLOSE) & (self.phase <= self.LOWER)
        finger_goal = torch.where(closed, 0.0, 0.04)[:, None].expand(N, 2)
        return self.joint_action(env, st["q"], jac, target - grip, 0.5 * rot_err, finger_goal)

    def _plan_clearing(self, st: dict, fresh: torch.Tensor) -> None:
        """At the first step of the `fresh` envs' episodes (two or more active): whether another object is in the
        first slot's way (in_base_way, with CLEAR_BASE), and if so the free cell of the reset grid nearest to it
        (away from the goal and every object) where it is set down."""
        env, N, K = self.env, self.env.num_envs, self.env.num_objects
        self.clearing &= ~fresh
        if K < 2:
            return
        rows = torch.arange(N, device=env.device)
        others = st["obj_pos"].gather(1, env.order[:, 1:, None].expand(N, K - 1, 3))  # [N, K-1, 3]
        on_base = in_base_way(env, others[..., :2], self.CLEAR_BASE)
        blocked = on_base.any(1) & fresh & (env.active_objects > 1)
        blocker = env.order[rows, 1 + on_base.float().argmax(1)]
        cells = env._cells  # [25, 2]
        free = ((cells[None] - env.goal[:, None, :2]).norm(dim=-1) > self.CLEAR_GOAL) & (
            (cells[None, :, None] - st["obj_pos"][:, None, :, :2]).norm(dim=-1) > self.CLEAR_OBJECTS[env.shape]).all(-1)
        gap = (cells[None] - st["obj_pos"][rows, blocker][:, None, :2]).norm(dim=-1)
        cell = torch.where(free, gap, math.inf).argmin(1)
        blocked &= free.any(1)
        self.park = torch.where(blocked[:, None], torch.cat(
            (cells[cell], torch.full((N, 1), TABLE_TOP + env._h, device=env.device)), 1), self.park)
        self.blocker = torch.where(blocked, blocker, self.blocker)
        self.clearing |= blocked

    @classmethod
    def joint_action(cls, env: StackEnv, q: torch.Tensor, jac: torch.Tensor, grip_error: torch.Tensor,
                     rot_error: torch.Tensor, finger_goal: torch.Tensor) -> torch.Tensor:
        """Damped least squares from the grip error (capped) and the rotation error to joint targets, and the
        actions that move the policy's joint targets there."""
        err = grip_error * (cls.MAX_ERROR / grip_error.norm(dim=1, keepdim=True).clamp(min=cls.MAX_ERROR))
        dq = damped_least_squares(jac, cls.GAIN * torch.cat((err, rot_error), 1))
        q_goal = torch.cat((q[:, :7] + dq, finger_goal), 1)
        return ((q_goal - env.targets) / (env._speed * CONTROL_DT * ACTION_SCALE)).clamp(-1.0, 1.0)


def in_base_way(env: StackEnv, xy: torch.Tensor, cube_margin: float) -> torch.Tensor:
    """Objects at `xy` [N, M, 2] in the way of the first slot: a cube on its footprint or within `cube_margin` of it
    (per axis), a tetromino with its centroid within ScriptedStacker.CLEAR_TETROMINO of the goal. [N, M] bool."""
    off_goal = xy - env.goal[:, None, :2]
    if env.shape == "cubes":
        return (off_goal.abs() < 2 * env._h + cube_margin).all(-1)
    return off_goal.norm(dim=-1) < ScriptedStacker.CLEAR_TETROMINO


def _yaw(quat: torch.Tensor) -> torch.Tensor:
    w, x, y, z = quat.unbind(-1)
    return torch.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def _frame_of(env: StackEnv, obs: torch.Tensor, renderer: "mujoco.Renderer", data: mujoco.MjData) -> np.ndarray:
    """The front camera's frame of an observation's arm, objects and goal, posed in `data` (an episode's last
    state: by the time step() returns, the environment has reset it)."""
    obs = obs.cpu().double()
    K = env.num_objects
    data.qpos[env._q_adr.cpu().numpy()] = (env.q_low.cpu() + (obs[:9] + 1) / 2 * (env.q_high - env.q_low).cpu()).numpy()
    objects = obs[21:21 + 13 * K].reshape(K, 13)  # docs/reference.md "Observation": position, quaternion, velocities
    data.qpos[env._obj_q_adr.cpu().numpy()] = objects[:, :7].numpy()
    data.mocap_pos[0] = obs[21 + 13 * K:24 + 13 * K].numpy()
    mujoco.mj_forward(env.model, data)
    renderer.update_scene(data, camera="front")
    return renderer.render()


def run_stacker(env: StackEnv, episodes: int, video: str | None = None, progress: bool = True,
                label=None) -> dict:
    """Run the scripted stacker until `episodes` episodes have finished; success rate and lengths. With
    `label(env) -> [num_envs]` (called before each step), "labels" holds its value for each counted episode
    from the step in which the episode ended."""
    env.reset()
    stacker = ScriptedStacker(env)
    # Each env's first quota[i] episodes, the quotas summing to `episodes` (counting in finishing order
    # would favour short ones).
    n = env.num_envs
    quota = episodes // n + (torch.arange(n, device=env.device) < episodes % n).long()
    taken = torch.zeros(n, dtype=torch.long, device=env.device)
    successes, lengths, labels = [], [], []
    renderer = mujoco.Renderer(env.model, 480, 480) if video else None
    scratch, filmed = (mujoco.MjData(env.model) if video else None), 0
    writer = None
    if video:  # frames go to the file as they are made (three 400-step episodes would hold 0.8 GB in memory)
        import imageio.v2 as imageio  # noqa: PLC0415

        writer = imageio.get_writer(video, fps=int(round(1 / CONTROL_DT)))
    try:
        while (taken < quota).any():
            before = label(env) if label is not None else None
            obs, reward, terminated, truncated, infos = env.step(stacker.act())
            done = terminated | truncated
            if done.any():
                take = done & (taken < quota)
                ep = infos["episode"]
                successes += ep["success"][take].tolist()
                lengths += ep["l"][take].tolist()
                if before is not None:
                    labels += before[take].tolist()
                taken += take.long()
                stacker.reset(done)
                if progress:
                    print(f"episodes {len(successes)}/{episodes}  success {np.mean(successes):.2f}", end="\r")
            if writer is not None and filmed < min(int(quota[0]), 3):  # env 0's first episodes, each to its end
                last = done[0] and not env.pad_inactive  # (padded objects are not in the observation)
                writer.append_data(_frame_of(env, infos["final_obs"][0], renderer, scratch) if last
                                   else env.render(0, "front", renderer=renderer))
                filmed += int(done[0])
    finally:
        if writer is not None:
            writer.close()
    if progress:
        print()
    assert len(successes) == episodes
    return {"success_rate": float(np.mean(successes)), "successes": int(np.sum(successes)),
            "episodes": episodes, "mean_length": float(np.mean(lengths)), "lengths": lengths, "labels": labels,
            "episode_successes": successes}


# ---------------------------------------------------------------------------------------------------
# Command line: `python stack_env.py demo ...` and `python stack_env.py bench ...`
# ---------------------------------------------------------------------------------------------------
@dataclass
class Demo:
    """Run the scripted stacker: the proof that the world is solvable and success detection is right."""

    episodes: int = 100
    num_objects: int = 3
    num_envs: int = 25
    episode_length: int = 400
    """the stacker builds a 3-cube tower in ~300 steps; within the paper's 150 it builds none (docs/environment.md, "How fast
    could any controller be here?")"""
    shapes: Literal["cubes", "tetrominoes"] = "cubes"
    """object shapes (the trainer's --shapes)"""
    active_objects: int | None = None
    """the stage S: how many of the objects are active (default: all); with 1, the goal may be in the air"""
    seed: int = 0
    video: str | None = None
    """write an mp4 (front camera, 60 fps, the control rate) of env 0's first episodes, up to 3, each to its last
    step"""


@dataclass
class Bench:
    """Environment steps per second (random actions, full observation and reward) against the bare
    physics rate of the same model, same substeps and threads, measured in the same run; and the physics
    seam's own call (the same stepping with its divergence checks) against the bare rate."""

    num_envs: tuple[int, ...] = (64, 256, 1024)
    steps: int = 100
    """control steps per measurement (below the episode length: no resets inside)"""
    repeats: int = 5
    """env / raw measurement pairs from the same state; rates and the ratio are medians over pairs"""
    backend: Literal["cpu", "warp"] = "cpu"
    device: str = "cpu"
    nthread: int = 0
    compile: bool = False
    """the environment's per-step torch work through torch.compile (StackEnv(compile=True))"""


def _check_cli(args) -> None:
    """The command lines' own values, before any work (the environment checks the rest)."""
    for name in ("episodes", "num_envs", "episode_length", "steps", "repeats"):
        value = getattr(args, name, 1)
        values = value if isinstance(value, tuple) else (value,)
        if not values or min(values) < 1:
            raise ValueError(f"--{name.replace('_', '-')} {value}: must be >= 1")
    active, objects = getattr(args, "active_objects", None), getattr(args, "num_objects", None)
    if objects is not None and not 1 <= objects <= 6:
        raise ValueError(f"--num-objects {objects}: must be from 1 to 6")
    if getattr(args, "nthread", 0) < 0:
        raise ValueError(f"--nthread {args.nthread}: must be >= 0 (0: all cores)")
    if active is not None and not 1 <= active <= objects:
        raise ValueError(f"--active-objects {active}: must be from 1 to --num-objects ({objects})")
    envs = max(args.num_envs) if isinstance(args.num_envs, tuple) else min(args.num_envs, args.episodes)
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        total = math.inf
    if getattr(args, "backend", "cpu") == "cpu" and envs * ENV_BYTES > total:
        raise ValueError(f"--num-envs {envs:,}: needs about {envs * ENV_BYTES / 2**30:,.0f} GiB of memory (about 250 kB "
                         f"per environment); this machine has {total / 2**30:,.0f} GiB")
    seed = getattr(args, "seed", 0)
    if not 0 <= seed <= 2**32 - 1:
        raise ValueError(f"--seed {seed}: must be from 0 to 2**32 - 1")
    if getattr(args, "backend", "cpu") == "warp":
        import importlib.util  # noqa: PLC0415

        if importlib.util.find_spec("mujoco_warp") is None:
            raise ValueError("--backend warp: mujoco_warp is not installed; pip install -e \".[warp]\"")
    if str(getattr(args, "device", "cpu")).startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"--device {args.device}: no CUDA GPU is visible to torch; use --device cpu")
    video = getattr(args, "video", None)
    if video is not None and (Path(video).suffix.lower() != ".mp4" or not Path(video).parent.resolve().is_dir()):
        raise ValueError(f"--video {video}: must end in .mp4, in a folder that exists")
    if video is not None and Path(video).exists():
        raise ValueError(f"--video {video}: exists; give a new file name (a run does not overwrite files)")


def demo(args: Demo) -> None:
    env = StackEnv(min(args.num_envs, args.episodes), args.num_objects, args.seed, shape=args.shapes,
                   episode_length=args.episode_length, order="permute")
    if args.active_objects is not None:
        env.set_active_objects(args.active_objects)  # from the first reset on
    r = run_stacker(env, args.episodes, video=args.video)
    if args.video:
        shown = min(3, -(-args.episodes // env.num_envs))  # env 0's quota, at most 3
        print(f"video: {args.video} (env 0's first {shown} of the {args.episodes} episodes, 60 fps)")
    print(f"success_rate: {r['success_rate']:.2f} ({r['successes']}/{r['episodes']}) mean_length: {r['mean_length']:.1f}")


def bench(args: Bench) -> None:
    torch.set_num_threads(1)  # the physics threads are MuJoCo's; torch's small ops run on this one
    print(f"{'num_envs':>9} {'env steps/s':>12} {'raw physics env-steps/s':>24} {'ratio':>6} "
          f"{'physics with its checks / raw':>30}")
    ratios = {}
    for n in args.num_envs:
        env = StackEnv(n, 3, seed=0, backend=args.backend, device=args.device, nthread=args.nthread,
                       episode_length=args.steps + 2, compile=args.compile)  # the warm-up step, then steps
        env.reset()
        actions = 2 * torch.rand(args.steps, n, 9, device=env.device) - 1
        env.step(actions[0])  # warm-up (and Warp's kernel compilation)
        start = env.state_dict()
        controls = [None] * args.steps

        def run_env():
            for i, a in enumerate(actions):
                env.step(a)
                controls[i] = env.targets  # a new tensor each step, no copy

        def run_raw():  # the same physics from the same state with the same controls, nothing else
            for ctrl in controls:
                env.physics.raw_step(env.physics.substeps, ctrl)

        def run_checked():  # the physics seam's own call: the same stepping with its divergence checks
            for ctrl in controls:
                env.physics.step(ctrl)

        seconds = {run_env: [], run_raw: [], run_checked: []}
        for _ in range(args.repeats):  # back-to-back runs: the machines here drift by 2x within a minute
            for fn in (run_env, run_raw, run_checked):
                env.load_state_dict(start)
                t0 = time.perf_counter()
                fn()
                env.physics.synchronize()
                seconds[fn].append(time.perf_counter() - t0)
        env_rate, raw_rate = (n * args.steps / float(np.median(seconds[f])) for f in (run_env, run_raw))
        raw = np.array(seconds[run_raw])
        ratios[n] = float(np.median(raw / np.array(seconds[run_env])))  # median of pairs
        checked = float(np.median(raw / np.array(seconds[run_checked])))
        print(f"{n:>9} {env_rate:>12,.0f} {raw_rate:>24,.0f} {ratios[n]:>6.2f} {checked:>30.2f}")
    key = 256 if 256 in ratios else args.num_envs[-1]
    print(f"env/raw physics ratio at {key} envs: {ratios[key]:.2f}")


def main() -> None:
    import tyro

    prog = Path(sys.argv[0]).name  # stack_env.py, or stacker.py when run from here
    try:
        from ppo_stack import ppo_io  # noqa: PLC0415  (tyro's parse errors in one line)
        parse = ppo_io.one_line_cli
    except ImportError:  # the environment without the trainer beside it
        parse = lambda prog, call: call()  # noqa: E731
    cmd = parse(prog, lambda: tyro.extras.subcommand_cli_from_dict({"demo": Demo, "bench": Bench}, prog=prog))
    try:
        _check_cli(cmd)
        demo(cmd) if isinstance(cmd, Demo) else bench(cmd)
    except ValueError as e:
        raise SystemExit(f"{prog}: error: {e}")
    except KeyboardInterrupt:  # exit status 130, as the trainer's (0 done, 1 refused, 2 a flag tyro cannot parse)
        print(f"{prog}: interrupted", file=sys.stderr, flush=True)
        raise SystemExit(130)


if __name__ == "__main__":
    main()
