"""The batched stacking environment of "Achieving Goals using Reward Shaping and Curriculum Learning".

A Franka Panda stacks objects (6 cm cubes, or L/T/I tetrominoes) into a tower at a goal on a table. Read top to
bottom: 1. the paper's and the release's numbers (docs/reference.md); 2. build_model(), the MuJoCo model from
franka_scene.xml; 3. the physics seam (CpuPhysics here, WarpPhysics in warp_backend.py); 4. StackEnv: resets,
observation, the shaped reward (one function), success, curriculum mechanics. Everything per environment is a
torch op on the backend's device (no Python loop over environments in `step`). The scripted stacker and the
command line `python stack_env.py demo|bench` live beside it, in tools/stacker.py.
"""

from __future__ import annotations

import math
import os
import sys
import types
import typing
from pathlib import Path
from typing import Literal, Protocol

os.environ.setdefault("MUJOCO_GL", "egl")  # headless offscreen rendering; "osmesa" also works

import gymnasium as gym
import mujoco
import numpy as np
import torch

def installed_file(name: str) -> Path:
    """A file of the project beside this module (a checkout, an editable install), else where a wheel put it as
    data files (<prefix>/share/achieving-goals-cl/: the scene, and the tools that the command lines run)."""
    import site
    import sysconfig

    here = Path(__file__).parent / name
    prefixes = [sysconfig.get_path("data"), sys.prefix, getattr(site, "USER_BASE", None) or ""]
    candidates = [here] + [Path(q) / "share" / "achieving-goals-cl" / name for q in prefixes if q]
    return next((p for p in candidates if p.exists()), here)


SCENE_XML = installed_file("franka_scene.xml")

# === 1. Numbers from the paper and the release (docs/reference.md) ==================================================
CONTROL_DT = 1.0 / 60.0  # 60 Hz control (docs/reference.md "Scene, physics")
ACTION_SCALE = 7.5  # joint targets += speed_scale * dt * action * 7.5
SPEED_SCALES = (1.0,) * 7 + (0.1, 0.1)  # arm, fingers
Q_HOME = (0.1, 0.348, -0.103, -1.95, 0.0, 2.26, 0.785398, 0.024, 0.024)
TABLE_TOP, CUBE_SIZE = 0.15, 0.06
GRID_X, GRID_Y = (0.35, 0.75), (-0.3, 0.3)  # 5 x 5 grid of initial object cells (paper, Methods)
GOAL_X, GOAL_Y = (0.35, 0.75), (-0.3, 0.3)  # goal uniform over the table region
SINGLE_OBJECT_GOAL_ZMAX = 0.45  # release: with one active object the goal may be in the air
RELEASE_HEIGHT = 0.193  # release: goals (the first slot) and spawned objects at this z; a resting cube's is 0.18
SUCCESS_TOL = 0.03  # per axis (docs/reference.md "success of an object")
TOUCH_TABLE_MARGIN = 0.08  # release: penalty when finger midpoint z <= table top + 0.08
GRASP_TOL = 0.03  # grasp indicator: hand within 0.03 per axis of the current object
# released_rule "above" (beyond the paper): a finger midpoint this far (m) over an object's centre has let it go (the
# pads' lower edge, 5.4 cm below the midpoint, 6 mm over a cube's top; the same height as --sub-goal-clear 0.09)
RELEASED_CLEARANCE = 0.09
# observe_current="state" (beyond the paper) appends the current object's 13 values, object - hand and slot - object
CURRENT_STATE_DIM = 13 + 3 + 3
GRIP_TOL = 0.004  # grip term: finger gap within 4 mm of the object's width ...
GRIP_RADIUS = 0.02  # ... and the pads' centre within 2 cm of the object's centre (docs/cpu_learning.md: pinches that hold)
ARRIVE_RADIUS = 0.1  # m: the arrive term charges the current object's speed this near its slot (beyond the paper)
PLACED_CLEARANCE = 0.09  # start_placed: objects left on the table sit at least this far (m, xy) from the goal
# start_near_goal: the second object's cell lies within this distance (m, xy) of the goal, where the learned 2-cube
# policy fails most (docs/cpu_learning.md: success 0.64 within 10 cm, 0.79 at 10-20 cm, 0.92-0.96 beyond)
NEAR_GOAL_RADIUS = 0.2
GRASP_DROP = 0.04  # release (Tetris task): the grasp test uses the finger midpoint lowered by 4 cm
TETROMINO_UNIT = CUBE_SIZE / 4 ** (1 / 3)  # 4 unit cubes with the volume of one 6 cm cube
TETROMINO_STEP = 0.01  # tetromino success: each piece higher than the one before by > 0.01 m
# Unit-cube cells (x, y) of each piece lying flat; their centre of mass is the body origin.
TETROMINOES = {"L": ((-1, 0), (0, 0), (1, 0), (1, 1)), "T": ((-1, 0), (0, 0), (1, 0), (0, 1)),
               "I": ((-1.5, 0), (-0.5, 0), (0.5, 0), (1.5, 0))}
TETROMINO_ORDER = ("L", "T", "I")

# Reward lambdas (paper, Table "Reward function set"); grasp from "Increasing complexity".
REWARD_SCALES = {
    "goal_achieved": 150.0,
    "sub_goal_bonus": 150.0,
    "objects_on_target": 1.0,
    "box_to_goal": 5.0,
    "ee_to_box": 5.0,
    "action_penalty": 0.01,
    "touching_table": 5.0,
    "orientation": 0.1,
    "grasp": 0.0,
    "grip": 0.0,
    "released": 0.0,  # the release's achieved_and_released (written there, not used): placed and let go
    "let_go": 0.0,  # beyond the paper: the hand opened after a sub-goal (docs/cpu_learning.md, "Stage 2")
    "disturb": 0.0,  # beyond the paper: how fast the other active objects slide (docs/cpu_learning.md, "Stage 2")
    "arrive": 0.0,  # beyond the paper: how fast the current object moves near its slot ("Set down or passed through")
}

# Terms defined by the current object of the gated reward (the absolute reward has none): refused with the absolute one.
GATED_ONLY_TERMS = ("let_go", "disturb", "arrive")

# --dense-terms progress (beyond the paper): these terms are paid as potential-based shaping, gamma * phi(s') - phi(s)
# with phi the term's value (Ng et al. 1999: the optimal policy of the rest of the reward is unchanged), so that the
# switch of the current object at a sub-goal costs its drop once instead of every step after it.
PROGRESS_TERMS = ("box_to_goal", "ee_to_box", "grasp", "grip", "let_go")
# The events, paid once on the step they happen, have no level to take the progress of.
EVENT_TERMS = ("goal_achieved", "sub_goal_bonus")


def progress_terms_problem(names) -> str | None:
    """Why a set of terms cannot be paid as progress, or None (StackEnv and the trainer's --progress-terms)."""
    names = tuple(names)
    if not names:
        return "name at least one term (none paid as progress is --dense-terms level)"
    for name in names:
        if name not in REWARD_SCALES:
            return f"{name} is not a reward term; use names from {', '.join(REWARD_SCALES)}"
        if name in EVENT_TERMS:
            return f"{name} is paid once, on the step it happens; it has no level to pay the progress of"
    if len(set(names)) < len(names):
        return f"{', '.join(names)} names a term twice"
    return None

