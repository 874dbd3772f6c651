"""Tests of stack_env.StackEnv on the CPU backend .

Expected values are recomputed here from the MuJoCo state (an MjData of one environment, float64) and
from docs/reference.md's numbers, not from the environment's own helpers. States are set up by writing
positions into the physics through env.physics.reset (the CPU backend's bound arrays).

Tests named `test_bug_*` pin environment bugs found (and fixed) while this suite was written.
"""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch

import stack_env
import stacker as stacker_module
from stack_env import StackEnv
from stacker import ScriptedStacker, run_stacker

REPO = Path(__file__).resolve().parents[1]

# The scripted stacker's budget for the full 3-cube tower (the paper's episode is 150 steps).
STACKER_EPISODE_LENGTH = 400
STACKER_TOWER_THRESHOLD = 0.5
STACKER_SINGLE_THRESHOLD = 0.8
STACKER_TETROMINO_THRESHOLD = 0.5

# docs/reference.md numbers
Q_HOME = np.array([0.1, 0.348, -0.103, -1.95, 0.0, 2.26, 0.785398, 0.024, 0.024])
TABLE_TOP, HALF, SLOT_H, TOL = 0.15, 0.03, 0.06, 0.03
LAMBDA = {"goal_achieved": 150.0, "sub_goal_bonus": 150.0, "objects_on_target": 1.0, "box_to_goal": 5.0,
          "ee_to_box": 5.0, "action_penalty": 0.01, "touching_table": 5.0, "orientation": 0.1}
SPEED = np.array([1.0] * 7 + [0.1] * 2)
ROBOT_JOINTS = [f"joint{i}" for i in range(1, 8)] + ["finger_joint1", "finger_joint2"]
DOWN = np.array([0.0, 1.0, 0.0, 0.0])  # 180 degrees about x: link7 pointing straight down

OBJ0 = 9 + 9 + 3  # first object value in the observation
GOAL = (0.45, -0.2, TABLE_TOP + HALF)  # a tower site away from the hand's home position (x 0.61, y 0)
PARK = ((0.72, 0.25), (0.40, 0.25), (0.72, -0.05), (0.36, 0.08), (0.60, 0.28))  # objects not placed
LOW_ARM = Q_HOME.copy()
LOW_ARM[[1, 3, 5]] = (0.4, -2.6, 3.0)  # finger midpoint ~(0.42, -0.01, 0.21): under table top + 0.08
TILTED_ARM = Q_HOME.copy()
TILTED_ARM[5] += 0.785  # hand axis ~45 degrees from vertical
TILTED_ARM[7:] = 0.04  # fingers open
PINCH_ARM = TILTED_ARM.copy()
PINCH_ARM[7:] = HALF  # the pads on the faces of a cube held between them
GRIP_SCALE = 3.0  # the grip term's lambda in the reward test (0 by default: not a term of the paper)


def zeros(env):
    return np.zeros((env.num_envs, 9), np.float32)


def robot_adr(m):
    return np.array([m.joint(n).qposadr[0] for n in ROBOT_JOINTS])


def obj_adr(m, j):
    return int(m.joint(f"object{j}").qposadr[0])


def joint_range(m):
    return m.jnt_range[[m.joint(n).id for n in ROBOT_JOINTS]].T


def teleport(env, i, positions=None, *, quats=None, velocities=None, robot_q=None):
    """Write env i's physics state through env.physics.reset: object j to positions[j] (upright, at rest
    unless velocities[j] is given), the arm to robot_q (also the joint targets); the rest unchanged."""
    m = env.model
    qpos, qvel = env.physics._qpos[i].copy(), np.zeros(m.nv)
    for j, p in (positions or {}).items():
        a = obj_adr(m, j)
        qpos[a:a + 3] = p
        qpos[a + 3:a + 7] = (quats or {}).get(j, (1.0, 0.0, 0.0, 0.0))
        if velocities and j in velocities:
            v = int(m.joint(f"object{j}").dofadr[0])
            qvel[v:v + 6] = velocities[j]
    if robot_q is not None:
        qpos[robot_adr(m)] = robot_q
        env.targets[i] = torch.as_tensor(robot_q, dtype=torch.float32)
    ctrl = env.targets[i].double().numpy()
    env.physics.reset(torch.tensor([i]), torch.from_numpy(qpos[None]), torch.from_numpy(qvel[None]),
                      torch.from_numpy(ctrl[None]))


def place_tower(env, i, n_placed, offset=(0.0, 0.0, 0.0), slot_offsets=None):
    """Move env i's goal to GOAL and the first n_placed objects of its order into their slots (+ offset);
    the other objects are parked on the table away from the tower."""
    env.goal[i] = torch.tensor(GOAL)
    order = env.order[i].tolist()
    pos = {}
    for k, j in enumerate(order):
        if k < n_placed:
            extra = slot_offsets[k] if slot_offsets is not None else offset
            pos[j] = np.add(GOAL, (0.0, 0.0, k * SLOT_H)) + extra
        else:
            pos[j] = (*PARK[k - n_placed], TABLE_TOP + HALF + 1e-3)
    teleport(env, i, pos)


# ---------------------------------------------------------------------------------------------------
# shapes, spaces, dtypes, actions
# ---------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("K", [1, 3, 6])
def test_shapes_dtypes_and_spaces(K):
    N = 2
    env = StackEnv(N, K, seed=0)
    dim = 9 + 9 + 3 + 13 * K + 3 + 1
    assert env.obs_dim == dim
    if K == 3:
        assert dim == 64
    assert env.single_observation_space.shape == (dim,) and env.single_observation_space.dtype == np.float32
    assert env.observation_space.shape == (N, dim)
    assert env.single_action_space.shape == (9,) and env.action_space.shape == (N, 9)
    np.testing.assert_array_equal(env.single_action_space.low, -1.0)
    np.testing.assert_array_equal(env.single_action_space.high, 1.0)
    obs, infos = env.reset(seed=1)
    assert isinstance(obs, torch.Tensor) and obs.shape == (N, dim) and obs.dtype == torch.float32
    assert isinstance(infos, dict)
    assert env.observation_space.contains(obs.numpy())
    for actions in (np.zeros((N, 9)), torch.zeros(N, 9), env.action_space.sample()):
        obs, reward, terminated, truncated, infos = env.step(actions)
        assert obs.shape == (N, dim) and obs.dtype == torch.float32
        assert reward.shape == (N,) and reward.dtype == torch.float32
        assert terminated.shape == (N,) and terminated.dtype == torch.bool
        assert truncated.shape == (N,) and truncated.dtype == torch.bool
        assert infos["final_obs"].shape == (N, dim)


def test_random_orientation_appends_the_hand_quaternion():
    env = StackEnv(2, 3, seed=0, shape="tetrominoes", random_orientation=True)
    assert env.obs_dim == 64 + 4 and env.single_observation_space.shape == (68,)
    obs, *_ = env.step(zeros(env))
    assert obs.shape == (2, 68)
    for i in range(2):
        d = env.physics.mjdata(i)
        q7 = d.body("link7").xquat
        sign = np.sign(np.dot(obs[i, -4:].double().numpy(), q7))
        np.testing.assert_allclose(obs[i, -4:].numpy() * sign, q7, atol=1e-5)


def test_numpy_and_torch_actions_give_the_same_step():
    a = np.random.default_rng(0).uniform(-1, 1, (3, 9))
    results = []
    for convert in (lambda x: x, lambda x: x.astype(np.float32), lambda x: torch.tensor(x, dtype=torch.float32),
                    lambda x: torch.tensor(x, dtype=torch.float64)):
        env = StackEnv(3, 3, seed=5)
        env.reset()
        results.append(env.step(convert(a))[:2])
    for obs, reward in results[1:]:
        assert torch.equal(obs, results[0][0]) and torch.equal(reward, results[0][1])


def test_actions_are_clipped_and_move_the_joint_targets():
    """docs/reference.md: targets += speed_scale * dt * a * 7.5 with a clipped to [-1, 1], clamped to the limits."""
    a = np.random.default_rng(1).uniform(-3, 3, (2, 9))
    env, clipped_env = StackEnv(2, 3, seed=2), StackEnv(2, 3, seed=2)
    env.reset(), clipped_env.reset()
    lo, hi = joint_range(env.model)
    before = env.targets.double().numpy()
    obs, reward, *_ = env.step(a)
    expected = np.clip(before + SPEED * (1 / 60) * 7.5 * np.clip(a, -1, 1), lo, hi)
    np.testing.assert_allclose(env.targets.double().numpy(), expected, atol=1e-6)
    np.testing.assert_allclose(env.physics._ctrl, expected, atol=1e-6)
    obs2, reward2, *_ = clipped_env.step(np.clip(a, -1, 1))
    assert torch.equal(obs, obs2) and torch.equal(reward, reward2)


def test_control_step_is_one_sixtieth_of_a_second():
    env = StackEnv(1, 3, seed=0)
    assert env.model.opt.timestep * env.physics.substeps == pytest.approx(1 / 60, rel=1e-6)


