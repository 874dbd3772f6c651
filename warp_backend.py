"""MuJoCo Warp physics for StackEnv: stack_env.Physics on a GPU (or on Warp's CPU device).

Every world is one environment. The state lives in mujoco_warp's Data arrays; `qpos` and `qvel` are torch
views of them (wp.to_torch shares the memory), so observation and reward code reads them on the device
with no copy and no host round trip (the robot's poses come from StackEnv's torch kinematics). One
control step (write ctrl, `substeps` physics steps, divergence flags) is recorded once as a
Warp graph and replayed: a CUDA graph on a GPU, a Warp CPU graph on the CPU (Warp 1.19 records CPU
graphs too, which removes the Python launch overhead there: ~10 ms -> ~0.1 ms per step for a toy model).

Warp computes in float32 where C MuJoCo uses float64, and its solver is a batched re-implementation
(same formulation, its own tolerances). On this scene the two agree to ~1e-7 after a control step and
~1e-5 after 2 s of resting, sliding, stacked and pinched cubes; contact that starts with an impact is
chaotic in both and parts at the 0.1-1 mm level within a few steps (tests/test_warp_backend.py).
"""

from __future__ import annotations

import copy

import mujoco
import numpy as np
import torch
import warp as wp

import mujoco_warp as mjw

_CONVERGENCE = mjw.OverflowType.ITERATIONS | mjw.OverflowType.LS_ITERATIONS  # solver notes, not overflows


@wp.kernel
def _unstable_kernel(
    qpos: wp.array2d(dtype=float),
    qvel: wp.array2d(dtype=float),
    overflow: wp.array(dtype=int),
    overflow_mask: int,
    max_qvel: float,
    unstable: wp.array(dtype=wp.bool),
):
    w = wp.tid()
    bad = (overflow[w] & overflow_mask) != 0  # contacts or constraint rows dropped: not trustworthy
    for i in range(qpos.shape[1]):
        if not wp.isfinite(qpos[w, i]):
            bad = True
    for i in range(qvel.shape[1]):
        v = qvel[w, i]
        if not wp.isfinite(v) or wp.abs(v) > max_qvel:
            bad = True
    unstable[w] = bad


def default_sizes(model: mujoco.MjModel) -> tuple[int, int]:
    """(nconmax, njmax) for a tabletop scene: contacts per world and constraint rows per world.

    Measured with C MuJoCo under random arm motion: the 3-cube scene peaked at 21 contacts (120 rows),
    three resting tetrominoes (12 boxes) make 60 contacts (360 rows). So ~10 contacts per box of a free
    body, plus 16 for the fingers and arm. Rows per contact: condim for elliptic cones, 2 (condim - 1)
    for pyramidal ones; njmax is the worst case for nconmax contacts plus the joint limits.
    """
    free_bodies = model.jnt_bodyid[model.jnt_type == int(mujoco.mjtJoint.mjJNT_FREE)]
    free_geoms = int(np.isin(model.geom_bodyid, free_bodies).sum())
    nconmax = 16 + 10 * free_geoms
    condim = int(model.geom_condim.max()) if model.ngeom else 1
    elliptic = model.opt.cone == int(mujoco.mjtCone.mjCONE_ELLIPTIC)
    rows = condim if elliptic else max(1, 2 * (condim - 1))
    njmax = rows * nconmax + int(model.jnt_limited.sum()) + 6 * model.neq
    return nconmax, njmax


def _warp_model(model: mujoco.MjModel) -> mujoco.MjModel:
    """The MjModel given to mujoco_warp: a copy with two disable flags and one enable flag adjusted.

    - mjDSBL_AUTORESET is rejected by mujoco_warp, which never auto-resets: a diverged world keeps its
      state and step() flags it, which is what the flag asks of C MuJoCo. Cleared.
    - mjDSBL_NATIVECCD is set: in mujoco_warp it only switches box-box pairs from its GJK/EPA path to the
      analytic box-box collider, the one C MuJoCo always uses for boxes. The GJK path drops face-face
      contacts of stacked cubes now and then (mujoco_warp issue #1526): a resting tower sinks ~1 mm and
      pops back; with the analytic collider it rests like C's.
    - mjENBL_SLEEP is cleared: sleep saves a CPU the work of resting objects; on a GPU every world steps in
      lockstep with the others, and what sleep would save there is not measured. Every body stays awake.
    """
    model = copy.copy(model)
    model.opt.enableflags &= ~int(mujoco.mjtEnableBit.mjENBL_SLEEP)
    model.opt.disableflags &= ~int(mujoco.mjtDisableBit.mjDSBL_AUTORESET)
    model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_NATIVECCD)
    return model