ARM_JOINTS = tuple(f"joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("finger_joint1", "finger_joint2")
ROBOT_JOINTS = ARM_JOINTS + FINGER_JOINTS
OBJECT_COLORS = ((0.85, 0.15, 0.15, 1), (0.15, 0.7, 0.2, 1), (0.2, 0.35, 0.9, 1), (0.95, 0.75, 0.1, 1),
                 (0.7, 0.2, 0.8, 1), (0.1, 0.75, 0.8, 1))
MAX_OBJECTS = 6
SHAPES = ("cubes", "tetrominoes")


def _check_choice(name, value, allowed):
    if value not in allowed:
        raise ValueError(f"{name}={value!r} is not allowed; choose one of {list(allowed)}")


def reward_scale_problem(name: str, value: float) -> str | None:
    """Why a lambda set by term name is not allowed, or None (StackEnv and the trainer's --reward-scales)."""
    if name not in REWARD_SCALES:
        return f"{name} is not a reward term; use one of {', '.join(REWARD_SCALES)}"
    if not (math.isfinite(value) and value >= 0):
        return "must be finite and >= 0"
    return None


# The sub-goal rules beyond the paper (gated reward only): what each allows (StackEnv and the trainer's flags).
SUB_GOAL_RULES = {"sub_goal_speed": (lambda v: 0 < v < math.inf, "a speed > 0 (m/s)"),
                  "sub_goal_clear": (lambda v: 0 < v <= 0.5, "a height > 0 and <= 0.5 (m)")}


# === 2. The model ===================================================================================================
def tetromino_of(i: int) -> str:
    """The tetromino that object i is (the scene's pieces repeat L, T, I)."""
    return TETROMINO_ORDER[i % len(TETROMINO_ORDER)]


def object_half_height(shape: str) -> float:
    return CUBE_SIZE / 2 if shape == "cubes" else TETROMINO_UNIT / 2


def build_model(num_objects: int = 3, shape: str = "cubes") -> mujoco.MjModel:
    """franka_scene.xml with its three cubes replaced by `num_objects` objects of `shape` (same classes, colours
    in order), built with mujoco.MjSpec: every variant comes from the one scene file."""
    if not isinstance(num_objects, (int, np.integer)) or not 1 <= num_objects <= MAX_OBJECTS:
        raise ValueError(f"num_objects={num_objects!r} is not allowed; use an integer from 1 to {MAX_OBJECTS}")
    _check_choice("shape", shape, SHAPES)
    spec = mujoco.MjSpec.from_file(str(SCENE_XML))
    for i in range(3):
        spec.delete(spec.body(f"object{i}"))
    object_class = spec.find_default("object")
    h = object_half_height(shape)
    for i in range(num_objects):
        cx = GRID_X[0] + 0.1 * (i % 5)
        body = spec.worldbody.add_body(name=f"object{i}", pos=[cx, -0.3 + 0.15 * (i // 5), TABLE_TOP + h])
        body.add_freejoint(name=f"object{i}")
        if shape == "cubes":
            body.add_geom(name=f"object{i}", default=object_class, type=mujoco.mjtGeom.mjGEOM_BOX,
                          size=[h, h, h], rgba=OBJECT_COLORS[i])
        else:
            piece = tetromino_of(i)
            for j, (u, v) in enumerate(TETROMINOES[piece]):
                cu, cv = np.mean(TETROMINOES[piece], axis=0)  # body origin at the centroid
                body.add_geom(name=f"object{i}_{j}", default=object_class, type=mujoco.mjtGeom.mjGEOM_BOX,
                              size=[h, h, h], pos=[(u - cu) * 2 * h, (v - cv) * 2 * h, 0], rgba=OBJECT_COLORS[i])
    spec.delete(spec.key("home"))  # its qpos was written for three cubes
    # Arena per MjData: ~20x what random flailing with these objects used (CpuPhysics keeps one per env).
    spec.memory = (512 + 256 * num_objects if shape == "cubes" else 1024 * num_objects) * 1024
    return spec.compile()


# === 3. The physics seam ============================================================================================
# Everything backend-specific sits behind Physics; CpuPhysics below and WarpPhysics (warp_backend.py) implement it
# (a test checks both). State is float32 torch on `device`.
ENV_BYTES = 250_000  # memory of one CPU environment (MuJoCo's data and the env's tensors), measured at 512 envs
MAX_QVEL = 1e3  # a joint or object faster than this (rad/s or m/s) has diverged (the Panda tops out ~2.6 rad/s)
STATE_FIELDS = ("time", "qpos", "qvel", "ctrl", "qacc_warmstart")  # all the next step depends on (warm start too)


class Physics(Protocol):
    """What StackEnv needs from a physics backend; each member's meaning: docs/interface.md, "The physics seam"."""

    model: mujoco.MjModel
    num_envs: int
    substeps: int
    device: torch.device
    qpos: torch.Tensor  # [N, nq], current after step() and reset()
    qvel: torch.Tensor  # [N, nv]

    def reset(self, env_ids: torch.Tensor, qpos: torch.Tensor, qvel: torch.Tensor, ctrl: torch.Tensor) -> None: ...
    def step(self, ctrl: torch.Tensor) -> torch.Tensor: ...  # hold ctrl [N, nu] for the substeps; [N] True: diverged
    def raw_step(self, nstep: int, ctrl: torch.Tensor | None = None) -> None: ...  # bare steps: the bench's reference
    def synchronize(self) -> None: ...  # wait for queued device work (before reading a clock)
    def state_dict(self) -> dict: ...  # STATE_FIELDS as CPU tensors
    def load_state_dict(self, state: dict) -> None: ...
    def mjdata(self, env_id: int) -> mujoco.MjData: ...  # one env's MjData, positions current, for rendering


class CpuPhysics:
    """C MuJoCo, `num_envs` copies of one model stepped on a persistent thread pool (mujoco.batch)."""

    def __init__(self, model: mujoco.MjModel, num_envs: int, substeps: int, nthread: int = 0):
        from mujoco import batch as mj_batch  # noqa: PLC0415

        self.model, self.num_envs, self.substeps = model, num_envs, substeps
        self.device = torch.device("cpu")
        sleep = bool(model.opt.enableflags & mujoco.mjtEnableBit.mjENBL_SLEEP)  # needs one MjData per sim
        self.batch = b = mj_batch.Batch(model, num_envs, nthread or (os.cpu_count() or 1), persistent=sleep)
        self._qpos, self._qvel, self._ctrl = b.bind("qpos"), b.bind("qvel"), b.bind("ctrl")
        b.reset()
        self._refresh()

    def _refresh(self):
        # One float32 copy of the state per step; the float64 rows stay MuJoCo's. The sims' warning counters are the
        # baseline the next step compares against.
        self.qpos = torch.from_numpy(self._qpos.astype(np.float32))
        self.qvel = torch.from_numpy(self._qvel.astype(np.float32))
        self._warnings = self.batch.warning[..., 1].sum(1)

    def reset(self, env_ids: torch.Tensor, qpos: torch.Tensor, qvel: torch.Tensor, ctrl: torch.Tensor) -> None:
        ids = env_ids.cpu().numpy()
        self.batch.reset(ids, stage=mujoco.mjtStage.mjSTAGE_NONE)
        self._qpos[ids] = qpos.cpu().numpy()
        self._qvel[ids] = qvel.cpu().numpy()
        self._ctrl[ids] = ctrl.cpu().numpy()
        self._refresh()

    def step(self, ctrl: torch.Tensor) -> torch.Tensor:
        self._ctrl[:] = ctrl.cpu().numpy()
        # MuJoCo 4.1 can crash stepping a state that holds NaN or inf (Batch.step does). A state written from
        # outside is checked here (one that holds one is parked at the rest pose and flagged); within the call,
        # rollout stops a sim as soon as its warning counters rise (a diverging step warns; normal steps do not),
        # flagged too. A row's sum is NaN or inf when any of its entries is: one pass over each row.
        failed = ~np.isfinite(self._qpos.sum(1) + self._qvel.sum(1))
        if failed.any():
            self.batch.reset(np.flatnonzero(failed), stage=mujoco.mjtStage.mjSTAGE_NONE)
            self._refresh()
        warnings = self._warnings
        try:
            self.batch.rollout(self.substeps, record=())  # bare steps: the environment computes poses from qpos
        except mujoco.batch.SimulationError as e:  # those sims kept their state; flag them
            failed[np.asarray(e.ids)] = True
        self._refresh()
        failed |= self._warnings != warnings
        # The scene disables MuJoCo's own auto-reset, so a diverged env keeps its state and shows here. One
        # comparison catches NaN (compares false) and absurd speeds alike; a position row's sum, NaN and inf.
        failed |= ~((np.abs(self.qvel.numpy()).max(1) <= MAX_QVEL) & np.isfinite(self.qpos.numpy().sum(1)))
        return torch.from_numpy(failed)

    def raw_step(self, nstep: int, ctrl: torch.Tensor | None = None) -> None:
        """Bare physics stepping (holding `ctrl`), nothing else: the benchmark's reference rate."""
        if ctrl is not None:
            self._ctrl[:] = ctrl.numpy()
        self.batch.step(nstep=nstep)

    def synchronize(self) -> None:
        pass  # mujoco.batch returns when the step is done

    def state_dict(self) -> dict:
        """Taking the state wakes every body, as loading one does: which bodies sleep is MuJoCo bookkeeping outside
        the state that a batch cannot be given, so the run that saved and one resumed from it step alike."""
        state = {f: torch.from_numpy(self.batch.bind(f).copy()) for f in STATE_FIELDS}
        self.load_state_dict(state)
        return state

    def load_state_dict(self, state: dict) -> None:
        self.batch.reset(stage=mujoco.mjtStage.mjSTAGE_NONE)  # every body awake, its sleep countdown restarted
        for f in STATE_FIELDS:
            self.batch.bind(f)[:] = state[f].numpy()
        self._refresh()

    def mjdata(self, env_id: int) -> mujoco.MjData:
        d = self.batch.get_data(env_id)  # its state; the derived fields follow from mj_forward
        mujoco.mj_forward(self.model, d)
        return d


def make_physics(backend: str, model, num_envs: int, substeps: int, nthread: int, device: str):
    if backend == "cpu":
        if device != "cpu":
            raise ValueError(f"device={device!r} is not allowed with backend='cpu'; use device='cpu' "
                             "(or backend='warp' for a GPU)")
        return CpuPhysics(model, num_envs, substeps, nthread)
    from warp_backend import WarpPhysics  # noqa: PLC0415  (optional dependency: pip install -e .[warp])

    return WarpPhysics(model, num_envs, substeps, device=device, max_qvel=MAX_QVEL, state_fields=STATE_FIELDS)


# === Quaternion helpers (MuJoCo's (w, x, y, z)) and the Panda's kinematics, batched over leading dimensions =======
def quat_rotate(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    w, xyz = q[..., :1], q[..., 1:]
    t = 2.0 * torch.linalg.cross(xyz, v, dim=-1)
    return v + w * t + torch.linalg.cross(xyz, t, dim=-1)


def pointing_down_error(R: torch.Tensor) -> torch.Tensor:
    """The release's orientation error of the hand, L1 of the vector part of q_down * conj(q), where
    q_down = (0, 1, 0, 0) is 180 degrees about x (link7 pointing straight down) and q = (w, x, y, z) is
    the hand's orientation. That vector part is (w, z, -y) up to sign, so the L1 is |w| + |y| + |z|,
    read here from the rotation matrix's diagonal (4 w^2 = 1 + r00 + r11 + r22, and so on)."""
    r00, r11, r22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    squares = torch.stack((1 + r00 + r11 + r22, 1 - r00 + r11 - r22, 1 - r00 - r11 + r22), -1)
    return 0.5 * squares.clamp(min=0).sqrt().sum(-1)


def mat_to_quat(R: torch.Tensor) -> torch.Tensor:
    """Rotation matrices [..., 3, 3] -> unit quaternions (w, x, y, z) with w >= 0 (Shepperd's method)."""
    r = R.flatten(-2)
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = r.unbind(-1)
    t = torch.stack((1 + r00 + r11 + r22, 1 + r00 - r11 - r22, 1 - r00 + r11 - r22, 1 - r00 - r11 + r22), -1)
    candidates = torch.stack((  # row k: 4 * q_k * q, the best conditioned for the largest t_k
        torch.stack((t[..., 0], r21 - r12, r02 - r20, r10 - r01), -1),
        torch.stack((r21 - r12, t[..., 1], r10 + r01, r02 + r20), -1),
        torch.stack((r02 - r20, r10 + r01, t[..., 2], r21 + r12), -1),
        torch.stack((r10 - r01, r02 + r20, r21 + r12, t[..., 3]), -1)), -2)
    k = t.argmax(-1, keepdim=True)
    q = candidates.gather(-2, k[..., None].expand(*k.shape, 4)).squeeze(-2)
    q = q / q.norm(dim=-1, keepdim=True)
    return q * torch.where(q[..., :1] < 0, -1.0, 1.0)


def _matmul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """a @ b for a small constant b; compiled, as products and sums that fuse with the ops around them (a matmul
    would be a library call of its own, 10 us each at 256 envs)."""
    return (a[..., :, :, None] * b).sum(-2) if torch.compiler.is_compiling() else a @ b


class PandaKinematics:
    """Forward kinematics of the Panda in torch, from the MjModel's body frames: hand (link7) pose, finger
    midpoint, grip point (the pads' centre) and its Jacobian. Reading poses from qpos with this lets the physics
    step bare (a forward pass per control step would cost 20 % of the physics)."""

    def __init__(self, model: mujoco.MjModel, device):
        f = lambda a: torch.tensor(np.asarray(a), dtype=torch.float32, device=device)  # noqa: E731
        bodies, rot = [f"link{i}" for i in range(8)] + ["hand"], np.zeros((9, 9))
        for r, b in zip(rot, bodies):
            mujoco.mju_quat2Mat(r, model.body(b).quat)
        frames = torch.zeros(9, 4, 4, device=device)  # homogeneous body frames: base (link0), link1..7, hand
        frames[:, 3, 3] = 1
        frames[:, :3, :3] = f(rot.reshape(9, 3, 3))
        frames[:, :3, 3] = f([model.body(b).pos for b in bodies])
        self.first, self.links, self.hand = (frames[0] @ frames[1])[:3], frames[2:8], frames[8]  # first: base, link1
        self.finger_base = f(model.body("left_finger").pos)  # both fingers' origins, in the hand frame
        grip = f(model.body("left_finger").pos + model.geom("left_pad").pos * [0, 0, 1])
        self.grip_offset = torch.cat((grip, grip.new_ones(1)))[:, None]

    def __call__(self, q: torch.Tensor, jacobian: bool = False) -> dict:
        """q [N, 9] (7 arm joints, 2 fingers) -> positions [N, 3], link7 rotation [N, 3, 3], and with
        `jacobian` the hand rotation and the grip point's Jacobian [N, 6, 7]."""
        # Poses as the top 3 rows of 4 x 4 frames. A frame times a constant one is one plain matrix product; the
        # joint's turn about z mixes two columns. (Batched 4 x 4 products, bmm, cost 5-8x as much at 256 envs.)
        c, s = torch.cos(q[:, :7, None]), torch.sin(q[:, :7, None])
        M, frames = self.first.expand(q.shape[0], 3, 4), []
        for k in range(7):
            if k:
                M = _matmul(T, self.links[k - 1])  # the body frame, then its joint
            x, y = M[..., 0], M[..., 1]
            T = torch.stack((c[:, k] * x + s[:, k] * y, c[:, k] * y - s[:, k] * x, M[..., 2], M[..., 3]), -1)
            frames.append(T)  # joint k's axis is this frame's z, through its origin
        out = {"link7_pos": T[..., 3], "link7_rot": T[..., :3]}
        hand = _matmul(T, self.hand)
        # Fingers slide along the hand's y, the right one mirrored (rotated 180 degrees about z).
        mid = self.finger_base + torch.stack((0 * q[:, 7], 0.5 * (q[:, 7] - q[:, 8]), 0 * q[:, 7]), -1)
        out["finger_mid"] = hand[..., 3] + (hand[..., :3] * mid[:, None, :]).sum(-1)
        out["grip"] = _matmul(hand, self.grip_offset)[..., 0]
        if jacobian:
            F = torch.stack(frames, 1)  # [N, 7, 3, 4]
            z, o = F[..., 2].transpose(1, 2), F[..., 3].transpose(1, 2)  # [N, 3, 7]
            out["jac"] = torch.cat((torch.linalg.cross(z, out["grip"][:, :, None] - o, dim=1), z), 1)
            out["hand_rot"] = hand[..., :3]
        return out


# === 4. The environment =============================================================================================
def _reader(adr: torch.Tensor):
    """x[:, adr] for [N, n] state rows; a slice (no gather) when the addresses are consecutive."""
    flat = adr.flatten()
    if len(flat) > 1 and bool((flat.diff() == 1).all()):
        start, end = int(flat[0]), int(flat[-1]) + 1
        return lambda x: x[:, start:end].reshape(x.shape[0], *adr.shape)
    return lambda x: x[:, adr]


def _pad_columns(x: torch.Tensor, n: int) -> torch.Tensor:
    """x [N, k <= n] with zero columns appended up to n (a saved state from before the last reward terms existed)."""
    return torch.cat((x, x.new_zeros(len(x), n - x.shape[1])), 1)


class StackEnv:
    """`num_envs` stacking scenes with the gymnasium vector-env conventions and same-step autoreset
    (docs/interface.md: the interface, and each option). reward_mode, stop_on, pad_inactive and order are the
    curriculum mechanics of the paper's Table 3; set_active_objects(S) sets the stage. Where the release and the
    paper differ, the release is the default (heights, current_object, obs_clip; docs/reference.md)."""

    def __init__(self, num_envs: int, num_objects: int = 3, seed: int = 0, *,
                 shape: Literal["cubes", "tetrominoes"] = "cubes", random_orientation: bool = False,
                 episode_length: int = 150, reward_mode: Literal["gated", "absolute"] = "gated",
                 stop_on: Literal["active", "all"] = "active", pad_inactive: bool = False,
                 order: Literal["permute", "fixed"] = "permute", grasp_scale: float | None = None,
                 distance: Literal["l1", "l2sq"] = "l1", start_noise: Literal["release", "paper"] = "release",
                 joint_penalty: Literal["midrange", "initial"] = "midrange", air_goal_single: bool = True,
                 table_threshold: Literal["release", "paper"] = "release",
                 orientation_ref: Literal["down", "initial"] = "down",
                 substeps: int = 4, backend: Literal["cpu", "warp"] = "cpu", device: str = "cpu",
                 nthread: int = 0, active_objects: int | None = None, reward_scales: dict | None = None,
                 heights: Literal["release", "resting"] = "release",
                 current_object: Literal["release", "first_pending"] = "release", obs_clip: float | None = 5.0,
                 compile: bool = False, start_snapshots: float = 0.0, start_placed: float = 0.0,
                 relax_snapshot_grip: bool = False, open_snapshot_hand: float = 0.0,
                 start_snapshots_of: Literal["all", "failed"] = "all",
                 start_snapshots_at: Literal["sub-goal", "placed"] = "sub-goal",
                 dense_terms: Literal["level", "progress"] = "level", gamma: float = 0.99,
                 observe_current: Literal["index", "state"] = "index", sub_goal_speed: float | None = None,
                 sub_goal_clear: float | None = None, let_go_held: bool = False, start_near_goal: float = 0.0,
                 hold_last_sub_goal: bool = False, released_rule: Literal["release", "above"] = "release",
                 progress_terms: tuple[str, ...] = PROGRESS_TERMS, slot_rise_max: float | None = None):
        for name, value, least in (("num_envs", num_envs, 1), ("episode_length", episode_length, 1),
                                   ("substeps", substeps, 1), ("nthread", nthread, 0)):  # nthread 0: all cores
            if not isinstance(value, (int, np.integer)) or value < least:
                raise ValueError(f"{name}={value!r} is not allowed; use an integer >= {least}")
        for name, value in (("start_snapshots", start_snapshots), ("start_placed", start_placed),
                            ("start_near_goal", start_near_goal)):
            if not (isinstance(value, (int, float)) and 0.0 <= value < 1.0):
                raise ValueError(f"{name}={value!r} is not allowed; use a fraction >= 0 and < 1")
        if not (isinstance(open_snapshot_hand, (int, float)) and 0.0 <= open_snapshot_hand <= 1.0):
            raise ValueError(f"open_snapshot_hand={open_snapshot_hand!r} is not allowed; use a fraction from 0 to 1")
        for name, value in (("let_go_held", let_go_held), ("hold_last_sub_goal", hold_last_sub_goal)):
            if value and sub_goal_speed is None and sub_goal_clear is None:
                raise ValueError(f"{name}=True is not allowed without sub_goal_speed or sub_goal_clear (without a "
                                 "sub-goal rule no sub-goal is held back)")
        if start_snapshots_of not in ("all", "failed"):
            raise ValueError(f"start_snapshots_of={start_snapshots_of!r} is not allowed; use 'all' or 'failed'")
        if start_snapshots_at not in ("sub-goal", "placed"):
            raise ValueError(f"start_snapshots_at={start_snapshots_at!r} is not allowed; use 'sub-goal' or 'placed'")
        if start_snapshots + start_placed >= 1.0:
            raise ValueError(f"start_snapshots={start_snapshots!r} and start_placed={start_placed!r} are not allowed "
                             "together; their sum must stay below 1 (the rest start normally)")
        for name, (allowed, what) in SUB_GOAL_RULES.items():
            value = locals()[name]
            if value is not None and not (isinstance(value, (int, float)) and allowed(value)):
                raise ValueError(f"{name}={value!r} is not allowed; use {what}, or None")
            if value is not None and reward_mode == "absolute":
                raise ValueError(f"{name}={value!r} is not allowed with the absolute reward (it has no sub-goals in "
                                 "order); use the gated reward, or None")
        if (problem := progress_terms_problem(progress_terms)) is not None:
            raise ValueError(f"progress_terms={tuple(progress_terms)!r} is not allowed: {problem}")
        if dense_terms == "level" and tuple(progress_terms) != PROGRESS_TERMS:
            raise ValueError(f"progress_terms={tuple(progress_terms)!r} is not allowed with dense_terms='level' (no "
                             "term is paid as progress); use dense_terms='progress'")
        if not (isinstance(gamma, (int, float)) and 0.0 < gamma <= 1.0):
            raise ValueError(f"gamma={gamma!r} is not allowed; use a discount > 0 and <= 1")
        if slot_rise_max is not None and not (observe_current == "state" and isinstance(slot_rise_max, (int, float))
                                              and 0 < slot_rise_max <= 0.5):
            raise ValueError(f"slot_rise_max={slot_rise_max!r} is not allowed; use a height > 0 and <= 0.5 (m) with "
                             "observe_current='state' (it caps a value that option appends), or None")
        if obs_clip is not None and not (math.isfinite(obs_clip) and obs_clip > 0):
            raise ValueError(f"obs_clip={obs_clip!r} is not allowed; use a finite value > 0, or None (no clip)")
        for name, kind in typing.get_type_hints(StackEnv.__init__).items():  # the choices, from the Literal types
            if typing.get_origin(kind) is Literal and name != "shape":  # build_model checks the shape
                _check_choice(name, locals()[name], typing.get_args(kind))
        self.model = build_model(num_objects, shape)  # validates num_objects and shape
        if grasp_scale is None:
            grasp_scale = 0.0 if shape == "cubes" else 2.0  # paper, "Increasing complexity"
        if not math.isfinite(grasp_scale) or grasp_scale < 0:
            raise ValueError(f"grasp_scale={grasp_scale!r} is not allowed; use a finite value >= 0")
        self.num_envs, self.num_objects, self.shape = int(num_envs), int(num_objects), shape
        self.random_orientation, self.episode_length, self.obs_clip = random_orientation, int(episode_length), obs_clip
        self.reward_mode, self.stop_on, self.pad_inactive, self.order_mode = reward_mode, stop_on, pad_inactive, order
        self.distance, self.start_noise, self.joint_penalty = distance, start_noise, joint_penalty
        self.air_goal_single, self.heights, self.current_object = air_goal_single, heights, current_object
        self.table_threshold, self.orientation_ref = table_threshold, orientation_ref
        self.dense_terms, self.gamma = dense_terms, float(gamma)  # gamma: the progress form's discount (the trainer's)
        self.progress_terms = tuple(progress_terms)  # the terms dense_terms="progress" pays as progress
        self.observe_current = observe_current  # "state": the current object's values appended to the observation
        self.slot_rise_max = slot_rise_max  # ... its slot's height over it read at most this (m) above the tower's base
        self.sub_goal_speed = sub_goal_speed  # a sub-goal counts only with the object this slow (m/s); None: any speed
        self.sub_goal_clear = sub_goal_clear  # ... and with the hand this high above it (m); None: at any height
        self.let_go_held = bool(let_go_held)  # let_go also pays on a placed current object whose sub-goal is held back
        self.hold_last_sub_goal = bool(hold_last_sub_goal)  # ... and the tower's last sub-goal too: success waits for it
        self.released_rule = released_rule  # the released term's "let go": the release's test, or it or the hand above
        self.physics = make_physics(backend, self.model, self.num_envs, substeps, nthread, device)
        self.device = dev = self.physics.device
        self._scales = torch.zeros(len(REWARD_SCALES), device=dev)  # columns of compute_reward
        self._grasp_scale = float(grasp_scale)  # the grasp lambda unless reward_scales names one
        self.set_reward_scales(dict(reward_scales or {}))
        self._rng = torch.Generator(device=dev).manual_seed(seed)
        self._setup_indices()

        K, N = self.num_objects, self.num_envs
        self.obs_dim = (9 + 9 + 3 + 13 * K + 3 + 1 + (4 if random_orientation else 0)
                        + (CURRENT_STATE_DIM if observe_current == "state" else 0))
        self.single_observation_space = gym.spaces.Box(-np.inf, np.inf, (self.obs_dim,), np.float32)
        self.single_action_space = gym.spaces.Box(-1.0, 1.0, (9,), np.float32)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, N)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, N)

        zeros = lambda *s, dtype=torch.float32: torch.zeros(*s, dtype=dtype, device=dev)  # noqa: E731
        self.targets = zeros(N, 9)  # joint position targets, the controller's state
        self.goal = zeros(N, 3)
        self.order = torch.arange(K, device=dev).repeat(N, 1)  # object index at each tower position
        self.ever_placed = zeros(N, K, dtype=torch.bool)  # sub-goal bonus collected, by tower position
        self.in_slot_seen = zeros(N, K, dtype=torch.bool)  # in its slot at some step of this episode, by tower position
        self.q_initial = zeros(N, 9)
        self.t = zeros(N, dtype=torch.long)
        self.set_active_objects(K if active_objects is None else active_objects)  # checks it: 1.5 is refused
        self.active_objects = self._pending_active.clone()
        self._episode_return = zeros(N)
        self._episode_terms = zeros(N, len(self.reward_scales))  # per-term sums, columns as reward_scales
        self._obs = zeros(N, self.obs_dim)
        # dense_terms="progress": each progress term's weighted value on the last step (its potential), and whether
        # the episode has had no step yet (its first step pays 0: the start state's potential is not measured)
        self._progress = torch.tensor([k in self.progress_terms for k in REWARD_SCALES], device=dev)
        self._potential = zeros(N, len(REWARD_SCALES))
        self._fresh = torch.ones(N, dtype=torch.bool, device=dev)
        # Start states (options beyond the paper), at stage S >= 2: a fraction start_snapshots of the resets restarts a
        # state an earlier episode reached on the step it achieved a sub-goal (a ring of the last `cap` such states), a
        # fraction start_placed begins with the first 1 to S - 1 objects of the order resting in their tower slots.
        self.start_snapshots, self.start_placed = float(start_snapshots), float(start_placed)
        # a fraction start_near_goal of the normally drawn starts puts the second object of the order near the goal
        self.start_near_goal = float(start_near_goal)
        self.relax_snapshot_grip = bool(relax_snapshot_grip)  # a restarted state's finger targets at the fingers
        # this fraction of the restarted states begins with the hand let go: the fingers and their targets fully open
        self.open_snapshot_hand = float(open_snapshot_hand)
        # this episode began from a snapshot or with objects placed for it, not normally
        self.from_start_state = zeros(N, dtype=torch.bool)
        cap = max(N, 64)
        m = self.model
        self._snap = {"qpos": zeros(cap, m.nq), "qvel": zeros(cap, m.nv), "targets": zeros(cap, 9),
                      "goal": zeros(cap, 3), "order": zeros(cap, K, dtype=torch.long),
                      "ever_placed": zeros(cap, K, dtype=torch.bool), "in_slot_seen": zeros(cap, K, dtype=torch.bool),
                      "q_initial": zeros(cap, 9),
                      "t": zeros(cap, dtype=torch.long), "active_objects": zeros(cap, dtype=torch.long)}
        self._snap_count, self._snap_next = 0, 0  # how many are stored, where the next goes
        # start_snapshots_of="failed": a state joins the ring only once its episode has ended without success; each env
        # holds the state of its episode's latest sub-goal until then. A restart that fails is not stored again (a state
        # the policy always fails from would otherwise copy itself over the ring).
        self.start_snapshots_of = start_snapshots_of
        # start_snapshots_at="placed": a state is taken on the step an object first rests in its slot in the episode,
        # whether or not its sub-goal counts then (a sub-goal rule may hold it back until the hand has let go), instead
        # of on the step a sub-goal counts: the states of a placed object still in the hand
        self.start_snapshots_at = start_snapshots_at
        self._candidate = {k: zeros(N, *v.shape[1:], dtype=v.dtype) for k, v in self._snap.items()}
        self._has_candidate = zeros(N, dtype=torch.bool)
        # The torch work after each physics step (state read-out, reward, observation) is a few hundred small ops;
        # torch.compile fuses them into a few C++ loops (docs/environment.md, Speed), after a first call of ~20-40 s.
        if compile:
            self._measure, self._observe_now = (torch.compile(f, dynamic=False)
                                                for f in (self._measure, self._observe_now))

    # -- indices into the physics state ---------------------------------------------------------------
    def _setup_indices(self):
        m, dev = self.model, self.device
        self._q_adr = torch.tensor([m.joint(n).qposadr[0] for n in ROBOT_JOINTS], device=dev)
        self._dq_adr = torch.tensor([m.joint(n).dofadr[0] for n in ROBOT_JOINTS], device=dev)
        obj_q = [m.joint(f"object{i}").qposadr[0] for i in range(self.num_objects)]
        obj_v = [m.joint(f"object{i}").dofadr[0] for i in range(self.num_objects)]
        self._obj_q_adr = torch.tensor(obj_q, device=dev)[:, None] + torch.arange(7, device=dev)
        self._obj_v_adr = torch.tensor(obj_v, device=dev)[:, None] + torch.arange(6, device=dev)
        self.kinematics = PandaKinematics(m, dev)
        self._read_q, self._read_dq = _reader(self._q_adr), _reader(self._dq_adr)
        self._read_obj_q, self._read_obj_v = _reader(self._obj_q_adr), _reader(self._obj_v_adr)
        f32 = lambda a: torch.tensor(a, dtype=torch.float32, device=dev)  # noqa: E731
        self.q_low, self.q_high = map(f32, m.jnt_range[[m.joint(n).id for n in ROBOT_JOINTS]].T)
        self.q_home, self._speed = f32(Q_HOME), f32(SPEED_SCALES)
        self._cells = torch.cartesian_prod(*(torch.linspace(*r, 5, device=dev) for r in (GRID_X, GRID_Y)))  # [25, 2]
        self._h = object_half_height(self.shape)
        self._slot_height = 2 * self._h
        self._open_gap = float(self.q_high[7] + self.q_high[8])  # the finger joints' gap fully open
        rest = TABLE_TOP + self._h  # a resting object's centre
        self._goal_z = RELEASE_HEIGHT if self.heights == "release" else rest  # the first slot's centre
        self._spawn_z = RELEASE_HEIGHT if self.heights == "release" else rest + 1e-3
        self._positions = torch.arange(self.num_objects, device=dev)  # tower positions 0..K-1
        self._slot_offsets = torch.zeros(self.num_objects, 3, device=dev)
        self._slot_offsets[:, 2] = self._positions * self._slot_height
        self._all_active = torch.ones(self.num_envs, self.num_objects, dtype=torch.bool, device=dev)

    # -- curriculum -----------------------------------------------------------------------------------
    def set_active_objects(self, active_objects) -> None:
        """The stage S (active objects), per env or for all; takes effect at each env's next reset."""
        s = torch.as_tensor(active_objects, device=self.device)
        allowed = f"use whole numbers from 1 to {self.num_objects}, one for all or one per env ({self.num_envs})"
        if s.ndim > 1 or (s.ndim == 1 and len(s) != self.num_envs) or s.is_floating_point() and (s != s.round()).any():
            raise ValueError(f"active_objects={active_objects!r} is not allowed; {allowed}")
        s = s.long().expand(self.num_envs)
        if ((s < 1) | (s > self.num_objects)).any():
            raise ValueError(f"active_objects={active_objects!r} is not allowed; {allowed}")
        self._pending_active = s.clone()

    def set_reward_scales(self, reward_scales: dict) -> None:
        """The lambdas from now on: the paper's (the grasp lambda: grasp_scale's), overridden by name. A trainer may
        change them mid-run (ppo_stack's --switch); the episode sums then mix the old and the new."""
        scales = dict(REWARD_SCALES, grasp=self._grasp_scale)
        for name, value in reward_scales.items():
            if (problem := reward_scale_problem(name, value)) is not None:
                raise ValueError(f"reward_scales[{name!r}]={value!r} is not allowed: {problem}")
            scales[name] = float(value)
        for name in GATED_ONLY_TERMS:
            if scales[name] and self.reward_mode == "absolute":
                raise ValueError(f"reward_scales[{name!r}]={scales[name]!r} is not allowed with the absolute reward "
                                 "(it has no current object): use 0, or the gated reward")
        self.reward_scales = types.MappingProxyType(scales)  # read-only: change them through this method
        self._scales.copy_(torch.tensor(list(scales.values())))  # in place: the compiled step reads this tensor

    # -- state read-out -------------------------------------------------------------------------------
    def _read_state(self) -> dict:
        p = self.physics
        q = self._read_q(p.qpos)
        kin = self.kinematics(q)
        obj_q = self._read_obj_q(p.qpos)  # [N, K, 7]
        obj_v = self._read_obj_v(p.qvel)  # [N, K, 6]: world linear, body-frame angular velocity
        obj_quat = obj_q[..., 3:]
        return {
            "q": q, "dq": self._read_dq(p.qvel),
            # release: observed "hand" = link7; "finger midpoint" = the mean of the finger bodies' origins
            "hand_pos": kin["link7_pos"], "hand_rot": kin["link7_rot"], "ee": kin["finger_mid"], "grip": kin["grip"],
            "obj_pos": obj_q[..., :3], "obj_quat": obj_quat,
            "obj_linvel": obj_v[..., :3], "obj_angvel": quat_rotate(obj_quat, obj_v[..., 3:]),
        }

    def _let_go(self, offset: torch.Tensor) -> torch.Tensor:
        """offset [..., 3] of the grasp point (the finger midpoint GRASP_DROP lower) from objects -> [...]: the hand has
        let the object go, by the release's test (more than GRASP_TOL from it on every axis)
        or, with released_rule "above", also with the midpoint RELEASED_CLEARANCE over its centre, where the pads
        cannot hold it: a cube let go under the hand (the tower's lower cube while the next one is carried onto it, or
        a top cube the hand rose straight up from) counts too. (More than GRASP_TOL on any one axis would not do: the
        grasp point of a hand holding a cube by the pads' upper part stands more than 3 cm over the cube's centre.)"""
        away = (offset.abs() > GRASP_TOL).all(-1)
        return away if self.released_rule == "release" else away | (offset[..., 2] + GRASP_DROP >= RELEASED_CLEARANCE)

    def _slots(self) -> torch.Tensor:
        """Tower slot k of each env: goal + (0, 0, k * object height). [N, K, 3]"""
        return self.goal[:, None, :] + self._slot_offsets

    def _active_mask(self) -> torch.Tensor:
        """[N, K] by tower position: which positions are active in this episode's stage."""
        if self.reward_mode == "absolute":
            return self._all_active
        return self._positions < self.active_objects[:, None]

    def _current_position(self, active: torch.Tensor, for_observation: bool = False) -> torch.Tensor:
        """Tower position of the current object (docs/interface.md, option current_object): at most the last
        active position, or with the release's rule in the observation at most K - 1."""
        last_active = active.long().sum(1) - 1
        if self.current_object == "release":
            achieved = (self.ever_placed & active).sum(1)
            return achieved.clamp(max=self.num_objects - 1) if for_observation else torch.minimum(achieved, last_active)
        pending = active & ~self.ever_placed
        return torch.where(pending.any(1), pending.float().argmax(1), last_active)

    def _orientation_error(self, R: torch.Tensor) -> torch.Tensor:
        """L1 of the vector part of q_ref * conj(q), q the hand's orientation: q_ref pointing down (the release), or
        the hand's orientation at the episode's start pose (orientation_ref="initial", the paper's text)."""
        if self.orientation_ref == "down":
            return pointing_down_error(R)
        R0 = self.kinematics(self.q_initial)["link7_rot"]
        return mat_to_quat(R0 @ R.transpose(-1, -2))[..., 1:].abs().sum(-1)

    def _observe(self, st: dict) -> torch.Tensor:
        """docs/reference.md "Observation": 64 values for 3 objects, 13 per extra object."""
        q_scaled = 2.0 * (st["q"] - self.q_low) / (self.q_high - self.q_low) - 1.0
        objects = torch.cat((st["obj_pos"], st["obj_quat"], st["obj_linvel"], st["obj_angvel"]), -1)  # [N,K,13]
        if self.pad_inactive:
            active_by_object = torch.zeros_like(self.ever_placed).scatter(1, self.order, self._active_mask())
            objects = objects * active_by_object[..., None]
        position = self._current_position(self._active_mask(), for_observation=True)
        current = self.order.gather(1, position[:, None])
        parts = [q_scaled, 0.1 * st["dq"], st["hand_pos"], objects.flatten(1), self.goal, current.float()]
        if self.random_orientation:
            parts.append(mat_to_quat(st["hand_rot"]))
        if self.observe_current == "state":  # beyond the paper: the current object's block, where it is from the
            # hand and from its tower slot, so that the policy need not pick its block out by the index
            rows = torch.arange(self.num_envs, device=self.device)
            block = objects[rows, current[:, 0]]
            slot = self._slots()[rows, position]
            to_slot = slot - block[:, :3]
            if self.slot_rise_max is not None:  # beyond the paper: for an object of the tower above its base the slot's
                # height over it read at most this, e.g. a second cube's rise (a stage-2 policy saw no higher slot)
                to_slot[:, 2] = torch.where(position >= 1, to_slot[:, 2].clamp(max=self.slot_rise_max), to_slot[:, 2])
            parts += [block, block[:, :3] - st["hand_pos"], to_slot]
        obs = torch.cat(parts, -1)
        if self.obs_clip is None:
            return obs
        # the release's clipObservations, on the raw observation (only object angular velocities reach it);
        # a non-finite value stays visible to step()'s divergence check
        return torch.where(torch.isfinite(obs), obs.clamp(-self.obs_clip, self.obs_clip), obs)

    def _observe_now(self) -> torch.Tensor:
        return self._observe(self._read_state())

    def _act(self, a: torch.Tensor) -> tuple:
        """The action, cleaned (a NaN action is zeroed, and counted in infos), and the joint targets it moves to."""
        bad_actions = ~torch.isfinite(a).all(1)
        a = torch.nan_to_num(a, nan=0.0, posinf=1.0, neginf=-1.0).clamp(-1.0, 1.0)
        targets = torch.minimum(torch.maximum(self.targets + self._speed * CONTROL_DT * ACTION_SCALE * a, self.q_low),
                                self.q_high)
        return a, targets, bad_actions.sum()

    def _measure(self, action: torch.Tensor, unstable: torch.Tensor) -> tuple:
        """After a physics step: the reward terms, success and observation, the step's end of episode and what the
        episode statistics read (the hand's distance to the current object and its lift); sub-goals and episode
        sums are booked. A diverged simulation's step is dropped (zero reward, the last good observation): the env
        restarts, and the step counts as a truncation so the trainer bootstraps rather than learns a crash."""
        st = self._read_state()
        term_matrix, new_sub_goals, success, placed = self.compute_reward(st, action)
        if self.dense_terms == "progress":  # gamma * phi(s') - phi(s); a terminal state's potential is 0
            phi = torch.where(self._progress, term_matrix, 0.0)
            paid = torch.where(success[:, None], 0.0, self.gamma * phi) - self._potential
            paid = torch.where(self._fresh[:, None], 0.0, paid)
            term_matrix = torch.where(self._progress, paid, term_matrix)
            self._potential.copy_(torch.nan_to_num(phi))  # a diverged env restarts (fresh) before it is read
            self._fresh.zero_()
        obs = self._observe(st)
        unstable = unstable | ~(obs.abs().amax(1) + term_matrix.sum(1).abs() < math.inf)  # NaN compares false
        ok = ~unstable
        obs = torch.where(ok[:, None], obs, self._obs)
        term_matrix = torch.where(ok[:, None], term_matrix, 0.0)
        reward = term_matrix.sum(1)
        new_sub_goals = new_sub_goals & ok[:, None]
        self.ever_placed |= new_sub_goals
        placed = placed & ok[:, None]
        first_in_slot = placed & ~self.in_slot_seen
        self.in_slot_seen |= placed
        self._episode_return += reward
        self._episode_terms += term_matrix
        self.t += 1
        terminated = success & ok
        truncated = ~terminated & ((self.t >= self.episode_length) | unstable)
        current = self._current_object(st)
        rows = torch.arange(self.num_envs, device=self.device)
        unknown = lambda x: x.masked_fill(unstable, math.nan)  # noqa: E731  (a diverged state's distances)
        episode = {"r": self._episode_return.clone(), "l": self.t.float(), "success": terminated.float(),
                   "stage": self.active_objects.float(), "ee_to_object": unknown((st["ee"] - current).norm(dim=-1)),
                   "object_lift": unknown(current[:, 2] - (TABLE_TOP + self._h)),
                   # the speed (m/s) of the tower's last object: on the step that completes the tower, set down or
                   # passing through its slot (the paper's success counts both)
                   "top_speed": unknown(st["obj_linvel"][rows, self.order[rows, self.active_objects - 1]].norm(dim=-1))}
        start_state = first_in_slot if self.start_snapshots_at == "placed" else new_sub_goals
        return (obs, reward, term_matrix, terminated, truncated, unstable.sum(), episode, self._episode_terms.clone(),
                start_state.any(1))

    # -- the reward: every term of the paper's Table "Reward function set", named, gated or absolute ----
    def compute_reward(self, st: dict, action: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Returns (weighted terms [N, terms] in the order of reward_scales, new sub-goals [N, K] by tower
        position, success [N], the positions whose object rests in its slot [N, K])."""
        N, K = self.num_envs, self.num_objects
        rows = torch.arange(N, device=self.device)
        by_position = self.order[..., None].expand(N, K, 3)
        ordered = st["obj_pos"].gather(1, by_position)  # object at tower position k
        ordered_vel = st["obj_linvel"].gather(1, by_position)
        slots = self._slots()
        active = self._active_mask()
        grasp_point = st["ee"] - st["ee"].new_tensor([0.0, 0.0, GRASP_DROP])
        if self.reward_mode == "absolute":
            # Release: slot k counts as filled by any object; distances over all objects to the goal.
            err = (st["obj_pos"][:, None, :, :] - slots[:, :, None, :]).abs()  # [N, slot, object, 3]
            in_slot = self._in_slot(err, slots[:, :, None, 2], st["obj_pos"][:, None, :, 2])  # [N, slot, object]
            placed = in_place = in_slot.any(2)
            box_to_goal = self._dist(st["obj_pos"] - self.goal[:, None]).mean(1)
            ee_to_box = self._dist(st["obj_pos"] - st["ee"][:, None]).mean(1)
            near_current = pads_on = torch.zeros(N, dtype=torch.bool, device=self.device)
            away = self._let_go(grasp_point[:, None] - st["obj_pos"])  # [N, object]
            released = (in_slot.any(1) & away).sum(1)
            after_sub_goal = near_current  # no current object, no "last placed" one: the let_go term is 0
            others_speed = torch.zeros(N, device=self.device)  # and no other objects: the disturb term is 0
            arrive_speed = others_speed  # nor its slot: the arrive term is 0
        else:
            in_place = (self._in_slot((ordered - slots).abs(), slots[..., 2], ordered[..., 2])
                        if self.shape == "cubes" else self._tetrominoes_in_place(ordered))
            placed = in_place & active
            c = self._current_position(active)  # before this step's sub-goals, as in the release
            box_to_goal = self._dist(ordered[rows, c] - slots[rows, c])
            ee_to_box = self._dist(st["ee"] - ordered[rows, c])
            near_current = ((grasp_point - ordered[rows, c]).abs() <= GRASP_TOL).all(-1)
            pads_on = (st["grip"] - ordered[rows, c]).norm(dim=-1) <= GRIP_RADIUS
            # the release's achieved_and_released: a placed object with the grasp point more than GRASP_TOL from it
            # on every axis (the hand has let it go); released_rule "above": or the hand lifted clear over it
            released = (placed & self._let_go(grasp_point[:, None] - ordered)).sum(1)
            # let_go: the object of the last sub-goal rests in its slot and the hand is not at the current object
            after_sub_goal = (c > 0) & placed[rows, (c - 1).clamp(min=0)] & ~near_current
            # disturb: the horizontal speeds (m/s) of the active objects other than the current one, summed: a placed
            # object knocked off the tower, or one still to be picked pushed away by the carry, pays while it slides
            slide = ordered_vel[..., :2].norm(dim=-1)
            others = active & (torch.arange(K, device=self.device)[None] != c[:, None])  # by tower position
            others_speed = (slide * others).sum(1)
            # arrive: the current object's speed (m/s) while it is within ARRIVE_RADIUS of its slot: set down, not
            # swung through (the paper's success reads one step)
            near_slot = (ordered[rows, c] - slots[rows, c]).norm(dim=-1) <= ARRIVE_RADIUS
            arrive_speed = ordered_vel[rows, c].norm(dim=-1) * near_slot
        if self.stop_on == "all":
            success = in_place.all(1)
        else:
            success = (placed | ~active).all(1)
        new_sub_goals = placed & ~self.ever_placed
        # beyond the paper (gated reward only): a sub-goal held back until its object is set down (sub_goal_speed) and
        # the hand has let go of it and lifted clear (sub_goal_clear: the finger midpoint that far above the object's
        # centre); the sub-goals of the step that completes the tower, and ends the episode, count as before, unless
        # hold_last_sub_goal (a training option): then success itself waits until none of them is held back, so that
        # the release of the tower's last object is practised
        held_back = torch.zeros_like(new_sub_goals)
        if self.sub_goal_speed is not None:
            held_back |= ordered_vel.norm(dim=-1) > self.sub_goal_speed  # by tower position
        if self.sub_goal_clear is not None:
            held_back |= st["ee"][:, None, 2] - ordered[..., 2] < self.sub_goal_clear
        if self.hold_last_sub_goal:  # where a tower can stand: not a stage-1 goal in the air (the release draws one up
            # to 0.45 m), where no object can be let go and be in its slot; there the paper's rule stays
            standing = self.goal[:, 2] - (TABLE_TOP + self._h) <= SUCCESS_TOL
            success = success & ~((new_sub_goals & held_back).any(1) & standing)
        new_sub_goals &= ~held_back | success[:, None]
        if self.let_go_held:  # beyond the paper: let_go also pays while the current object rests in its slot, its
            # sub-goal held back by a rule: opening the hand on a placed cube pays before the lift that counts it
            after_sub_goal = after_sub_goal | (placed[rows, c] & held_back[rows, c] & ~success)
        q = st["q"]
        q_ref = 0.5 * (self.q_low + self.q_high) if self.joint_penalty == "midrange" else self.q_initial
        touch_z = TABLE_TOP + (TOUCH_TABLE_MARGIN if self.table_threshold == "release" else 0.0)  # paper's text: 0
        raw = {
            "goal_achieved": success.float(),
            "sub_goal_bonus": new_sub_goals.sum(1).float(),
            "objects_on_target": placed.sum(1).float(),
            "box_to_goal": -box_to_goal,
            "ee_to_box": -ee_to_box,
            "action_penalty": -((action ** 2).sum(1) + ((q - q_ref) ** 2).sum(1)),
            "touching_table": -(st["ee"][:, 2] <= touch_z).float(),
            "orientation": -self._orientation_error(st["hand_rot"]),
            "grasp": near_current.float(),
            "grip": (pads_on & ((q[:, 7] + q[:, 8] - 2 * self._h).abs() <= GRIP_TOL)).float(),
            "released": released.float(),
            # how far the finger targets stand open, 0 (closed) to 1 (fully open): the targets, not the fingers (which
            # stay at the object's width while they squeeze it), and from closed on, so that every step out of a
            # squeeze pays, not only the last one past the object's faces
            "let_go": after_sub_goal * (self.targets[:, 7:].sum(1) / self._open_gap),
            "disturb": -others_speed,
            "arrive": -arrive_speed,
        }
        return torch.stack(tuple(raw.values()), 1) * self._scales, new_sub_goals, success, placed

    def _dist(self, d: torch.Tensor) -> torch.Tensor:
        return d.abs().sum(-1) if self.distance == "l1" else (d ** 2).sum(-1)

    def _tetrominoes_in_place(self, ordered: torch.Tensor) -> torch.Tensor:
        """The release's tetromino rule, by tower position: xy within 0.03 of the goal, and each piece
        placed on top of a placed one, higher by > 0.01 m; a single active piece must reach the goal in 3D
        (its goal may be in the air)."""
        xy_ok = ((ordered[..., :2] - self.goal[:, None, :2]).abs() <= SUCCESS_TOL).all(-1)
        first_3d = ((ordered[:, 0] - self.goal).abs() <= SUCCESS_TOL).all(-1)
        xy_ok[:, 0] &= torch.where(self.active_objects == 1, first_3d, True)
        higher = ordered[:, 1:, 2] > ordered[:, :-1, 2] + TETROMINO_STEP
        step_ok = torch.cat((xy_ok[:, :1], xy_ok[:, 1:] & higher), 1)
        return step_ok.long().cumprod(1).bool()

    def _in_slot(self, err: torch.Tensor, slot_z: torch.Tensor, obj_z: torch.Tensor) -> torch.Tensor:
        if self.shape == "cubes":
            return (err <= SUCCESS_TOL).all(-1)
        # Tetrominoes, absolute reward (any piece in any slot): xy within 0.03 of the goal and higher
        # than the slot below by > 0.01 m (the slot's own height stands in for "the piece below").
        xy_ok = (err[..., :2] <= SUCCESS_TOL).all(-1)
        return xy_ok & (obj_z > slot_z - self._slot_height + TETROMINO_STEP) & (err[..., 2] <= self._slot_height)

    # -- reset ---------------------------------------------------------------------------------------
    def _rand(self, *shape):
        return torch.rand(*shape, generator=self._rng, device=self.device)

    def _reset_envs(self, ids: torch.Tensor) -> None:
        n, K = len(ids), self.num_objects
        self.active_objects[ids] = self._pending_active[ids]
        if self.start_noise == "release":
            q = self.q_home + 0.25 * (self._rand(n, 9) - 0.5)
        else:  # paper, Methods: s0 = s_home + 0.08 * L * U[-1, 1]
            q = self.q_home + 0.08 * (self.q_high - self.q_low) * (2 * self._rand(n, 9) - 1)
        q = torch.minimum(torch.maximum(q, self.q_low), self.q_high)
        cells = self._rand(n, 25).argsort(1)[:, :K]  # distinct cells of the 5 x 5 grid
        obj_xy = self._cells[cells]  # [n, K, 2]
        obj_z = torch.full((n, K, 1), self._spawn_z, device=self.device)
        yaw = (2 * self._rand(n, K, 1) - 1) * math.pi if self.random_orientation else torch.zeros(n, K, 1, device=self.device)
        obj_quat = torch.cat((torch.cos(yaw / 2), 0 * yaw, 0 * yaw, torch.sin(yaw / 2)), -1)
        goal = torch.stack((GOAL_X[0] + (GOAL_X[1] - GOAL_X[0]) * self._rand(n),
                            GOAL_Y[0] + (GOAL_Y[1] - GOAL_Y[0]) * self._rand(n),
                            torch.full((n,), self._goal_z, device=self.device)), -1)
        if self.air_goal_single and self.reward_mode == "gated":
            z_air = self._goal_z + (SINGLE_OBJECT_GOAL_ZMAX - self._goal_z) * self._rand(n)
            goal[:, 2] = torch.where(self.active_objects[ids] == 1, z_air, goal[:, 2])
        order = (self._rand(n, K).argsort(1) if self.order_mode == "permute"
                 else torch.arange(K, device=self.device).expand(n, K))
        near_start = torch.zeros(n, dtype=torch.bool, device=self.device)
        if self.start_near_goal and K >= 2:
            cells, near_start = self._near_goal_start(ids, order, cells, goal)
            obj_xy = self._cells[cells]
        placed = self._place_tower_start(ids, order, obj_xy, obj_z, goal) if self.start_placed else None
        qpos = torch.zeros(n, self.model.nq, device=self.device)
        qpos[:, self._q_adr] = q
        qpos[:, self._obj_q_adr] = torch.cat((obj_xy, obj_z, obj_quat), -1)
        qvel = torch.zeros(n, self.model.nv, device=self.device)
        ever_placed, t = torch.zeros(n, K, dtype=torch.bool, device=self.device), torch.zeros_like(ids)
        if placed is not None:  # their sub-goal bonus counted as collected
            ever_placed = placed
        targets = q_initial = q
        in_slot_seen = ever_placed
        use, rows = self._pick_snapshots(ids)
        self._has_candidate[ids] = False
        if use.any():  # these episodes go on from a stored state, their sub-goals so far counted as collected
            snap = {k: v[rows] for k, v in self._snap.items()}
            pick = lambda normal, name: torch.where(use.view(-1, *[1] * (normal.ndim - 1)), snap[name], normal)  # noqa: E731
            qpos, qvel, targets, goal = pick(qpos, "qpos"), pick(qvel, "qvel"), pick(targets, "targets"), pick(goal, "goal")
            order, ever_placed, q_initial, t = (pick(order, "order"), pick(ever_placed, "ever_placed"),
                                                pick(q_initial, "q_initial"), pick(t, "t"))
            in_slot_seen = pick(in_slot_seen, "in_slot_seen")
            if self.relax_snapshot_grip:  # the squeeze relaxed: the finger targets where the fingers are
                fingers = qpos[:, self._q_adr[7:]]
                targets = torch.cat((targets[:, :7], torch.where(use[:, None], fingers, targets[:, 7:])), 1)
            if self.open_snapshot_hand:  # the release done: the second pick practised from where a release starts
                opened = (use & (self._rand(n) < self.open_snapshot_hand))[:, None]
                open_q = self.q_high[7:].expand(n, 2)
                qpos[:, self._q_adr[7:]] = torch.where(opened, open_q, qpos[:, self._q_adr[7:]])
                qvel[:, self._dq_adr[7:]] = torch.where(opened, 0.0, qvel[:, self._dq_adr[7:]])
                targets = torch.cat((targets[:, :7], torch.where(opened, open_q, targets[:, 7:])), 1)
        self.order[ids] = order
        self.physics.reset(ids, qpos, qvel, torch.cat((targets, torch.zeros(n, self.model.nu - 9, device=self.device)), 1))
        self.targets[ids], self.q_initial[ids], self.goal[ids] = targets, q_initial, goal
        self.ever_placed[ids], self.t[ids], self._episode_return[ids], self._episode_terms[ids] = ever_placed, t, 0, 0
        self.in_slot_seen[ids] = in_slot_seen
        self.from_start_state[ids] = use | near_start | (placed.any(1) if placed is not None else False)
        self._fresh[ids] = True

    # -- start states: snapshots of the states the policy reached at its sub-goals ----------------------
    def _state_of(self, ids: torch.Tensor) -> dict[str, torch.Tensor]:
        """These envs' states as a start state: the physics' positions and velocities, the joint targets and the
        episode's goal, order, sub-goals, start pose and step."""
        return {"qpos": self.physics.qpos[ids], "qvel": self.physics.qvel[ids], "targets": self.targets[ids],
                "goal": self.goal[ids], "order": self.order[ids], "ever_placed": self.ever_placed[ids],
                "in_slot_seen": self.in_slot_seen[ids],
                "q_initial": self.q_initial[ids], "t": self.t[ids], "active_objects": self.active_objects[ids]}

    def _store_snapshots(self, values: dict[str, torch.Tensor]) -> None:
        """Copy these start states (_state_of's, at least one) into the ring, the oldest overwritten first."""
        cap = len(self._snap["t"])
        values = {name: v[-cap:] for name, v in values.items()}
        k = len(values["t"])
        rows = (self._snap_next + torch.arange(k, device=self.device)) % cap
        for name, v in values.items():
            self._snap[name][rows] = v
        self._snap_count, self._snap_next = min(self._snap_count + k, cap), (self._snap_next + k) % cap

    def _near_goal_start(self, ids, order, cells, goal) -> tuple[torch.Tensor, torch.Tensor]:
        """For the envs being reset at stage S >= 2, with probability start_near_goal: the second object of the order
        on a cell drawn uniformly from those within NEAR_GOAL_RADIUS (xy) of the goal (the goal's region is the grid's,
        so its nearest cell is at most 9 cm away), the other objects on distinct other cells drawn uniformly. Returns
        the cells by object [n, K] and which envs start so [n]."""
        n, K = order.shape
        chosen = (self._rand(n) < self.start_near_goal) & (self.active_objects[ids] >= 2)
        near = (self._cells[None] - goal[:, None, :2]).norm(dim=-1) < NEAR_GOAL_RADIUS  # [n, 25]
        second = (self._rand(n, 25) * near).argmax(1)  # uniform among the near cells
        is_second = torch.arange(25, device=self.device)[None] == second[:, None]
        others = (self._rand(n, 25) + 2.0 * is_second).argsort(1)[:, :K - 1]  # distinct cells, the second's excluded
        by_position = torch.cat((others[:, :1], second[:, None], others[:, 1:]), 1)  # cell at each tower position
        by_object = torch.empty_like(by_position).scatter_(1, order, by_position)
        return torch.where(chosen[:, None], by_object, cells), chosen

    def _place_tower_start(self, ids, order, obj_xy, obj_z, goal) -> torch.Tensor:
        """For the envs being reset at stage S >= 2, with probability start_placed: the first j (1 to S - 1, uniform)
        objects of the order rest in their tower slots (each on the one below), and any other object whose cell lies
        within 9 cm of the goal moves to a free cell farther away. Writes obj_xy and obj_z in place; returns the
        placed tower positions [n, K] (their sub-goals counted as achieved)."""
        n, K = order.shape
        stage = self.active_objects[ids]
        pre = (self._rand(n) < self.start_placed) & (stage >= 2)
        j = 1 + (self._rand(n) * (stage - 1).clamp(min=1)).long().clamp(max=K - 1)
        placed = pre[:, None] & (self._positions[None] < j[:, None])  # by tower position
        # the objects left on the table: free cells at least 9 cm from the goal (the 5 x 5 grid has at most 4 nearer)
        near = (self._cells[None] - goal[:, None, :2]).norm(dim=-1) < PLACED_CLEARANCE  # [n, 25]
        cells = (self._rand(n, 25) + 2.0 * near).argsort(1)[:, :K]
        by_object = torch.zeros_like(placed).scatter(1, order, placed)  # [n, object]
        free_xy = self._cells[cells]
        rest = TABLE_TOP + self._h + (torch.zeros_like(order).scatter(1, order, self._positions.expand(n, K))
                                      * self._slot_height)  # [n, object]: its tower slot's resting height
        move = pre[:, None] & ~by_object
        obj_xy[:] = torch.where(by_object[..., None], goal[:, None, :2], torch.where(move[..., None], free_xy, obj_xy))
        obj_z[:] = torch.where(by_object[..., None], rest[..., None], obj_z)
        return placed

    def _pick_snapshots(self, ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """For the envs being reset: which start from a stored state (stage >= 2, with probability start_snapshots,
        a state of the same stage drawn at random), and the row of each."""
        n, count = len(ids), self._snap_count
        use = torch.zeros(n, dtype=torch.bool, device=self.device)
        rows = torch.zeros(n, dtype=torch.long, device=self.device)
        if not self.start_snapshots or not count:
            return use, rows
        rows = (self._rand(n) * count).long().clamp(max=count - 1)
        stage = self.active_objects[ids]
        use = (self._rand(n) < self.start_snapshots) & (stage >= 2) & (self._snap["active_objects"][rows] == stage)
        return use, rows

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._rng.manual_seed(seed)
        self._reset_envs(torch.arange(self.num_envs, device=self.device))
        self._obs = self._observe_now()
        return self._obs.clone(), {}

    # -- step ----------------------------------------------------------------------------------------
    def step(self, actions):
        a = torch.as_tensor(actions, dtype=torch.float32, device=self.device)
        if a.shape != (self.num_envs, 9):
            raise ValueError(f"actions have shape {tuple(a.shape)}; expected ({self.num_envs}, 9)")
        a, self.targets, bad_actions = self._act(a)
        unstable = self.physics.step(self.targets)
        obs, reward, term_matrix, terminated, truncated, sim_resets, episode, terms, start_state = self._measure(a, unstable)
        episode.update(zip((f"reward/{k}" for k in self.reward_scales), terms.unbind(1)))
        episode["normal_start"] = (~self.from_start_state).float()
        done = terminated | truncated
        if self.start_snapshots:  # a sub-goal achieved on this step (or, at="placed", an object first in its slot),
            reached = (start_state & ~done).nonzero().squeeze(1)  # the episode going on: a start state
            if self.start_snapshots_of == "all" and len(reached):
                self._store_snapshots(self._state_of(reached))
            elif self.start_snapshots_of == "failed":  # held as the env's candidate; stored if its episode fails
                if len(reached):
                    for name, v in self._state_of(reached).items():
                        self._candidate[name][reached] = v
                    self._has_candidate[reached] = True
                failed = (done & ~terminated & self._has_candidate).nonzero().squeeze(1)
                if len(failed):
                    self._store_snapshots({name: v[failed] for name, v in self._candidate.items()})
        infos = {"_final_obs": done, "episode": episode, "_episode": done, "sim_resets": int(sim_resets),
                 "reward_terms": dict(zip(self.reward_scales, term_matrix.unbind(1))), "final_obs": obs,
                 "nan_actions": int(bad_actions)}
        done_ids = done.nonzero().squeeze(1)
        if len(done_ids):
            self._reset_envs(done_ids)
            obs = torch.where(done[:, None], self._observe_now(), obs)
        self._obs = obs
        return obs.clone(), reward, terminated, truncated, infos

    def _current_object(self, st: dict) -> torch.Tensor:
        """The position [N, 3] of each env's current object in the state `st`."""
        rows = torch.arange(self.num_envs, device=self.device)
        return st["obj_pos"][rows, self.order[rows, self._current_position(self._active_mask())]]

    # -- rendering -----------------------------------------------------------------------------------
    def render(self, env_id: int = 0, camera: str = "front", width: int = 480, height: int = 480,
               renderer: "mujoco.Renderer | None" = None) -> np.ndarray:
        """An RGB frame (uint8 HxWx3) of one environment, offscreen (set MUJOCO_GL=egl or osmesa)."""
        if not 0 <= env_id < self.num_envs:
            raise ValueError(f"env_id={env_id} is not allowed; use 0 to {self.num_envs - 1}")
        d = self.physics.mjdata(env_id)
        d.mocap_pos[0] = self.goal[env_id].cpu().numpy()
        mujoco.mj_forward(self.model, d)
        r = renderer or mujoco.Renderer(self.model, height, width)
        r.update_scene(d, camera=camera)
        return r.render()

    # -- checkpointing: resuming a run continues the very same episodes ------------------------------
    _STATE = ("targets", "goal", "order", "ever_placed", "q_initial", "t", "active_objects", "_pending_active",
              "_episode_return", "_obs")

    # state added after checkpoints existed, by its key: a state saved before lacks it, and keeps the fresh value
    # (in_slot_seen: the sub-goals collected, set in load_state_dict)
    _ADDED_STATE = {"from_start_state": "from_start_state", "potential": "_potential", "fresh": "_fresh",
                    "in_slot_seen": "in_slot_seen"}

    def state_dict(self) -> dict:
        return {"physics": self.physics.state_dict(), "rng": self._rng.get_state(),
                "episode_length": self.episode_length, "episode_terms": self._episode_terms.clone(),
                "start_state_ring": {k: v.clone() for k, v in self._snap.items()},
                "start_state_meta": (self._snap_count, self._snap_next),
                "start_state_candidates": ({k: v.clone() for k, v in self._candidate.items()},
                                           self._has_candidate.clone()),
                **{key: getattr(self, attr).clone() for key, attr in self._ADDED_STATE.items()},
                **{k: getattr(self, k).clone() for k in self._STATE}}

    def load_state_dict(self, state: dict) -> None:
        for k in self._STATE:
            if state[k].shape != getattr(self, k).shape:
                raise ValueError(f"state {k!r} has shape {tuple(state[k].shape)}; this env needs "
                                 f"{tuple(getattr(self, k).shape)} (num_envs and num_objects must match)")
            setattr(self, k, state[k].to(self.device).clone())
        # a state saved before the last terms existed lacks their columns: zeros (none of them is a potential)
        self._episode_terms = _pad_columns(state["episode_terms"].to(self.device), len(REWARD_SCALES))
        for key, attr in self._ADDED_STATE.items():  # older states: episodes begun normally, no potential yet
            if key in state:
                setattr(self, attr, state[key].to(self.device).clone())
        self._potential = _pad_columns(self._potential, len(REWARD_SCALES))
        if "in_slot_seen" not in state:  # older states: as their start states', the sub-goals collected
            self.in_slot_seen = self.ever_placed.clone()
        if "start_state_ring" in state:  # older states: an empty ring
            self._snap = self._with_in_slot_seen(state["start_state_ring"])
            self._snap_count, self._snap_next = state["start_state_meta"]
        if "start_state_candidates" in state:  # older states: no candidates held
            candidate, has = state["start_state_candidates"]
            self._candidate = self._with_in_slot_seen(candidate)
            self._has_candidate = has.to(self.device).clone()
        self.episode_length = state["episode_length"]
        self._rng.set_state(state["rng"])
        self.physics.load_state_dict(state["physics"])

    def _with_in_slot_seen(self, states: dict) -> dict:
        """Start states read from a checkpoint, on this env's device; those saved before in_slot_seen existed take it
        as their sub-goals collected."""
        states = {k: v.to(self.device).clone() for k, v in states.items()}
        states.setdefault("in_slot_seen", states["ever_placed"].clone())
        return states

    def close(self):
        pass


if __name__ == "__main__":  # `python stack_env.py demo|bench`: the scripted stacker's CLI (tools/stacker.py)
    sys.path.insert(0, str(installed_file("tools/stacker.py").parent))  # the checkout's tools, or a wheel's copy
    import stacker
    stacker.main()