# ---------------------------------------------------------------------------------------------------
# the observation against the MuJoCo state
# ---------------------------------------------------------------------------------------------------
def test_observation_matches_the_mujoco_state():
    env = StackEnv(2, 3, seed=3)
    env.reset()
    # object 1 of env 0 flies through the air, tilted and spinning (body and world frames differ)
    tilt = (math.cos(0.6), math.sin(0.6), 0.0, 0.0)
    teleport(env, 0, {1: (0.5, 0.2, 0.4)}, quats={1: tilt}, velocities={1: (0.3, -0.2, 0.5, 2.0, -1.0, 3.0)})
    obs, *_ = env.step(np.random.default_rng(0).uniform(-1, 1, (2, 9)))
    m = env.model
    lo, hi = joint_range(m)
    dofs = [m.joint(n).dofadr[0] for n in ROBOT_JOINTS]
    for i in range(2):
        d, o = env.physics.mjdata(i), obs[i].double().numpy()
        q = d.qpos[robot_adr(m)]
        np.testing.assert_allclose(o[:9], 2 * (q - lo) / (hi - lo) - 1, atol=1e-5)
        np.testing.assert_allclose(o[9:18], 0.1 * d.qvel[dofs], atol=1e-5)
        np.testing.assert_allclose(o[18:21], d.site("hand").xpos, atol=1e-5)
        for j in range(3):
            block = o[OBJ0 + 13 * j: OBJ0 + 13 * (j + 1)]
            a = obj_adr(m, j)
            vel = np.zeros(6)  # [angular, linear], world frame, at the body origin
            mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_BODY, m.body(f"object{j}").id, vel, 0)
            np.testing.assert_allclose(block[:3], d.qpos[a:a + 3], atol=1e-5)
            np.testing.assert_allclose(block[3:7], d.qpos[a + 3:a + 7], atol=1e-5)
            np.testing.assert_allclose(block[7:10], vel[3:], atol=1e-4)
            np.testing.assert_allclose(block[10:13], vel[:3], atol=1e-4)
        np.testing.assert_allclose(o[-4:-1], env.goal[i].numpy(), atol=1e-7)
        assert o[-1] == env.order[i, 0].item()  # nothing placed: the current object is the first in order
    assert np.abs(obs[0, OBJ0 + 13 + 7:OBJ0 + 26].numpy()).min() > 0.1  # the flying object was seen moving


def test_raw_observation_is_clipped_to_the_release_bound():
    """The release's clipObservations 5 on the raw observation: a cube spinning at 20 rad/s reads 5 (the MuJoCo
    state keeps 20); without the clip it reads the state. Nothing below the bound changes."""
    seen = {}
    for clip in (5.0, None):
        env = StackEnv(1, 3, seed=3, obs_clip=clip)
        env.reset()
        teleport(env, 0, {1: (0.5, 0.2, 0.4)}, velocities={1: (0.0, 0.0, 0.0, 0.0, 0.0, 20.0)})
        obs, *_ = env.step(np.zeros((1, 9)))
        seen[clip] = obs[0].double().numpy()
        vel = np.zeros(6)
        mujoco.mj_objectVelocity(env.model, env.physics.mjdata(0), mujoco.mjtObj.mjOBJ_BODY,
                                 env.model.body("object1").id, vel, 0)
        assert vel[2] > 15  # still spinning fast after one step
    spin = OBJ0 + 13 + 12  # object 1's angular velocity about z
    assert seen[5.0][spin] == 5.0 and seen[None][spin] > 15
    below = np.abs(seen[None]) < 5
    np.testing.assert_array_equal(seen[5.0][below], seen[None][below])
    assert np.abs(seen[5.0]).max() == 5.0
    with pytest.raises(ValueError, match="obs_clip=-1.0 is not allowed"):
        StackEnv(1, 3, obs_clip=-1.0)


# ---------------------------------------------------------------------------------------------------
# seeded determinism
# ---------------------------------------------------------------------------------------------------
def _rollout(env, actions):
    obs = [env.reset()[0]]
    rewards = []
    for a in actions:
        o, r, *_ = env.step(a)
        obs.append(o)
        rewards.append(r)
    return torch.stack(obs), torch.stack(rewards)


def test_same_seed_same_trajectory_different_seed_differs():
    actions = np.random.default_rng(0).uniform(-1, 1, (12, 3, 9))
    # episode_length 5: the autoresets inside the rollout draw from the seeded generator too
    a, b, c = (_rollout(StackEnv(3, 3, seed=s, episode_length=5), actions) for s in (7, 7, 8))
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    assert (a[0][0] - c[0][0]).abs().max() > 1e-2  # different objects, goal and start pose
    env = StackEnv(3, 3, seed=8)
    assert torch.equal(env.reset(seed=7)[0], a[0][0])  # reset(seed=...) re-seeds


# ---------------------------------------------------------------------------------------------------
# success and the one-time sub-goal bonus
# ---------------------------------------------------------------------------------------------------
def test_tower_in_its_slots_terminates_with_goal_and_sub_goal_bonuses():
    env = StackEnv(2, 3, seed=1)
    env.reset()
    place_tower(env, 0, 3)
    place_tower(env, 1, 2)
    obs, reward, terminated, truncated, infos = env.step(zeros(env))
    t = {k: v.numpy() for k, v in infos["reward_terms"].items()}
    assert terminated.tolist() == [True, False] and truncated.tolist() == [False, False]
    assert t["goal_achieved"].tolist() == [150.0, 0.0]
    assert t["sub_goal_bonus"].tolist() == [450.0, 300.0]
    assert t["objects_on_target"].tolist() == [3.0, 2.0]
    assert infos["_episode"].tolist() == [True, False]
    assert infos["episode"]["success"][0] == 1.0 and infos["episode"]["l"][0] == 1.0
    np.testing.assert_allclose(reward.numpy(), sum(t.values()), rtol=1e-6)
    # env 0 started a new episode: its objects are back on the grid, not in the tower
    final, new = infos["final_obs"][0], obs[0]
    assert (final[OBJ0:OBJ0 + 39] - new[OBJ0:OBJ0 + 39]).abs().max() > 0.01


def test_sub_goal_bonus_is_paid_once_per_object():
    env = StackEnv(1, 3, seed=2)
    env.reset()
    place_tower(env, 0, 2)
    bonuses, on_target, done = [], [], []
    for _ in range(3):
        _, _, terminated, truncated, infos = env.step(zeros(env))
        bonuses.append(infos["reward_terms"]["sub_goal_bonus"].item())
        on_target.append(infos["reward_terms"]["objects_on_target"].item())
        done.append(bool(terminated | truncated))
    assert bonuses == [300.0, 0.0, 0.0] and on_target == [2.0, 2.0, 2.0] and not any(done)
    place_tower(env, 0, 3)  # the third object joins the (re-placed) tower
    _, _, terminated, _, infos = env.step(zeros(env))
    assert infos["reward_terms"]["sub_goal_bonus"].item() == 150.0
    assert infos["reward_terms"]["goal_achieved"].item() == 150.0 and terminated.item()


def test_stop_on_all_continues_after_the_stage_and_pays_only_active_bonuses():
    env = StackEnv(1, 3, seed=3, stop_on="all", air_goal_single=False, active_objects=1)
    env.reset()
    place_tower(env, 0, 1)
    bonuses = []
    for _ in range(2):
        _, _, terminated, truncated, infos = env.step(zeros(env))
        bonuses.append(infos["reward_terms"]["sub_goal_bonus"].item())
        assert not terminated.item() and not truncated.item()
        assert infos["reward_terms"]["goal_achieved"].item() == 0.0
    assert bonuses == [150.0, 0.0]
    place_tower(env, 0, 3)
    _, _, terminated, _, infos = env.step(zeros(env))
    assert terminated.item() and infos["reward_terms"]["goal_achieved"].item() == 150.0
    assert infos["reward_terms"]["sub_goal_bonus"].item() == 0.0  # objects 2 and 3 are not active in stage 1


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_success_tolerance_is_three_centimetres_per_axis(axis):
    env = StackEnv(2, 3, seed=4)
    env.reset()
    inside, outside = np.zeros(3), np.zeros(3)
    inside[axis], outside[axis] = 0.02, 2 * TOL  # within the tolerance / twice the tolerance
    place_tower(env, 0, 3, offset=inside)
    place_tower(env, 1, 3, offset=outside)
    _, _, terminated, truncated, infos = env.step(zeros(env))
    t = infos["reward_terms"]
    assert terminated.tolist() == [True, False] and not truncated.any()
    assert t["goal_achieved"].tolist() == [150.0, 0.0]
    assert t["sub_goal_bonus"].tolist() == [450.0, 0.0]
    assert t["objects_on_target"].tolist() == [3.0, 0.0]


