"""How fast can any controller stack through the policy's interface? Floors on the episode length, from the arm.

    python tools/pace_floor.py [--envs 128] [--episodes 2000] [--seed 0]

The arm is driven as a policy drives it: 9 actions in [-1, 1] that move the joint position targets by at
most 0.125 rad per control step (7.5 rad/s), position drives of stiffness 400 and damping 80 (the drive
trails a moving target by damping / stiffness = 0.2 s) with the Panda's force limits. Two floors, each for
the moves a pick-and-place must make from rest to rest (grip to the first object, object to its slot, slot
to the next object, ...), plus one step to close the fingers and one to open them, the last object counted
3 cm before its slot (the success tolerance):
  joint  each joint's fastest rest-to-rest move between the postures that put the grip at the way points
         (inverse kinematics, hand pointing down), under a first-order model of the drive with no inertia
         and no force limit; a move lasts as long as its slowest joint. Optimistic in its model.
  push   measured on the scene: from the reset poses, the targets move at the full rate along the joint
         direction that moves the grip straight along a horizontal direction (the dominant joint at 1),
         then the same backwards until the grip stops; a move of D metres costs the fewest push + braking
         steps that cover it, with a cruise at the speed reached in between (medians over directions).
Both leave out everything a real controller also needs (lifting clear of the other cubes, aligning the
fingers, settling before a release), so they are floors, not a pace. Where another cube's footprint overlaps
the first slot's (the release draws the goal independently of the cubes' cells), the tower cannot start
until that cube is moved: the floors with the base cleared add the cheapest such move first (grip to that
cube, close, the shortest slide that ends the overlap, open), then go on as before. The L, T, I tower's floors
use the stacker's grasp points on the pieces and the release's tetromino rule for the last piece (way_points).
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the environment beside this folder
from stack_env import (ACTION_SCALE, CONTROL_DT, SUCCESS_TOL, TETROMINO_STEP, StackEnv, build_model,  # noqa: E402
                       quat_rotate)
from stacker import ScriptedStacker, damped_least_squares, hand_down, in_base_way, rotation_error  # noqa: E402

CLOSE_STEPS, OPEN_STEPS = 1, 1  # the finger targets move 1.25 cm per step: one step closes on a cube
TARGET_RATE = ACTION_SCALE  # rad/s: an arm joint's target moves at most 7.5 * dt per step (speed scale 1)
_arm = build_model().actuator("joint1")
DRIVE_LAG = float(-_arm.biasprm[2] / _arm.gainprm[0])  # s: damping / stiffness of the arm's position drives
GRASP_ABOVE = ScriptedStacker.GRASP_ABOVE  # m: the grip point above an object's centre when it closes


def finger_steps(i: int, objects: int) -> int:
    """Steps of finger motion after way point i (see way_points): closing at each object, opening at each slot
    but the last (the episode ends there, the object still held)."""
    return CLOSE_STEPS if i % 2 == 0 else (OPEN_STEPS if i < 2 * objects - 1 else 0)


@dataclass
class Args:
    envs: int = 128
    """reset poses and directions measured (one per environment)"""
    episodes: int = 2000
    """episodes drawn from the reset distribution for the floor"""
    seed: int = 0


# ---------------------------------------------------------------------------------------------------
# The joint floor
# ---------------------------------------------------------------------------------------------------
def drive_table(max_steps: int = 80) -> tuple[np.ndarray, np.ndarray]:
    """One joint under a first-order drive (q' = (target - q) / DRIVE_LAG, from rest) whose target runs
    forward at TARGET_RATE for n control steps, then backwards at the same rate until the joint stops.
    Returns the whole control steps each such move takes, and the farthest distance (rad) covered within
    that many steps.

    Closed form, with R the rate, T the lag and t1 the forward time: the joint trails the target by
    e1 = R T (1 - exp(-t1 / T)) when the target turns; the lag then closes as e(s) = (e1 + R T) exp(-s / T) - R T,
    so the joint stops (e = 0) after s* = T ln(2 - exp(-t1 / T)), at the target's position R (t1 - s*).
    """
    R, T = TARGET_RATE, DRIVE_LAG
    t1 = np.arange(1, max_steps + 1) * CONTROL_DT
    s_stop = T * np.log(2 - np.exp(-t1 / T))
    steps = np.arange(1, max_steps + 1) + np.ceil(s_stop / CONTROL_DT - 1e-9).astype(int)
    reach = R * (t1 - s_stop)
    order = np.argsort(steps, kind="stable")
    return steps[order], np.maximum.accumulate(reach[order])


def joint_move_steps(dq: np.ndarray, table: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """Rest-to-rest steps of joint moves dq [M, 7]: the slowest joint's fastest move."""
    steps, reach = table
    a = np.abs(dq)
    if a.max(initial=0.0) > reach[-1]:
        raise ValueError(f"a joint move of {a.max():.2f} rad is beyond the table's {reach[-1]:.2f} rad")
    return np.where(a < 1e-6, 0, steps[np.searchsorted(reach, a)]).max(1)


def inverse_kinematics(env: StackEnv, grip: torch.Tensor, iters: int = 300) -> tuple[torch.Tensor, torch.Tensor]:
    """Arm postures [M, 7] that put the grip point at `grip` [M, 3] with the hand pointing down at the home
    pose's yaw (damped least squares from the home pose, within the joint limits); and the position error."""
    q = env.q_home.expand(len(grip), 9).clone()
    R = env.kinematics(q, jacobian=True)["hand_rot"]
    R_goal = hand_down(torch.atan2(R[:, 1, 0], R[:, 0, 0]))
    for _ in range(iters):
        kin = env.kinematics(q, jacobian=True)
        err = torch.cat((grip - kin["grip"], rotation_error(kin["hand_rot"], R_goal)), 1)
        dq = damped_least_squares(kin["jac"], err, damping=0.01)
        q[:, :7] = torch.minimum(torch.maximum(q[:, :7] + dq, env.q_low[:7]), env.q_high[:7])
    return q[:, :7], (grip - env.kinematics(q)["grip"]).norm(dim=1)


def way_points(env: StackEnv, objects: int) -> list[torch.Tensor]:
    """Each environment's grip way points as reset: [object 0, slot 0, object 1, slot 1, ...], the grip at
    GRASP_ABOVE over the centres, the last slot's point moved SUCCESS_TOL towards its object (success
    counts from there). Tetrominoes: the grip where the stacker's pads close on each piece (off its centroid),
    carried to the slot with the piece's yaw; the last piece counts once its centroid is within SUCCESS_TOL of the
    goal across and TETROMINO_STEP above the piece below (the release's rule), held at the height it was picked
    at where that is above."""
    st = env._read_state()
    ordered = st["obj_pos"].gather(1, env.order[..., None].expand(-1, -1, 3))
    slots = env._slots()
    up = torch.tensor([0.0, 0.0, GRASP_ABOVE])
    grasp = torch.zeros_like(ordered)
    if env.shape == "tetrominoes":
        quat = st["obj_quat"].gather(1, env.order[..., None].expand(-1, -1, 4))
        grasp = quat_rotate(quat, ScriptedStacker(env).grasp_offset[env.order])
    points = []
    for k in range(objects):
        pick, place = ordered[:, k] + grasp[:, k] + up, slots[:, k] + grasp[:, k] + up
        if k == objects - 1 and env.shape == "tetrominoes":
            d = pick[:, :2] - place[:, :2]
            xy = place[:, :2] + d * (SUCCESS_TOL / d.norm(dim=1, keepdim=True).clamp(min=SUCCESS_TOL))
            above = slots[:, k - 1, 2] + TETROMINO_STEP + 0.001 + up[2] if k else place[:, 2]  # 1 mm: strictly higher
            z = torch.maximum(pick[:, 2], above) if k else above
            place = torch.cat((xy, z[:, None]), 1)
        elif k == objects - 1:
            d = pick - place
            place = place + d * (SUCCESS_TOL / d.norm(dim=1, keepdim=True).clamp(min=SUCCESS_TOL))
        points += [pick, place]
    return points


def clearing_points(env: StackEnv, objects: int) -> tuple[np.ndarray, list[torch.Tensor]]:
    """Which environments have another cube on the first slot's footprint (the footprints overlap: both centres
    within a cube's width on each axis), and the grip way points that move it off: [that cube, where the
    shortest slide along one axis ends the overlap], each at GRASP_ABOVE over the centre (the nearest such cube
    where there are two). Where none is in the way the points are the first object's, a move of zero."""
    st = env._read_state()
    N, K = env.num_envs, env.num_objects
    others = st["obj_pos"].gather(1, env.order[:, 1:, None].expand(N, K - 1, 3))  # [N, K-1, 3]
    off = others[..., :2] - env.goal[:, None, :2]
    width = 2 * env._h
    overlap = in_base_way(env, others[..., :2], cube_margin=0.0) & (objects > 1)
    j = torch.where(overlap, off.abs().amax(-1), math.inf).argmin(1)
    rows = torch.arange(N)
    blocker, o = others[rows, j], off[rows, j]
    axis = o.abs().argmax(1)  # slide along the axis it is already farther out on
    slide = torch.zeros(N, 3)
    slide[rows, axis] = torch.where(o[rows, axis] < 0, -1.0, 1.0) * (width - o[rows, axis].abs())
    blocked = overlap.any(1)
    up = torch.tensor([0.0, 0.0, GRASP_ABOVE])
    first = way_points(env, objects)[0]
    pick = torch.where(blocked[:, None], blocker + up, first)
    return blocked.numpy(), [pick, torch.where(blocked[:, None], pick + slide, first)]


def route(env: StackEnv, objects: int, clear_base: bool = False) -> list[tuple[torch.Tensor, np.ndarray]]:
    """Each way point [N, 3] with the finger steps [N] after it; with `clear_base`, a cube in the first slot's way
    is moved off first (clearing_points: close on it, open after the slide; nothing where none is in the way)."""
    points = way_points(env, objects)
    legs = [(p, np.full(env.num_envs, finger_steps(i, objects))) for i, p in enumerate(points)]
    if not clear_base:
        return legs
    blocked, (pick, slid) = clearing_points(env, objects)
    return [(pick, blocked * CLOSE_STEPS), (slid, blocked * OPEN_STEPS), *legs]


def joint_floors(env: StackEnv, objects: int, clear_base: bool = False) -> tuple[np.ndarray, float]:
    """The joint floor of each environment's first episode, and the largest inverse-kinematics error (m);
    `clear_base` as in route."""
    table = drive_table()
    q_prev = env._read_state()["q"][:, :7]
    floor, worst = np.zeros(env.num_envs), 0.0
    for point, fingers in route(env, objects, clear_base):
        q, err = inverse_kinematics(env, point)
        worst = max(worst, float(err.max()))
        floor += joint_move_steps((q - q_prev).numpy(), table) + fingers
        q_prev = q
    return floor, worst


# ---------------------------------------------------------------------------------------------------
# The push floor
# ---------------------------------------------------------------------------------------------------
def _push(env: StackEnv, d: torch.Tensor, sign: float) -> tuple[torch.Tensor, torch.Tensor]:
    """One control step of the full-rate push along the horizontal directions d [N, 3]; returns the grip's
    position and velocity after it, each projected on d."""
    st = env._read_state()
    jac = env.kinematics(st["q"], jacobian=True)["jac"]
    dq = damped_least_squares(jac, torch.cat((d, torch.zeros_like(d)), 1))
    env.step(torch.cat((sign * dq / dq.abs().amax(1, keepdim=True), torch.zeros(len(d), 2)), 1))
    st = env._read_state()
    kin = env.kinematics(st["q"], jacobian=True)
    return (kin["grip"] * d).sum(1), ((kin["jac"] @ st["dq"][:, :7, None]).squeeze(-1)[:, :3] * d).sum(1)


def move_table(envs: int, seed: int, max_push: int = 20, max_brake: int = 30) -> dict[str, np.ndarray]:
    """For n = 1..max_push steps of push from rest: the median push distance, and the median steps and
    distance of the full-rate braking that follows it (over `envs` reset poses and directions)."""
    push_d, push_v, brake_n, brake_d = [], [], [], []
    env = StackEnv(envs, 3, seed, episode_length=10 ** 6)
    env.reset()
    start = env.state_dict()
    angle = 2 * np.pi * torch.rand(envs, generator=torch.Generator().manual_seed(seed))
    d = torch.stack((torch.cos(angle), torch.sin(angle), torch.zeros(envs)), 1)
    x0 = (env.kinematics(env._read_state()["q"])["grip"] * d).sum(1)
    for n in range(1, max_push + 1):
        env.load_state_dict(start)  # every push from the same reset poses
        for _ in range(n):
            x, v = _push(env, d, 1.0)
        x_push, v_push = x - x0, v
        stop_n = torch.full((envs,), float(max_brake))
        stop_x = torch.full((envs,), float("nan"))
        for t in range(1, max_brake + 1):
            x, v = _push(env, d, -1.0)
            new = stop_x.isnan() & (v <= 0)
            stop_n = torch.where(new, float(t), stop_n)
            stop_x = torch.where(new, x - x0 - x_push, stop_x)
        if stop_x.isnan().any():
            raise RuntimeError(f"{int(stop_x.isnan().sum())} pushes of {n} steps did not stop in {max_brake} steps")
        push_d.append(float(x_push.median()))
        push_v.append(float(v_push.median()))
        brake_n.append(float(stop_n.median()))
        brake_d.append(float(stop_x.median()))
    return {"push_steps": np.arange(1, max_push + 1), "push_distance": np.array(push_d), "push_speed": np.array(push_v),
            "brake_steps": np.array(brake_n), "brake_distance": np.array(brake_d)}


def move_steps(distance: np.ndarray, table: dict[str, np.ndarray]) -> np.ndarray:
    """Fewest steps for rest-to-rest moves of `distance` metres [M]: push n steps then brake, with a cruise at
    the speed reached in between where push and braking alone fall short (a straight push from one pose
    leaves the workspace after ~15 steps, so long moves are priced at the speeds measured before that)."""
    reach = table["push_distance"] + table["brake_distance"]  # [n]
    steps = table["push_steps"] + table["brake_steps"]
    d = np.asarray(distance, dtype=float)[:, None]
    cruise = np.clip(d - reach, 0.0, None) / table["push_speed"] / CONTROL_DT  # steps at the speed reached
    return np.where(d[:, 0] <= 0, 0.0, (steps + cruise).min(1))


def push_floors(env: StackEnv, objects: int, table: dict[str, np.ndarray], clear_base: bool = False) -> np.ndarray:
    """The push floor of each environment's first episode (as reset); `clear_base` as in route."""
    at = env.kinematics(env._read_state()["q"])["grip"]
    floor = np.zeros(env.num_envs)
    for point, fingers in route(env, objects, clear_base):
        floor += move_steps((point - at).norm(dim=1).numpy(), table) + fingers
        at = point
    return floor


def main() -> None:
    import tyro

    from ppo_stack import ppo_io  # noqa: PLC0415  (tyro's parse errors in one line)

    args = ppo_io.one_line_cli("pace_floor.py", lambda: tyro.cli(Args))
    for name in ("envs", "episodes"):
        if getattr(args, name) < 1:
            raise SystemExit(f"pace_floor.py: error: --{name} {getattr(args, name)}: must be >= 1")
    if not 0 <= args.seed <= 2**32 - 2:  # the episodes' environment takes seed + 1
        raise SystemExit(f"pace_floor.py: error: --seed {args.seed}: must be from 0 to 2**32 - 2")
    torch.set_num_threads(1)
    steps, reach = drive_table()
    print("joint: one joint's fastest rest-to-rest move of " + ", ".join(
        f"{x} rad in {steps[np.searchsorted(reach, x)]} steps" for x in (0.2, 0.5, 1.0, 2.0)))
    table = move_table(args.envs, args.seed)
    print("push: steps of push | distance (m) | then braking: steps, distance (m)   (medians)")
    for n in (4, 8, 12, 15, 20):
        print(f"{n:>25} | {table['push_distance'][n - 1]:>12.3f} | {table['brake_steps'][n - 1]:>6.0f}, "
              f"{table['brake_distance'][n - 1]:.3f}")
    print("push: rest-to-rest moves of " + ", ".join(
        f"{d} m in {move_steps(np.array([d]), table)[0]:.0f} steps" for d in (0.1, 0.2, 0.3, 0.5)))
    for objects, length, shape in ((3, 150, "cubes"), (2, 100, "cubes"), (1, 150, "cubes"), (3, 150, "tetrominoes")):
        env = StackEnv(args.episodes, 3, args.seed + 1, shape=shape, episode_length=length, active_objects=objects)
        env.reset()
        task, cubes = ("L, T, I tower" if shape == "tetrominoes" else f"{objects} object(s)"), shape == "cubes"
        joint, ik_err = joint_floors(env, objects)
        floors = [("joint", joint, ik_err), ("push", push_floors(env, objects, table), None)]
        if cubes and objects > 1:
            blocked = clearing_points(env, objects)[0]
            print(f"{objects} objects: another cube's footprint overlaps the first slot's in {blocked.mean():.3f} "
                  "of the episodes")
            floors += [("joint, base cleared,", *joint_floors(env, objects, clear_base=True)),
                       ("push, base cleared,", push_floors(env, objects, table, clear_base=True), None)]
        for name, f, err in floors:
            quantiles = (f"90th percentile {np.quantile(f, 0.9):.0f}" if cubes else
                         f"80th / 90th percentile {np.quantile(f, 0.8):.0f} / {np.quantile(f, 0.9):.0f}")
            ik = f" (inverse kinematics within {err * 1000:.1f} mm)" if err is not None else ""
            print(f"{task}, {length} steps, {name} floor: mean {f.mean():.1f}, {quantiles}; episodes whose floor fits: "
                  f"{(f <= length).mean():.2f}{ik}")


if __name__ == "__main__":
    main()