def _resolve_device(device) -> tuple[torch.device, str]:
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        dev = None
    if dev is None or dev.type not in ("cpu", "cuda"):
        raise ValueError(f"device={device!r} is not allowed: use 'cuda' (or 'cuda:N') or 'cpu'")
    if dev.type == "cpu":
        return dev, "cpu"
    if not torch.cuda.is_available() or wp.get_cuda_device_count() == 0:
        raise ValueError(f"device={device!r}: no CUDA device is visible to torch and Warp; use device='cpu'")
    index = torch.cuda.current_device() if dev.index is None else dev.index
    return torch.device("cuda", index), f"cuda:{index}"


class WarpPhysics:
    """MuJoCo Warp batch of `num_envs` worlds of one model, stepped `substeps` times per control step.

    stack_env.Physics; qpos [N, nq] and qvel [N, nv] are float32 views of Warp memory, updated in place.
    The caller (stack_env.make_physics) passes max_qvel (divergence threshold) and state_fields (what
    state_dict holds). Keyword-only extras: nconmax/njmax (per-world contact / constraint-row capacity,
    default default_sizes(model); running out marks the world unstable rather than silently dropping
    contacts), deterministic (mujoco_warp's stable contact/constraint ordering and
    atomics on GPU; Warp's CPU device is sequential and deterministic anyway).
    """

    def __init__(self, model: mujoco.MjModel, num_envs: int, substeps: int, device="cuda", *,
                 max_qvel: float, state_fields: tuple[str, ...], nconmax: int | None = None,
                 njmax: int | None = None, deterministic: bool = False):
        if not isinstance(model, mujoco.MjModel):
            raise ValueError(f"model must be a mujoco.MjModel, got {type(model).__name__}")
        for name, value in (("num_envs", num_envs), ("substeps", substeps)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"{name}={value!r}: must be a positive integer")
        if not max_qvel > 0:
            raise ValueError(f"max_qvel={max_qvel!r}: must be > 0")
        default_nconmax, default_njmax = default_sizes(model)
        nconmax = default_nconmax if nconmax is None else nconmax
        njmax = default_njmax if njmax is None else njmax
        for name, value in (("nconmax", nconmax), ("njmax", njmax)):
            if not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"{name}={value!r}: must be a positive integer")

        self.device, self._wp_device = _resolve_device(device)
        self.model = model
        self.num_envs, self.substeps = int(num_envs), int(substeps)
        self.nq, self.nv, self.nu = model.nq, model.nv, model.nu
        self.nconmax, self.njmax, self.max_qvel = int(nconmax), int(njmax), float(max_qvel)
        self.state_fields = tuple(state_fields)

        mjd = mujoco.MjData(model)
        mujoco.mj_forward(model, mjd)
        with wp.ScopedDevice(self._wp_device):
            self.m = mjw.put_model(_warp_model(model))
            if deterministic:
                self.m.opt.deterministic = int(mjw.DeterminismType.ALL)
            # Hitting the solver's (line search) iteration cap is routine, as in C MuJoCo, which is silent
            # about it: no printf from the kernels, and it does not make a world unstable.
            self.m.opt.warn_overflow = int(mjw.OverflowType.ALL & ~_CONVERGENCE)
            self.d = mjw.put_data(model, mjd, nworld=self.num_envs, nconmax=self.nconmax, njmax=self.njmax)
            self._unstable_wp = wp.zeros(self.num_envs, dtype=wp.bool)

        d = self.d
        self.qpos = wp.to_torch(d.qpos)
        self.qvel = wp.to_torch(d.qvel)
        self._ctrl = wp.to_torch(d.ctrl)
        self._unstable = wp.to_torch(self._unstable_wp)
        # Everything a reset must clear so no history of the previous episode leaks into the next one
        # (mj_resetData's effect on the fields this scene uses).
        self._cleared_on_reset = [wp.to_torch(a) for a in (d.qacc_warmstart, d.qacc, d.act, d.act_dot,
                                                           d.qfrc_applied, d.xfrc_applied, d.time, d.overflow)]

        self._streams: dict[int, wp.Stream] = {}
        self._step_graph = self._capture(self._record_step)
        self._raw_graphs: dict[int, wp.Graph] = {}
        wp.synchronize_device(self._wp_device)  # put_data's copies ran on Warp's stream, graphs run on torch's

    # Recorded sequence (captured once, replayed every call). No kinematics pass after the substeps:
    # StackEnv computes the robot's poses from qpos itself.
    def _record_step(self):
        self.d.overflow.zero_()
        for _ in range(self.substeps):
            mjw.step(self.m, self.d)
        wp.launch(_unstable_kernel, dim=self.num_envs,
                  inputs=[self.d.qpos, self.d.qvel, self.d.overflow, int(mjw.OverflowType.ALL & ~_CONVERGENCE),
                          self.max_qvel], outputs=[self._unstable_wp])

    def _capture(self, record):
        with wp.ScopedDevice(self._wp_device):
            # Modules compile on first use inside the capture (Warp CPU graphs, CUDA drivers >= 12.3); forcing
            # a load first would compile every mujoco_warp module, used or not (~3.5 min cold vs ~1.5 on 2 cores).
            with wp.ScopedCapture() as capture:
                record()
        return capture.graph

    def _launch(self, graph):
        if self.device.type == "cpu":
            wp.capture_launch(graph)
            return
        # Run on torch's current stream so the graph is ordered after the torch writes that precede it
        # (ctrl, reset rows) and before the torch reads that follow, with no host synchronisation.
        torch_stream = torch.cuda.current_stream(self.device)
        stream = self._streams.get(torch_stream.cuda_stream)
        if stream is None:
            stream = self._streams[torch_stream.cuda_stream] = wp.stream_from_torch(torch_stream)
        wp.capture_launch(graph, stream=stream)

    def _as_rows(self, name: str, value, rows: int, cols: int) -> torch.Tensor:
        value = torch.as_tensor(value)
        if value.shape != (rows, cols):
            raise ValueError(f"{name} has shape {tuple(value.shape)}; expected ({rows}, {cols})")
        if not (value.is_floating_point() or value.dtype in (torch.int32, torch.int64)):
            raise ValueError(f"{name} has dtype {value.dtype}; expected a floating-point (or integer) tensor")
        return value.to(self.device, torch.float32)

    def reset(self, env_ids, qpos, qvel, ctrl) -> None:
        """Set the state of envs `env_ids` (warm start and applied forces cleared)."""
        ids = torch.as_tensor(env_ids)
        if ids.dim() != 1 or ids.dtype not in (torch.int32, torch.int64):
            raise ValueError(f"env_ids must be a 1-D integer tensor, got shape {tuple(ids.shape)} dtype {ids.dtype}")
        ids = ids.to(self.device, torch.long)
        k = ids.numel()
        qpos = self._as_rows("qpos", qpos, k, self.nq)
        qvel = self._as_rows("qvel", qvel, k, self.nv)
        ctrl = self._as_rows("ctrl", ctrl, k, self.nu)
        if k == 0:
            return
        if bool(((ids < 0) | (ids >= self.num_envs)).any()):
            bad = ids[(ids < 0) | (ids >= self.num_envs)].tolist()
            raise ValueError(f"env_ids {bad} out of range: allowed 0 <= id < {self.num_envs}")
        self.qpos[ids] = qpos
        self.qvel[ids] = qvel
        self._ctrl[ids] = ctrl
        for field in self._cleared_on_reset:
            field[ids] = 0

    def step(self, ctrl) -> torch.Tensor:
        """Hold `ctrl` [N, nu] for `substeps` physics steps; returns unstable: BoolTensor[N] on self.device."""
        self._ctrl.copy_(self._as_rows("ctrl", ctrl, self.num_envs, self.nu))
        self._launch(self._step_graph)
        return self._unstable.clone()

    def raw_step(self, nstep: int, ctrl: torch.Tensor | None = None) -> None:
        """Bare physics stepping (`nstep` mjw.step calls holding `ctrl`, or the last ctrl), for the benchmark."""
        if not isinstance(nstep, int) or nstep < 1:
            raise ValueError(f"nstep={nstep!r} is not allowed; use a whole number >= 1")
        if ctrl is not None:
            self._ctrl.copy_(self._as_rows("ctrl", ctrl, *self._ctrl.shape))
        if nstep not in self._raw_graphs:
            self._raw_graphs[nstep] = self._capture(lambda: [mjw.step(self.m, self.d) for _ in range(nstep)])
        self._launch(self._raw_graphs[nstep])

    def state_dict(self) -> dict:
        """Everything the next step depends on (with the warm start, a resumed run repeats exactly), on the CPU."""
        return {f: wp.to_torch(getattr(self.d, f)).cpu().clone() for f in self.state_fields}

    def load_state_dict(self, state: dict) -> None:
        for f in self.state_fields:
            target = wp.to_torch(getattr(self.d, f))
            if tuple(state[f].shape) != tuple(target.shape):
                raise ValueError(f"state[{f!r}] has shape {tuple(state[f].shape)}; expected {tuple(target.shape)}")
            target.copy_(state[f])
        wp.to_torch(self.d.overflow).zero_()

    def synchronize(self) -> None:
        """Wait for queued device work (a GPU runs ahead of Python): call before reading a timer."""
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    def mjdata(self, env_id: int) -> mujoco.MjData:
        """One environment's MjData (positions current), for rendering; copies to the host."""
        if not 0 <= env_id < self.num_envs:
            raise ValueError(f"env_id={env_id} is not allowed; use 0 to {self.num_envs - 1}")
        d = mujoco.MjData(self.model)
        d.qpos[:] = self.qpos[env_id].cpu().double().numpy()
        d.qvel[:] = self.qvel[env_id].cpu().double().numpy()
        mujoco.mj_forward(self.model, d)
        return d