# ---------------------------------------------------------------------------------------------------
# every reward term against a value computed by hand from the MuJoCo state
# ---------------------------------------------------------------------------------------------------
def expected_terms(env, actions, ever, distance, grasp_scale, q_ref=None, grip_scale=GRIP_SCALE, table_margin=0.08,
                   q_start=None):
    """docs/reference.md's reward table, gated, from each env's MjData. `ever`: sub-goals achieved before. With
    `q_start` [N, 9], the orientation term is against the hand's orientation at that pose (the paper's text)."""
    m = env.model
    N, K = env.num_envs, env.num_objects
    lo, hi = joint_range(m)
    a = np.clip(actions, -1, 1)
    dist = (lambda v: np.abs(v).sum()) if distance == "l1" else (lambda v: (v ** 2).sum())
    out = {k: np.zeros(N) for k in [*LAMBDA, "grasp", "grip"]}
    ever = ever.copy()
    for i in range(N):
        d = env.physics.mjdata(i)
        order, S = env.order[i].numpy(), int(env.active_objects[i])
        goal = env.goal[i].double().numpy()
        pos = np.array([d.qpos[obj_adr(m, j):obj_adr(m, j) + 3] for j in range(K)])[order]  # by position
        slots = goal + np.outer(np.arange(K), (0.0, 0.0, SLOT_H))
        active = np.arange(K) < S
        placed = (np.abs(pos - slots) <= TOL).all(1) & active
        pending = active & ~ever[i]
        c = int(np.argmax(pending)) if pending.any() else S - 1
        ee = 0.5 * (d.site("left_finger").xpos + d.site("right_finger").xpos)
        q = d.qpos[robot_adr(m)]
        ref = 0.5 * (lo + hi) if q_ref is None else q_ref[i]
        conj, err, ref_quat = np.zeros(4), np.zeros(4), DOWN
        if q_start is not None:  # MuJoCo's own kinematics at the start pose
            d0 = mujoco.MjData(m)
            d0.qpos[robot_adr(m)] = q_start[i]
            mujoco.mj_kinematics(m, d0)
            ref_quat = d0.body("link7").xquat.copy()
        mujoco.mju_negQuat(conj, d.body("link7").xquat)
        mujoco.mju_mulQuat(err, ref_quat, conj)
        raw = {"goal_achieved": float(placed[active].all()), "sub_goal_bonus": float((placed & ~ever[i]).sum()),
               "objects_on_target": float(placed.sum()), "box_to_goal": -dist(pos[c] - slots[c]),
               "ee_to_box": -dist(ee - pos[c]), "action_penalty": -((a[i] ** 2).sum() + ((q - ref) ** 2).sum()),
               "touching_table": -float(ee[2] <= TABLE_TOP + table_margin), "orientation": -np.abs(err[1:]).sum(),
               # release (Tetris task): the grasp test point is the finger midpoint lowered by 4 cm
               "grasp": float((np.abs(ee - (0, 0, 0.04) - pos[c]) <= 0.03).all())}
        gap = d.qpos[m.joint("finger_joint1").qposadr[0]] + d.qpos[m.joint("finger_joint2").qposadr[0]]
        pads = 0.5 * (d.geom("left_pad").xpos + d.geom("right_pad").xpos)
        # the pads closed on the object, their centre within 2 cm of its centre
        raw["grip"] = float(abs(gap - 2 * HALF) <= 0.004 and np.linalg.norm(pads - pos[c]) <= 0.02)
        for k, v in raw.items():
            out[k][i] = v * {"grasp": grasp_scale, "grip": grip_scale}.get(k, LAMBDA.get(k))
        ever[i] |= placed
    return out, ever


def _prepare_reward_cases(env):
    """env 0: as reset; 1: finger midpoint low over the table; 2: first object near its slot;
    3: first object between the pads of the tilted gripper, closed on it (grasp and grip indicators);
    4: as 3 with the object 2.3 cm off the pads' centre across them: the pads closed on its edge (grasp, no grip)."""
    parked = lambda i, skip: {j: (*PARK[n], TABLE_TOP + HALF + 1e-3)  # noqa: E731
                              for n, j in enumerate(x for x in env.order[i].tolist() if x not in skip)}
    teleport(env, 1, parked(1, ()), robot_q=LOW_ARM)
    first = env.order[2, 0].item()
    env.goal[2] = torch.tensor(GOAL)
    teleport(env, 2, {**parked(2, (first,)), first: np.add(GOAL, (0.01, -0.01, 0.0))})
    # env 3: where the open gripper is when the arm is at TILTED_ARM
    d = env.physics.mjdata(3)
    d.qpos[robot_adr(env.model)] = TILTED_ARM
    mujoco.mj_kinematics(env.model, d)
    ee = 0.5 * (d.site("left_finger").xpos + d.site("right_finger").xpos)
    axis = d.body("hand").xmat.reshape(3, 3)[:, 2]
    cube = ee + 0.034 * axis  # clear of the palm, between the open pads
    assert np.abs(cube - (ee - (0, 0, 0.04))).max() < 0.027, "test set-up: the cube is not at the grasp point"
    across = d.body("hand").xmat.reshape(3, 3)[:, 0]  # the pads' width (the fingers slide along the hand's y)
    for i, at in ((3, cube), (4, cube - 0.023 * across)):
        first = env.order[i, 0].item()
        teleport(env, i, {**parked(i, (first,)), first: at}, quats={first: d.body("hand").xquat.copy()},
                 robot_q=PINCH_ARM)


@pytest.mark.parametrize("distance,joint_penalty,paper_text", [("l1", "midrange", False), ("l2sq", "midrange", False),
                                                                ("l1", "initial", False), ("l1", "midrange", True)])
def test_reward_terms_match_a_hand_computation(distance, joint_penalty, paper_text):
    """paper_text: the touching-table threshold at the table's height and the orientation term against the start
    pose's (the paper's text) instead of the release's 8 cm and downward hand."""
    env = StackEnv(5, 3, seed=6, distance=distance, joint_penalty=joint_penalty, grasp_scale=2.0,
                   reward_scales={"grip": GRIP_SCALE}, **(dict(table_threshold="paper", orientation_ref="initial")
                                                          if paper_text else {}))
    env.reset()
    q_initial = env.physics._qpos[:, robot_adr(env.model)].copy()
    _prepare_reward_cases(env)
    rng = np.random.default_rng(3)
    ever = np.zeros((5, 3), bool)
    seen = {k: [] for k in [*LAMBDA, "grasp", "grip"]}
    for _ in range(2):
        actions = rng.uniform(-1.5, 1.5, (5, 9))  # beyond [-1, 1]: the penalty uses the clipped action
        actions[[1, 3, 4]] = 0.0  # hold the prepared arms where they are, the pads on the cube
        _, reward, _, _, infos = env.step(actions)
        expected, ever = expected_terms(env, actions, ever, distance, 2.0,
                                        None if joint_penalty == "midrange" else q_initial,
                                        table_margin=0.0 if paper_text else 0.08,
                                        q_start=q_initial if paper_text else None)
        for k, v in expected.items():
            np.testing.assert_allclose(infos["reward_terms"][k].numpy(), v, rtol=1e-4, atol=1e-6, err_msg=k)
            seen[k].append(v)
        np.testing.assert_allclose(reward.numpy(), sum(expected.values()), rtol=1e-4, atol=1e-4)
    seen = {k: np.array(v) for k, v in seen.items()}  # [step, env]
    # the prepared cases exercised both values of the indicator terms
    # the low hand's finger midpoint is within 8 cm of the table, and (5.5 cm above the pads' lower edge, which are a few
    # mm over the table) above the table itself: the paper's threshold never pays
    low = [0.0, 0.0] if paper_text else [-5.0, -5.0]
    assert seen["touching_table"][:, 1].tolist() == low and seen["touching_table"][:, 0].tolist() == [0, 0]
    if paper_text:  # the arms moved away from their start poses turned the hand; env 0 is still near its start pose
        assert (seen["orientation"][:, [1, 3, 4]] < -1e-2).all() and seen["orientation"][0, 0] > -1e-3
    assert seen["grasp"][0, 3] == 2.0 and seen["grasp"][0, 0] == 0.0
    assert seen["grip"][0, 3] == GRIP_SCALE and seen["grip"][0, 0] == 0.0
    assert seen["grasp"][0, 4] == 2.0 and seen["grip"][0, 4] == 0.0  # closed on the edge: no grip, although
    d, m = env.physics.mjdata(4), env.model  # the gap is the cube's width
    assert abs(d.qpos[m.joint("finger_joint1").qposadr[0]] + d.qpos[m.joint("finger_joint2").qposadr[0]] - 2 * HALF) <= 0.004
    assert seen["sub_goal_bonus"][:, 2].tolist() == [150.0, 0.0]
    assert seen["objects_on_target"][:, 2].tolist() == [1.0, 1.0]


# ---------------------------------------------------------------------------------------------------
# reset distribution
# ---------------------------------------------------------------------------------------------------
def _reset_state(**kwargs):
    env = StackEnv(512, 3, seed=kwargs.pop("seed", 11), **kwargs)
    env.reset()
    m = env.model
    obj = np.stack([env.physics._qpos[:, obj_adr(m, j):obj_adr(m, j) + 7] for j in range(3)], 1)
    return {"env": env, "q": env.physics._qpos[:, robot_adr(m)].copy(), "obj": obj,
            "qvel": env.physics._qvel.copy(), "goal": env.goal.double().numpy(), "order": env.order.numpy()}


@pytest.fixture(scope="module")
def release_reset():
    return _reset_state()


def test_reset_objects_on_distinct_grid_cells(release_reset):
    obj = release_reset["obj"]
    gx, gy = np.linspace(0.35, 0.75, 5), np.linspace(-0.3, 0.3, 5)
    ix = np.abs(obj[..., 0:1] - gx).argmin(-1)
    iy = np.abs(obj[..., 1:2] - gy).argmin(-1)
    np.testing.assert_allclose(obj[..., 0], gx[ix], atol=1e-6)
    np.testing.assert_allclose(obj[..., 1], gy[iy], atol=1e-6)
    cell = 5 * ix + iy  # [512, 3]
    assert (np.sort(cell, 1)[:, 1:] != np.sort(cell, 1)[:, :-1]).all(), "two objects share a cell"
    counts = np.bincount(cell.ravel(), minlength=25)
    assert counts.min() > 30, counts  # every cell is used (61 expected each)
    np.testing.assert_allclose(obj[..., 2], 0.193, atol=1e-6)  # spawned where the release spawns them
    np.testing.assert_allclose(obj[..., 3:], np.broadcast_to([1.0, 0, 0, 0], obj[..., 3:].shape), atol=1e-9)
    assert not release_reset["qvel"].any()


def test_reset_goal_uniform_over_the_table_region(release_reset):
    g = release_reset["goal"]
    assert ((g[:, 0] >= 0.35) & (g[:, 0] <= 0.75) & (g[:, 1] >= -0.3) & (g[:, 1] <= 0.3)).all()
    np.testing.assert_allclose(g[:, 2], 0.193, atol=1e-6)  # three active objects: the release's goal height
    assert g[:, 0].min() < 0.37 and g[:, 0].max() > 0.73 and g[:, 1].min() < -0.28 and g[:, 1].max() > 0.28
    assert abs(g[:, 0].mean() - 0.55) < 0.02 and abs(g[:, 1].mean()) < 0.03


def test_reset_single_object_goal_in_the_air_when_gated():
    g = _reset_state(active_objects=1)["goal"]
    assert ((g[:, 2] >= 0.193 - 1e-6) & (g[:, 2] <= 0.45 + 1e-6)).all()
    assert g[:, 2].min() < 0.2 and g[:, 2].max() > 0.43
    g = _reset_state(active_objects=1, air_goal_single=False)["goal"]
    np.testing.assert_allclose(g[:, 2], 0.193, atol=1e-6)


def test_resting_heights_put_goals_on_a_resting_cube_and_spawn_just_above_it():
    r = _reset_state(heights="resting")
    np.testing.assert_allclose(r["goal"][:, 2], TABLE_TOP + HALF, atol=1e-6)
    np.testing.assert_allclose(r["obj"][..., 2], TABLE_TOP + HALF + 1e-3, atol=1e-6)
    g = _reset_state(active_objects=1, heights="resting")["goal"]
    assert ((g[:, 2] >= TABLE_TOP + HALF - 1e-6) & (g[:, 2] <= 0.45 + 1e-6)).all() and g[:, 2].min() < 0.19


def test_release_heights_a_resting_cube_counts_and_the_window_is_asymmetric():
    """Release goal at 0.193: a cube resting in the first slot (0.18) is placed, and so is one 4 cm above rest
    (0.22); one 5 cm above rest (0.23) is not: the window is -1.7 / +4.3 cm around a resting cube."""
    env = StackEnv(3, 3, seed=0, order="fixed", active_objects=1, air_goal_single=False)
    env.reset()
    for i, dz in enumerate((0.0, 0.04, 0.05)):
        slot = env._slots()[i, 0].double().numpy()
        teleport(env, i, {0: (slot[0], slot[1], TABLE_TOP + HALF + dz)})
    _, _, terminated, _, _ = env.step(zeros(env))
    assert terminated.tolist() == [True, True, False]


def test_reset_joints_release_noise(release_reset):
    q, env = release_reset["q"], release_reset["env"]
    lo, hi = joint_range(env.model)
    assert ((q >= lo - 1e-9) & (q <= hi + 1e-9)).all()
    noise = np.abs(q - Q_HOME)
    assert noise.max() <= 0.125 + 1e-6  # release: q_home + 0.25 * (U[0, 1] - 0.5)
    assert (noise[:, :7].max(0) > 0.12).all() and abs(noise[:, :7].mean() - 0.0625) < 0.005
    np.testing.assert_allclose(env.targets.double().numpy(), q, atol=1e-6)  # targets start at the pose


def test_reset_joints_paper_noise():
    s = _reset_state(start_noise="paper")
    lo, hi = joint_range(s["env"].model)
    q = s["q"]
    assert ((q >= lo - 1e-9) & (q <= hi + 1e-9)).all()
    rel = np.abs(q - Q_HOME) / (hi - lo)
    assert rel.max() <= 0.08 + 1e-6  # paper: q_home + 0.08 * range * U[-1, 1]
    assert (rel[:, :7].max(0) > 0.075).all()


def test_reset_order_permuted_or_fixed(release_reset):
    order = release_reset["order"]
    assert (np.sort(order, 1) == np.arange(3)).all()
    perms, counts = np.unique(order, axis=0, return_counts=True)
    assert len(perms) == 6 and counts.min() > 50, counts  # 85 expected each
    fixed = _reset_state(order="fixed")["order"]
    assert (fixed == np.arange(3)).all()


# ---------------------------------------------------------------------------------------------------
# termination, truncation, autoreset
# ---------------------------------------------------------------------------------------------------
def test_episode_limit_truncates_and_autoresets():
    env = StackEnv(2, 3, seed=5, episode_length=5)
    env.reset()
    for t in range(1, 6):
        obs, reward, terminated, truncated, infos = env.step(zeros(env))
        assert not terminated.any()
        assert truncated.tolist() == [t == 5] * 2, t
    assert infos["_episode"].all() and infos["episode"]["l"].tolist() == [5.0, 5.0]
    assert (infos["final_obs"] - obs).abs().amax(1).min() > 1e-3  # the reset observation is a new episode
    assert torch.isfinite(infos["episode"]["r"]).all()
    for _ in range(4):
        _, _, terminated, truncated, _ = env.step(zeros(env))
        assert not (terminated | truncated).any()
    _, _, _, truncated, infos = env.step(zeros(env))
    assert truncated.all() and infos["episode"]["l"].tolist() == [5.0, 5.0]


# ---------------------------------------------------------------------------------------------------
# curriculum mechanics: padded observations, the stage taking effect at the next reset
# ---------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("K", [3, 6])
def test_padded_observations_zero_exactly_the_inactive_objects(K):
    stages = torch.tensor([1, 2, K])
    for pad in (True, False):
        env = StackEnv(3, K, seed=7, pad_inactive=pad)
        env.set_active_objects(stages)
        obs_list = [env.reset()[0]]
        obs_list.append(env.step(np.random.default_rng(0).uniform(-1, 1, (3, 9)))[0])
        for obs in obs_list:
            for i in range(3):
                inactive = set(env.order[i, int(stages[i]):].tolist()) if pad else set()
                for j in range(K):
                    block = obs[i, OBJ0 + 13 * j: OBJ0 + 13 * (j + 1)]
                    if j in inactive:
                        assert (block == 0).all(), (pad, i, j)
                    else:
                        assert (block != 0).any(), (pad, i, j)


def test_set_active_objects_takes_effect_at_the_next_reset():
    env = StackEnv(3, 3, seed=8, episode_length=3)
    env.reset()
    assert env.active_objects.tolist() == [3, 3, 3]
    env.set_active_objects(1)
    env.step(zeros(env))
    assert env.active_objects.tolist() == [3, 3, 3]  # not yet
    env.set_active_objects(torch.tensor([1, 2, 1]))
    env.step(zeros(env))
    _, _, _, truncated, infos = env.step(zeros(env))  # the episode limit: autoreset
    assert truncated.all()
    assert infos["episode"]["stage"].tolist() == [3.0, 3.0, 3.0]  # the finished episodes' stage
    assert env.active_objects.tolist() == [1, 2, 1]
    env.set_active_objects(2)
    env.reset()
    assert env.active_objects.tolist() == [2, 2, 2]


# ---------------------------------------------------------------------------------------------------
# recovery from a diverging simulation
# ---------------------------------------------------------------------------------------------------
def _inject(env, how, i):
    if how == "qvel":
        env.physics._qvel[i, 3] = np.nan
    elif how == "inf":  # infinities of both signs in one row: its sum is NaN, each part's inf
        env.physics._qpos[i, obj_adr(env.model, 0)] = np.inf
        env.physics._qvel[i, 0], env.physics._qvel[i, 5] = -np.inf, np.inf
    elif how == "diverge":  # finite but absurd speeds: the state turns NaN within the control step's substeps
        env.physics._qvel[i] = 1e8 * np.linspace(-0.5, 0.5, env.model.nv)
    else:  # NaN position of an object, written through the physics seam
        qpos = env.physics._qpos[i].copy()
        qpos[obj_adr(env.model, 0)] = np.nan
        env.physics.reset(torch.tensor([i]), torch.from_numpy(qpos[None]), torch.zeros(1, env.model.nv),
                          env.targets[i:i + 1].double())


def _check_recovery(how, steps_before):
    env, clean = StackEnv(3, 3, seed=9), StackEnv(3, 3, seed=9)
    env.reset(), clean.reset()
    actions = np.random.default_rng(0).uniform(-1, 1, (steps_before + 2, 3, 9))
    for a in actions[:steps_before]:
        env.step(a), clean.step(a)
    _inject(env, how, 1)
    obs, reward, terminated, truncated, infos = env.step(actions[steps_before])
    obs_c, reward_c, *_ = clean.step(actions[steps_before])
    assert infos["sim_resets"] >= 1
    assert truncated.tolist() == [False, True, False] and not terminated.any()
    for x in (obs, reward, infos["final_obs"], *infos["reward_terms"].values()):
        assert torch.isfinite(x).all()
    assert env.t[1].item() == 0  # restarted
    assert torch.equal(obs[[0, 2]], obs_c[[0, 2]]) and torch.equal(reward[[0, 2]], reward_c[[0, 2]])
    ep = infos["episode"]  # the diverged episode's return is what it earned; its distances are unknown, not made up
    assert torch.isfinite(ep["r"]).all() and all(ep[k][1].isnan() for k in ("ee_to_object", "object_lift", "top_speed"))
    assert all(torch.isfinite(ep[k][[0, 2]]).all() for k in ("ee_to_object", "object_lift", "top_speed"))
    obs, reward, *_ = env.step(actions[steps_before + 1])
    assert torch.isfinite(obs).all() and torch.isfinite(reward).all()


def test_nan_mid_episode_resets_only_that_env():
    _check_recovery("qvel", steps_before=3)


def test_an_infinite_state_is_flagged_and_restarted():
    _check_recovery("inf", steps_before=3)


@pytest.mark.parametrize("how", ["qvel", "qpos"])
def test_bug_nan_in_the_first_step_of_an_episode_is_detected(how):
    """Was broken: MuJoCo's own auto-reset (mjWARN_BADQVEL/BADQPOS resets the MjData to qpos0) hides the
    divergence from CpuPhysics.step, whose clock check needs time_before > 0; see the report."""
    _check_recovery(how, steps_before=0)


def test_a_sim_that_diverges_within_a_step_is_flagged_and_never_stepped_diverged():
    """A state that turns NaN between substeps: MuJoCo 4.1 crashes the process when it steps one (stepping
    the 4 substeps in one plain call does, on this state), so CpuPhysics must stop that sim within the call."""
    _check_recovery("diverge", steps_before=2)


# ---------------------------------------------------------------------------------------------------
# the scripted stacker
# ---------------------------------------------------------------------------------------------------
def first_episodes(env):
    """Each env's first episode under the scripted stacker: success [N] and length [N]. Counting one
    episode per env keeps short (successful) episodes from being over-represented."""
    env.reset()
    stacker = ScriptedStacker(env)
    success = torch.full((env.num_envs,), -1.0)
    length = torch.zeros(env.num_envs)
    while (success < 0).any():
        _, _, terminated, truncated, infos = env.step(stacker.act())
        done = terminated | truncated
        new = done & (success < 0)
        success[new], length[new] = infos["episode"]["success"][new], infos["episode"]["l"][new]
        for i in (new & terminated).nonzero().flatten().tolist():  # a success is a real tower
            final = infos["final_obs"][i]
            pos = final[OBJ0:OBJ0 + 13 * env.num_objects].reshape(-1, 13)[:, :3]
            goal = final[-4:-1]
            if env.shape == "tetrominoes":  # the release's rule: every piece over the goal, each higher than the last
                assert ((pos[:, :2] - goal[:2]).abs() <= TOL).all(), f"env {i}: a piece is off the goal"
                assert (pos[:, 2].sort().values.diff() > 0.01).all(), f"env {i}: the pieces are not stacked"
                continue
            for k in range(int(infos["episode"]["stage"][i])):
                slot = goal + torch.tensor([0.0, 0.0, k * SLOT_H])
                assert ((pos - slot).abs() <= TOL).all(1).any(), f"env {i}: no object in slot {k}"
        stacker.reset(done)
    return success, length


def test_stacker_single_object_stage():
    env = StackEnv(8, 3, seed=0, episode_length=150, air_goal_single=False)
    env.set_active_objects(1)
    success, length = first_episodes(env)
    print(f"single object: success {success.mean():.2f}, lengths {length.tolist()}")
    assert success.mean() >= STACKER_SINGLE_THRESHOLD, (success.tolist(), length.tolist())


def test_stacker_three_cube_tower():
    env = StackEnv(8, 3, seed=0, episode_length=STACKER_EPISODE_LENGTH)
    success, length = first_episodes(env)
    print(f"3-cube tower: success {success.mean():.2f}, lengths {length.tolist()}")
    assert success.mean() >= STACKER_TOWER_THRESHOLD, (success.tolist(), length.tolist())


def test_stacker_tetromino_tower():
    """L, T and I pieces stacked under the release's tetromino rule: the pads close where the piece has no foot
    or stem beside the bar (ScriptedStacker.TETROMINO_GRASP), and each piece is let go resting on the one below."""
    env = StackEnv(8, 3, seed=0, shape="tetrominoes", episode_length=STACKER_EPISODE_LENGTH)
    success, length = first_episodes(env)
    print(f"tetromino tower: success {success.mean():.2f}, lengths {length.tolist()}")
    assert success.mean() >= STACKER_TETROMINO_THRESHOLD, (success.tolist(), length.tolist())


def _blocked_base_scene(env):
    """Every env: the tower's second object standing on the first slot (the goal at (0.55, 0) on the table), the
    first and third objects on cells of the reset grid well away from it."""
    env.reset()
    state = env.state_dict()
    qpos = state["physics"]["qpos"]
    goal = torch.tensor([0.55, 0.0, env.goal[0, 2].item()])
    env.goal[:] = goal
    where = {0: (0.45, -0.2), 1: (0.55, 0.0), 2: (0.65, 0.2)}  # by tower position
    for i in range(env.num_envs):
        for k, (x, y) in where.items():
            adr = env._obj_q_adr[env.order[i, k]]
            qpos[i, adr] = torch.tensor([x, y, goal[2].item(), 1.0, 0.0, 0.0, 0.0], dtype=qpos.dtype)
    env.physics.load_state_dict(state["physics"])


def _run_blocked_base(env, steps):
    stacker = ScriptedStacker(env)
    success = torch.zeros(env.num_envs, dtype=torch.bool)
    for _ in range(steps):
        _, _, terminated, _, _ = env.step(stacker.act())
        success |= terminated
        stacker.reset(terminated)
        if success.all():
            break
    return success, stacker


@pytest.mark.parametrize("shape", ["cubes", "tetrominoes"])
def test_stacker_clears_an_object_standing_on_the_base_slot(monkeypatch, shape):
    """The release draws the goal independently of the objects' cells, so the tower's second object may stand
    where the first must go. The stacker first carries it to a free cell, then builds the tower; without that step
    (the same scene, clearing switched off) no tower is built in the same time."""
    env = StackEnv(4, 3, seed=0, episode_length=600, shape=shape)
    _blocked_base_scene(env)
    success, stacker = _run_blocked_base(env, 600)
    assert success.float().mean() >= 0.75, success.tolist()

    monkeypatch.setattr(ScriptedStacker, "CLEAR_BASE", -1.0)  # no object ever counts as in the way
    monkeypatch.setattr(ScriptedStacker, "CLEAR_TETROMINO", -1.0)
    env = StackEnv(4, 3, seed=0, episode_length=600, shape=shape)
    _blocked_base_scene(env)
    success, stacker = _run_blocked_base(env, 600)
    assert not stacker.clearing.any()
    assert success.float().mean() <= 0.25, success.tolist()


class _FixedOutcomeEnv:
    """Two envs without physics: env 0 succeeds on every step, env 1 fails at the episode limit (5)."""

    num_envs = 2
    device = torch.device("cpu")

    def __init__(self):
        self.t = torch.zeros(2)

    def reset(self):
        self.t[:] = 0
        return torch.zeros(2, 1), {}

    def step(self, actions):
        self.t += 1
        terminated = torch.tensor([True, False])
        truncated = ~terminated & (self.t >= 5)
        infos = {"episode": {"success": terminated.float(), "l": self.t.clone()}}
        self.t[terminated | truncated] = 0
        return torch.zeros(2, 1), torch.zeros(2), terminated, truncated, infos


class _IdleStacker:
    def __init__(self, env):
        self.n = env.num_envs

    def act(self):
        return torch.zeros(self.n, 9)

    def reset(self, done=None):
        pass


def test_bug_run_stacker_rate_is_not_biased_towards_short_episodes(monkeypatch):
    """Half of the episode starts succeed, so the success rate is 0.5; run_stacker counts episodes in the
    order they finish, so an env with short (successful) episodes contributes more of them. (Fixed.)"""
    monkeypatch.setattr(stacker_module, "ScriptedStacker", _IdleStacker)
    result = run_stacker(_FixedOutcomeEnv(), episodes=4, progress=False)
    assert result["success_rate"] == pytest.approx(0.5)
    odd = run_stacker(_FixedOutcomeEnv(), episodes=3, progress=False)  # quotas 2 + 1: exactly 3 episodes
    assert len(odd["lengths"]) == 3 and odd["successes"] == 2 and sorted(odd["lengths"]) == [1, 1, 5]


def test_run_stacker_labels_each_episode_from_the_step_it_ended(monkeypatch):
    """label(env) is read before each step; an episode gets the value of the step in which it ended (env 0
    ends every step, env 1 at its 5th)."""
    monkeypatch.setattr(stacker_module, "ScriptedStacker", _IdleStacker)
    env = _FixedOutcomeEnv()
    result = run_stacker(env, episodes=4, progress=False, label=lambda e: e.t * 10 + torch.arange(2))
    pairs = sorted(zip(result["episode_successes"], result["labels"], result["lengths"]))
    assert pairs == [(0.0, 41, 5), (0.0, 41, 5), (1.0, 0, 1), (1.0, 0, 1)]


def test_bug_grasp_indicator_is_on_while_the_stacker_carries_the_object():
    """The grasp term (lambda 2 for tetrominoes) should fire when the hand holds the current object.
    Was broken: the finger sites are at the finger bodies' origins, ~4.9 cm above a held cube's centre."""
    env = StackEnv(4, 3, seed=1, episode_length=150, air_goal_single=False, grasp_scale=2.0)
    env.set_active_objects(1)
    env.reset()
    stacker = ScriptedStacker(env)
    carried, grasp = 0, 0
    rows = torch.arange(4)
    for _ in range(100):
        _, _, terminated, truncated, infos = env.step(stacker.act())
        done = terminated | truncated
        obj_z = env.physics.qpos[:, env._obj_q_adr[:, 2]][rows, env.order[:, 0]]
        lifted = ~done & (obj_z > TABLE_TOP + HALF + 0.02)  # on a table-top goal only a held cube is up
        carried += int(lifted.sum())
        grasp += int((infos["reward_terms"]["grasp"][lifted] == 2.0).sum())
        stacker.reset(done)
    assert carried >= 20, "test set-up: the stacker did not lift the cube"
    assert grasp >= 0.8 * carried, f"grasp indicator on in {grasp} of {carried} carried steps"


# ---------------------------------------------------------------------------------------------------
# bad arguments
# ---------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("kwargs,name,bad,allowed", [
    ({"num_objects": 0}, "num_objects", "0", "6"),
    ({"num_objects": 7}, "num_objects", "7", "6"),
    ({"num_envs": 0}, "num_envs", "0", "1"),
    ({"shape": "spheres"}, "shape", "spheres", "tetrominoes"),
    ({"reward_mode": "x"}, "reward_mode", "'x'", "gated"),
    ({"order": "x"}, "order", "'x'", "permute"),
    ({"stop_on": "x"}, "stop_on", "'x'", "active"),
    ({"distance": "x"}, "distance", "'x'", "l2sq"),
    ({"start_noise": "x"}, "start_noise", "'x'", "paper"),
    ({"episode_length": 0}, "episode_length", "0", "1"),
    ({"backend": "x"}, "backend", "'x'", "cpu"),
    ({"grasp_scale": -1.0}, "grasp_scale", "-1", "0"),
    ({"nthread": -1}, "nthread", "-1", "0"),
    ({"reward_scales": {"grasp_bonus": 1.0}}, "reward_scales", "grasp_bonus", "touching_table"),
    ({"reward_scales": {"ee_to_box": float("nan")}}, "reward_scales", "nan", "0"),
    ({"active_objects": 1.5}, "active_objects", "1.5", "from 1 to 3"),  # was truncated to 1
])
def test_bad_constructor_arguments_raise(kwargs, name, bad, allowed):
    args = {"num_envs": 2, "num_objects": 3, "seed": 0}
    args.update(kwargs)
    with pytest.raises(ValueError) as e:
        StackEnv(args.pop("num_envs"), args.pop("num_objects"), **args)
    msg = str(e.value)
    assert name in msg and bad in msg and allowed in msg, msg


@pytest.fixture(scope="module")
def small_env():
    return StackEnv(2, 3, seed=0)


@pytest.mark.parametrize("stage", [0, 4])
def test_bad_stage_raises(small_env, stage):
    with pytest.raises(ValueError, match=f"active_objects={stage}") as e:
        small_env.set_active_objects(stage)
    assert "3" in str(e.value).split("allowed")[-1]


@pytest.mark.parametrize("shape", [(2, 8), (9,), (3, 9), (2, 9, 1)])
def test_actions_of_the_wrong_shape_raise(small_env, shape):
    with pytest.raises(ValueError) as e:
        small_env.step(np.zeros(shape))
    assert str(tuple(shape)) in str(e.value) and "(2, 9)" in str(e.value)


@pytest.mark.parametrize("stage", [[1, 2, 3], [[1, 2]], 1.5])
def test_bug_set_active_objects_rejects_wrong_length_or_fractional_stages(small_env, stage):
    """Was broken: a per-env list of the wrong length raises torch's RuntimeError, and 1.5 is silently
    truncated to 1 (a ValueError naming the value; nothing silently changed)."""
    with pytest.raises(ValueError, match="active_objects"):
        small_env.set_active_objects(stage)


def test_state_dict_resumes_the_same_episodes():
    """A second env loaded from the first's state_dict continues bit-identically (checkpoint resume), with
    objects asleep when the state is taken (MuJoCo keeps that outside the state; taking it wakes them)."""
    a = StackEnv(4, 3, seed=0)
    a.reset()
    actions = 2 * torch.rand(50, 4, 9, generator=torch.Generator().manual_seed(0)) - 1
    for x in actions[:30]:
        a.step(x)
    assert (a.physics.batch.bind("tree_asleep")[:, 1:] >= 0).sum() >= 4  # most resting cubes sleep by now
    b = StackEnv(4, 3, seed=123)
    b.reset()
    b.load_state_dict(a.state_dict())
    for x in actions[30:]:
        obs_a, rew_a, term_a, trunc_a, _ = a.step(x)
        obs_b, rew_b, term_b, trunc_b, _ = b.step(x)
        assert torch.equal(obs_a, obs_b) and torch.equal(rew_a, rew_b)
        assert torch.equal(term_a, term_b) and torch.equal(trunc_a, trunc_b)
    with pytest.raises(ValueError, match="num_envs"):
        StackEnv(2, 3, seed=0).load_state_dict(a.state_dict())


def test_nan_actions_are_zeroed_and_counted():
    env = StackEnv(2, 3, seed=0)
    env.reset()
    actions = torch.zeros(2, 9)
    actions[1, 3] = float("nan")
    before = env.targets.clone()
    obs, reward, *_, infos = env.step(actions)
    assert infos["nan_actions"] == 1
    assert torch.isfinite(obs).all() and torch.isfinite(reward).all()
    assert torch.equal(env.targets, before)  # the NaN moved nothing, like a zero action


def test_the_bench_times_steps_without_resets(monkeypatch, capsys):
    """`stack_env.py bench` times whole steps of running episodes: no episode ends inside a timed run."""
    import stacker  # tools/ is on the path (conftest.py)

    ended = []

    class Counting(StackEnv):
        def step(self, actions):
            out = super().step(actions)
            ended.append(int((out[2] | out[3]).sum()))
            return out

    monkeypatch.setattr(stacker, "StackEnv", Counting)
    stacker.bench(stacker.Bench(num_envs=(3,), steps=4, repeats=2))
    assert len(ended) == 1 + 2 * 4 and sum(ended) == 0, ended  # the warm-up, then two timed runs of 4 steps
    assert "env/raw physics ratio at 3 envs" in capsys.readouterr().out


POLICY = str(REPO / "checkpoints" / "stage1_seed1.pt")


@pytest.mark.parametrize("argv, message", [
    (["stack_env.py", "demo", "--episodes", "0"], "--episodes 0: must be >= 1"),
    (["stack_env.py", "demo", "--active-objects", "4"], "--active-objects 4: must be from 1 to --num-objects (3)"),
    (["stack_env.py", "bench", "--steps", "0"], "--steps 0: must be >= 1"),
    (["stack_env.py", "demo", "--video", "/no/such/dir/a.mp4"], "--video /no/such/dir/a.mp4: must end in .mp4"),
    (["maze_toy.py", "train", "--horizon", "0"], "--horizon must be >= 1"),
    (["ppo_stack.py", "--seed", "-5"], "--seed -5: must be >= 0"),
    (["ppo_stack.py", "--gamma", "2"], "--gamma 2.0: must be finite and in (0, 1]"),
    (["ppo_stack.py", "--reward-multiplier", "nan"], "--reward-multiplier nan: must be finite"),
    (["ppo_stack.py", "--reward-scales", "foo", "1"], "--reward-scales foo 1.0: foo is not a reward term; use one of"),
    (["ppo_stack.py", "--reward-scales", "ee_to_box", "-1"], "--reward-scales ee_to_box -1.0: must be finite and >= 0"),
    (["ppo_stack.py", "--device", "cuda:0"], "--device cuda:0 with --backend cpu: C MuJoCo's environment lives on"),
    (["ppo_stack.py", "--num-envs", "16", "--minibatch-size", "100000"], "--minibatch-size 100000: must be from 1"),
    (["ppo_stack.py", "--num-envs", "4", "--horizon", "8", "--num-minibatches", "33"],
     "--num-minibatches 33: must be from 1 to the rollout of H * num_envs = 8 * 4 = 32 samples"),
    (["ppo_stack.py", "--eval", "/"], "--eval /: is a directory"),
    (["ppo_stack.py", "--eval", __file__], "not a readable checkpoint"),
    (["ppo_stack.py", "--eval", POLICY, "--num-objects", "2"], "--num-objects 2: --eval"),
    (["ppo_stack.py", "--eval", POLICY, "--video", "clip.avi"], "--video clip.avi: must end in .mp4 or .gif"),
    (["ppo_stack.py", "--eval", POLICY, "--video", str(REPO / "docs" / "figures" / "stage1_policy.gif")], "exists; give a new"),
    (["ppo_stack.py", "--resume", POLICY], "policy-only export"),
    (["ppo_stack.py", "--plot", "/"], "--plot /: not a run directory"),
    (["ppo_stack.py", "--runs-dir", __file__], "is not a writable directory"),
    (["ppo_stack.py", "--run-name", ".."], "--run-name '..': is not one plain folder name"),
    (["ppo_stack.py", "--seed", "abc"], "ppo_stack.py: error: Error parsing --seed: invalid literal for int()"),
    (["ppo_stack.py", "--num-envs", "2", "--horizon", "8", "--episode-length", "8", "--minibatch-size", "8",
      "--hidden", "16", "16", "--torch-threads", "1", "--env-threads", "1", "--learning-rate", "1e30"],
     "training diverged at update 1 (step 16): the policy_loss is nan; nothing of this update was saved"),
    (["stack_env.py", "demo", "--seed", "-1"], "--seed -1: must be from 0 to 2**32 - 1"),
    (["stack_env.py", "demo", "--episodes", "x"], "stack_env.py: error: Error parsing --episodes"),
    (["maze_toy.py", "train", "--loop-fraction", "nan"], "--loop-fraction must be in [0, 1], got nan"),
    (["maze_toy.py", "train", "--seed", "-1"], "--seed must be from 0 to 2**32 - 1, got -1"),
])
def test_command_lines_give_one_line_errors(argv, message, tmp_path):
    r = subprocess.run([sys.executable, str(REPO / argv[0]), *argv[1:]], cwd=tmp_path,
                       capture_output=True, text=True, timeout=120, env={**__import__("os").environ,
                                                                        "PYTHONPATH": str(REPO)})
    lines = r.stderr.strip().splitlines()
    assert r.returncode != 0 and "Traceback" not in r.stderr and len(lines) == 1 and message in lines[0], r.stderr
    assert not any(tmp_path.iterdir())  # nothing written (a diverged start leaves nothing)
    assert argv[0] != "maze_toy.py" or not r.stdout  # refused before the maze is drawn


def test_an_episode_s_last_frame_is_drawn_from_its_final_observation():
    """The demo's video ends each episode on its last state, which the environment has reset by the time step()
    returns: drawn from the final observation, it is the frame the live state gives, pixel for pixel."""
    import mujoco
    from stacker import _frame_of
    env = StackEnv(2, 3, seed=0)
    env.reset()
    for _ in range(20):
        env.step(2 * torch.rand(2, 9, generator=torch.Generator().manual_seed(_)) - 1)
    renderer = mujoco.Renderer(env.model, 96, 96)
    live = env.render(0, "front", renderer=renderer)
    assert np.array_equal(_frame_of(env, env._obs[0], renderer, mujoco.MjData(env.model)), live)
    assert not np.array_equal(_frame_of(env, env._obs[1], renderer, mujoco.MjData(env.model)), live)  # env 1's


def test_demo_runs_the_episodes_asked_for_and_films_env_0(tmp_path):
    """`demo --episodes 3` runs 3 episodes (one environment each), and its video holds env 0's episode at the
    control rate; a second run refuses to overwrite that video."""
    video = tmp_path / "demo.mp4"
    argv = [sys.executable, str(REPO / "stack_env.py"), "demo", "--episodes", "3", "--episode-length", "20",
            "--video", str(video)]
    r = subprocess.run(argv, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "(0/3)" in r.stdout and "first 1 of the 3 episodes" in r.stdout, r.stdout
    import imageio.v2 as imageio
    reader = imageio.get_reader(video)
    frames = sum(1 for _ in reader)
    assert reader.get_meta_data()["fps"] == 60 and frames == 20, (reader.get_meta_data(), frames)  # steps 1-20 of 20
    size = video.stat().st_size
    r = subprocess.run(argv, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert r.returncode != 0 and "exists; give a new file name" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert video.stat().st_size == size


@pytest.mark.parametrize("rule, current_after_out_of_order, index_after_both", [
    ("release", 1, 2),  # the number of sub-goals achieved; the observation's index capped at K - 1
    ("first_pending", 0, 1),  # the first active position not placed; capped at the last active one
])
def test_current_object_rule_when_sub_goals_come_out_of_order(rule, current_after_out_of_order, index_after_both):
    """Stage 2, fixed order: the position-1 cube lands in slot 1 on top of the inactive position-2 cube, so
    the first sub-goal achieved is position 1's. The rules then disagree on the current object, in the
    reward (ee_to_box measures the hand to it) and in the observation's index."""
    env = StackEnv(1, 3, seed=0, order="fixed", stop_on="all", active_objects=2, current_object=rule)
    env.reset()
    env.goal[0] = torch.tensor(GOAL)
    teleport(env, 0, {2: GOAL, 1: np.add(GOAL, (0, 0, SLOT_H)), 0: (*PARK[0], TABLE_TOP + HALF + 1e-3)})
    env.step(zeros(env))  # the sub-goal of position 1 is recorded
    assert env.ever_placed[0].tolist() == [False, True, False]
    obs, _, _, _, infos = env.step(zeros(env))
    assert int(obs[0, -1]) == current_after_out_of_order
    st = env._read_state()
    expected = (st["obj_pos"][0, current_after_out_of_order] - st["ee"][0]).abs().sum()
    assert infos["reward_terms"]["ee_to_box"].item() == pytest.approx(-5.0 * expected.item(), rel=1e-4, abs=1e-4)
    teleport(env, 0, {0: GOAL, 1: np.add(GOAL, (0, 0, SLOT_H)), 2: (*PARK[0], TABLE_TOP + HALF + 1e-3)})
    env.step(zeros(env))  # both active sub-goals achieved; stop_on="all" keeps the episode going
    obs, _, terminated, _, _ = env.step(zeros(env))
    assert env.ever_placed[0].tolist() == [True, True, False] and not terminated.item()
    assert int(obs[0, -1]) == index_after_both


def test_grasp_probe_lift_carries_a_cube_the_stacker_grasped():
    """tools/grasp_probe.py's scripted lift, taking over where the scripted stacker has closed on the cube:
    the cube rises with the pads (a pinch that holds is counted as held)."""
    import grasp_probe as probe  # tools/ is on the path (conftest.py)
    env = StackEnv(6, 1, seed=4)
    env.reset()
    stacker = ScriptedStacker(env)
    rows = torch.arange(env.num_envs)
    taken, alive = torch.zeros(6, dtype=torch.bool), torch.ones(6, dtype=torch.bool)
    goal, z0, rise = torch.zeros(6, 3), torch.zeros(6), torch.zeros(6)
    for _ in range(120):
        st = env._read_state()
        kin = env.kinematics(st["q"], jacobian=True)
        start = ~taken & (stacker.phase == ScriptedStacker.LIFT)
        goal = torch.where(start[:, None], kin["grip"] + torch.tensor([0.0, 0.0, 0.10]), goal)
        z0 = torch.where(start, st["obj_pos"][rows, env.order[:, 0], 2], z0)
        taken |= start
        action = torch.where(taken[:, None], probe.lift_action(env, st, kin, goal), stacker.act())
        _, _, terminated, truncated, _ = env.step(action)
        alive &= ~(terminated | truncated)
        rise = torch.where(taken & alive, env._read_state()["obj_pos"][rows, env.order[:, 0], 2] - z0, rise)
    assert taken.sum() >= 4, "test set-up: the stacker should close on most cubes within 120 steps"
    assert (rise[taken] > 0.05).all(), rise[taken]


def test_stacker_failures_tells_a_blocked_base_from_a_fallen_tower():
    """tools/stacker_failures.py's classes, on hand-placed states: 0 nothing wrong, 1 the second object stands on
    the tower's base slot, 2 the first object's sub-goal was achieved and it has left its slot."""
    import stacker_failures as tool  # tools/ is on the path (conftest.py)
    env = StackEnv(3, 3, seed=1)
    env.reset()
    env.goal[:] = torch.tensor(GOAL)
    for i in range(3):
        first, second, third = env.order[i].tolist()
        at = {first: (*PARK[0], TABLE_TOP + HALF), second: (*PARK[1], TABLE_TOP + HALF), third: (*PARK[2], TABLE_TOP + HALF)}
        if i == 1:
            at[second] = np.add(GOAL, (0.01, 0.0, 0.0))
        teleport(env, i, at)
    env.ever_placed[2, 0] = True
    blocked, fell = tool.blocked_and_fallen(env)
    assert blocked.tolist() == [False, True, False] and fell.tolist() == [False, False, True]


def test_policy_failures_labels_each_kind_one_step_before_the_time_runs_out():
    """tools/policy_failures.py's labels on hand-placed states at stage 2, read one step before the end: env 0 no
    sub-goal (nothing placed), env 1 its first object placed and the second never lifted (pick missed), env 2 the
    same with the second lifted 8 cm earlier (unfinished), env 3 its first object's sub-goal achieved and the object
    off its slot (tower fell). The second object's start distance is read on the first call. Before any sub-goal,
    env 1's second object is moved 8 cm (pushed, counted) and env 3's 3 cm (not counted); after env 2's first sub-goal
    its second object is moved 20 cm (not counted: the sub-goal had counted); env 1's ends below the table top."""
    import policy_failures as tool  # tools/ is on the path (conftest.py)
    env = StackEnv(4, 3, seed=1, active_objects=2)
    env.reset()
    env.goal[:] = torch.tensor(GOAL)
    for i in range(4):
        first, second, third = env.order[i].tolist()
        base = GOAL if i in (1, 2) else (*PARK[2], TABLE_TOP + HALF)
        teleport(env, i, {first: base, second: (*PARK[1], TABLE_TOP + HALF), third: (*PARK[0], TABLE_TOP + HALF)})
    watch = tool.Watch(4, 3, 2)
    done = torch.zeros(4, dtype=torch.bool)
    watch(env, done)  # the first call: start distances, no label yet
    np.testing.assert_allclose(watch.start_xy.numpy(), np.hypot(*np.subtract(PARK[1], GOAL[:2])), atol=1e-4)
    second = {i: env.order[i, 1].item() for i in range(4)}
    teleport(env, 1, {second[1]: (PARK[1][0] + 0.08, PARK[1][1], TABLE_TOP + HALF)})
    teleport(env, 3, {second[3]: (PARK[1][0], PARK[1][1] + 0.03, TABLE_TOP + HALF)})
    watch(env, done)
    env.ever_placed[1:, 0] = True
    teleport(env, 2, {second[2]: (PARK[1][0] - 0.20, PARK[1][1], TABLE_TOP + HALF)})
    teleport(env, 1, {second[1]: (PARK[1][0] + 0.08, PARK[1][1] + 0.3, HALF)})  # on the floor, below the table top
    watch(env, done)
    # the last pick is read from the step the first sub-goal counted (the third call): envs 1-3, not env 0; the
    # fingers' gap is the two finger joints' sum in MuJoCo's qpos
    assert watch.counted_at.tolist() == [-1, 2, 2, 2] and watch.hand_xy[0].isnan().all()
    gaps = [sum(env.physics.mjdata(i).qpos[int(env._q_adr[k])] for k in (7, 8)) for i in (1, 2, 3)]
    np.testing.assert_allclose(watch.gap[1:, 0].numpy(), gaps, atol=1e-6)
    assert torch.isfinite(watch.hand_xy[1:, 0]).all() and watch.hand_xy[1:, 1:].isnan().all()
    assert (watch.pushed > tool.PUSHED).tolist() == [False, True, False, False]
    np.testing.assert_allclose(watch.pushed[[1, 3]].numpy(), [0.08, 0.03], atol=1e-3)
    watch.rise[2, 1] = 0.08  # by tower position: the second object of the order
    env.t[:] = env.episode_length - 1
    watch(env, done)
    assert [tool.KINDS[k] for k in watch.kind.tolist()] == ["nothing placed", "pick missed", "unfinished", "tower fell"]
    assert watch.off_table.tolist() == [False, True, False, False]
    assert watch.in_slot[:, 0].tolist() == [False, True, True, False]  # read from the objects' positions
    assert watch.sub_goal[:, 0].tolist() == [False, True, True, True] and not watch.sub_goal[:, 1:].any()


def test_pace_floor_drive_model_matches_a_fine_integration():
    """tools/pace_floor.py's closed form of the fastest rest-to-rest joint move, against integrating the
    first-order drive in 1/6000 s steps: same stop time (to the control step) and distance (within 0.5 %)."""
    import pace_floor as tool  # tools/ is on the path (conftest.py)
    steps, reach = tool.drive_table(max_steps=30)
    h, sub = tool.CONTROL_DT / 100, 100
    for n in (1, 3, 8, 20):
        q = u = peak = 0.0
        taken = 0
        for sign in (1.0, -1.0):
            while True:
                for _ in range(sub):
                    u += sign * tool.TARGET_RATE * h
                    q += (u - q) / tool.DRIVE_LAG * h
                    peak = max(peak, q)  # where the joint stops (it moves back after, as the target does)
                taken += 1
                if (sign > 0 and taken >= n) or (sign < 0 and u <= q):
                    break
        i = int(np.searchsorted(steps, taken))
        assert steps[i] == taken, (n, taken, steps[: i + 2])
        assert abs(reach[i] - peak) <= 5e-3 * peak, (n, reach[i], peak)
    # a move lasts as long as its slowest joint; no move costs nothing
    dq = np.zeros((3, 7))
    dq[1, 2], dq[2, 2], dq[2, 5] = 0.2, 0.2, -1.0
    assert tool.joint_move_steps(dq, (steps, reach)).tolist() == [0, steps[np.searchsorted(reach, 0.2)],
                                                                   steps[np.searchsorted(reach, 1.0)]]


def test_pace_floor_inverse_kinematics_and_push_table():
    """tools/pace_floor.py: the inverse kinematics puts the grip within 1 mm of a reachable point with the hand
    pointing down; a rest-to-rest move is priced by the cheapest push, with a cruise where pushes fall short."""
    import pace_floor as tool  # tools/ is on the path (conftest.py)
    env = StackEnv(2, 3, seed=0)
    env.reset()
    goal = torch.tensor([[0.5, 0.1, 0.25], [0.6, -0.2, 0.19]])
    q, err = tool.inverse_kinematics(env, goal)
    assert (err < 1e-3).all(), err
    kin = env.kinematics(torch.cat((q, torch.zeros(2, 2)), 1), jacobian=True)
    assert (stack_env.pointing_down_error(kin["hand_rot"]) < 1e-2).all()
    table = {"push_steps": np.array([1, 2]), "push_distance": np.array([0.01, 0.04]),
             "push_speed": np.array([0.6, 1.2]), "brake_steps": np.array([1, 2]),
             "brake_distance": np.array([0.005, 0.02])}
    # 0.012 m: the 1-step push and its braking reach 0.015 (2 steps); 0.05 m: the 2-step push reaches 0.06
    # (4 steps); 0.09 m: 4 steps plus 0.03 m at 1.2 m/s (1.5 steps), against 2 + 0.075 m at 0.6 m/s.
    got = tool.move_steps(np.array([0.0, 0.012, 0.05, 0.09]), table)
    assert np.allclose(got, [0.0, 2.0, 4.0, 5.5]), got


def test_pace_floor_clears_a_cube_standing_on_the_first_slot():
    """tools/pace_floor.py with the base cleared: a cube whose footprint overlaps the first slot's is picked and
    slid by the shortest one-axis move that ends the overlap; where none overlaps the floor is unchanged."""
    import pace_floor as tool  # tools/ is on the path (conftest.py)
    env = StackEnv(3, 3, seed=0, active_objects=3)
    env.reset()
    pos = env._read_state()["obj_pos"]
    second = pos[0, env.order[0, 1]]  # env 0: the tower's second cube stands 2 cm / 1 cm off the goal
    env.goal[0, :2] = second[:2] - torch.tensor([0.02, -0.01])
    env.goal[1, :2] = pos[1, env.order[1, 0], :2]  # env 1: the goal under the tower's own first cube
    env.goal[2, :2] = pos[2, env.order[2, 2], :2] + torch.tensor([0.0, 0.0605])  # env 2: just clear
    blocked, (pick, place) = tool.clearing_points(env, 3)
    assert blocked.tolist() == [True, False, False]
    assert torch.allclose(pick[0, :2], second[:2]) and torch.isclose(pick[0, 2], second[2] + tool.GRASP_ABOVE)
    slide = place[0] - pick[0]
    assert torch.allclose(slide, torch.tensor([2 * env._h - 0.02, 0.0, 0.0]), atol=1e-6), slide  # x: farther out
    first = tool.way_points(env, 3)[0]
    assert torch.equal(pick[1:], first[1:]) and torch.equal(place[1:], first[1:])
    plain, _ = tool.joint_floors(env, 3)
    cleared, _ = tool.joint_floors(env, 3, clear_base=True)
    assert cleared[0] >= plain[0] + tool.CLOSE_STEPS + tool.OPEN_STEPS + 1 and np.array_equal(cleared[1:], plain[1:])


def test_pace_floor_tetromino_way_points_meet_the_release_rule():
    """tools/pace_floor.py's tetromino way points: the grip where the stacker's pads close on each piece, and the
    last piece's point one at which the environment's own success rule counts the tower (and not twice as far)."""
    import pace_floor as tool  # tools/ is on the path (conftest.py)
    env = StackEnv(8, 3, seed=3, shape="tetrominoes", active_objects=3)
    env.reset()
    points = tool.way_points(env, 3)
    st = env._read_state()
    ordered = st["obj_pos"].gather(1, env.order[..., None].expand(-1, -1, 3))
    offset = ScriptedStacker(env).grasp_offset[env.order]  # the pieces lie at yaw 0 as reset
    up = torch.tensor([0.0, 0.0, tool.GRASP_ABOVE])
    for k in range(3):
        assert torch.allclose(points[2 * k], ordered[:, k] + offset[:, k] + up, atol=1e-6)
    slots = env._slots()
    last = points[5] - offset[:, 2] - up  # where the last piece's centroid is when it counts
    tower = torch.stack((slots[:, 0], slots[:, 1], last), 1)
    assert env._tetrominoes_in_place(tower).all()
    farther = tower.clone()
    farther[:, 2, :2] = slots[:, 2, :2] + 2 * (last[:, :2] - slots[:, 2, :2])
    assert not env._tetrominoes_in_place(farther)[:, 2].any()
    assert torch.allclose((last[:, :2] - env.goal[:, :2]).norm(dim=1), torch.full((8,), stack_env.SUCCESS_TOL))


def test_the_compiled_environment_steps_as_the_eager_one():
    """StackEnv(compile=True) runs the same per-step torch code through torch.compile: driven by the scripted
    stacker's actions (reaches, pinches, lifts, successes, resets), the two give the same episodes."""
    kw = dict(episode_length=60, active_objects=1, grasp_scale=5.0, reward_scales={"grip": 5.0})
    eager, compiled = StackEnv(32, 3, seed=4, **kw), StackEnv(32, 3, seed=4, compile=True, **kw)
    obs_e, _ = eager.reset()
    obs_c, _ = compiled.reset()
    stacker = ScriptedStacker(eager)
    terms = {k: 0.0 for k in eager.reward_scales}
    worst, successes = (obs_e - obs_c).abs().max().item(), 0
    for _ in range(150):
        a = stacker.act()
        obs_e, r_e, term_e, trunc_e, info_e = eager.step(a)
        obs_c, r_c, term_c, trunc_c, info_c = compiled.step(a)
        assert torch.equal(term_e, term_c) and torch.equal(trunc_e, trunc_c)
        worst = max(worst, (obs_e - obs_c).abs().max().item(), (r_e - r_c).abs().max().item())
        for k, v in info_e["reward_terms"].items():
            terms[k] += v.abs().sum().item()
            assert torch.allclose(v, info_c["reward_terms"][k], atol=1e-4), k
        successes += int(term_e.sum())
        stacker.reset(term_e | trunc_e)
    assert worst < 1e-3
    assert successes >= 5 and terms["grip"] > 0 and terms["grasp"] > 0  # the terms that matter were exercised
