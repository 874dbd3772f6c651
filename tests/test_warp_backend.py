"""WarpPhysics (MuJoCo Warp, here on Warp's CPU device) against CpuPhysics (C MuJoCo) on the real scene.

Warp compiles its kernels for a model the first time it steps one (~1.5 min cold on 2 cores, then cached
in ~/.cache/warp): every test here shares one module-scoped WarpPhysics of build_model(3, "cubes"), and the
StackEnv tests build that same model, so they hit the cache.

Tolerances, measured on these scenarios: Warp is float32, C MuJoCo float64, and the two solvers are
separate implementations of the same formulation (WarpPhysics gives box pairs Warp's analytic box-box
collider, as C uses; see warp_backend._warp_model). After one control step (4 physics steps) positions
agree to 2.4e-7 (float32 rounding of values near 1) and velocities to 6e-6 in every world; after 2 s,
positions to 1.2e-5 (the pinch) and below 1e-6 elsewhere. The tolerances leave a margin of 10x or more.
Contact that starts with an impact (fingers slamming shut on a cube, a cube tumbling onto an edge) is
not compared: there the engines part at the 0.1-1 mm level within a few control steps, as any two float
orderings of a chaotic contact event do.
"""

import numpy as np
import pytest
import torch

mjw = pytest.importorskip("mujoco_warp")
import mujoco  # noqa: E402

import stack_env  # noqa: E402
from stacker import ScriptedStacker  # noqa: E402
from warp_backend import WarpPhysics  # noqa: E402

pytestmark = pytest.mark.warp

N, SUBSTEPS = 5, 4
ON_TABLE = [0, 1, 2, 4]  # worlds whose cubes all end on the table (world 3 holds one up)
STEP_TOL = 1e-5  # rad or m, after one control step, every world
TRACK_TOL = 2e-4  # rad or m, after 2 s (120 control steps), every world
H = stack_env.CUBE_SIZE / 2


@pytest.fixture(scope="module")
def model():
    return stack_env.build_model(3, "cubes")


@pytest.fixture(scope="module")
def warp_physics(model):
    torch.set_num_threads(1)
    return _warp(model, N, SUBSTEPS, device="cpu")


def _warp(model, n, substeps, device):
    return WarpPhysics(model, n, substeps, device=device, max_qvel=stack_env.MAX_QVEL, state_fields=stack_env.STATE_FIELDS)


def _adr(model, joint):
    return model.joint(joint).qposadr[0]


def _scenarios(model, seed=0):
    """Five start states: 0 cubes resting (random yaw), 1 cubes dropped from 1-2 cm, 2 a 3-cube tower,
    3 cube 0 pinched between the pads, 4 cubes sliding (qvel from _qvel). Arm at Q_HOME (+ noise in 1, 2)."""
    rng = np.random.default_rng(seed)
    qpos = np.zeros((N, model.nq))
    ctrl = np.zeros((N, model.nu))
    q_home = np.array(stack_env.Q_HOME)
    cells = [(0.45, -0.2), (0.55, 0.05), (0.65, 0.2)]
    for w in range(N):
        noise = rng.uniform(-0.1, 0.1, 9) * (w in (1, 2))
        noise[7:] = 0
        q = q_home + noise
        for i, j in enumerate(stack_env.ROBOT_JOINTS):
            qpos[w, _adr(model, j)] = q[i]
        ctrl[w, :9] = q
        for k, (x, y) in enumerate(cells):
            yaw = rng.uniform(-np.pi, np.pi)
            z = stack_env.TABLE_TOP + H + (rng.uniform(0.01, 0.02) if w == 1 else 1e-3)
            if w == 2:
                # 0.2 mm into the one below: in contact from the start (exactly touching is ill-conditioned)
                x, y, z, yaw = 0.45, 0.25 + 0.004 * k, stack_env.TABLE_TOP + H + 2 * H * k - 2e-4 * (k + 1), 0.0
            a = _adr(model, f"object{k}")
            qpos[w, a:a + 7] = [x, y, z, np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
    d = mujoco.MjData(model)
    d.qpos[:] = qpos[3]
    d.qpos[_adr(model, "finger_joint1")] = d.qpos[_adr(model, "finger_joint2")] = 0.04
    mujoco.mj_kinematics(model, d)
    hand = model.body("hand").id
    pads = _fingers(d.site_xpos, model) + d.xmat[hand].reshape(3, 3)[:, 2] * 0.0415  # franka_scene.xml pad offset
    a = _adr(model, "object0")
    qpos[3, a:a + 7] = np.concatenate([pads, d.xquat[hand]])
    qpos[3, [_adr(model, "finger_joint1"), _adr(model, "finger_joint2")]] = H - 2e-4  # pads touch the cube
    ctrl[3, 7:9] = 0.0  # close
    return qpos, ctrl


def _fingers(site_xpos, model):
    return 0.5 * (site_xpos[..., model.site("left_finger").id, :] + site_xpos[..., model.site("right_finger").id, :])


def _grip_point(physics, model):
    """The pads' centre of every world, from qpos (the environment's own kinematics)."""
    return stack_env.PandaKinematics(model, physics.device)(physics.qpos[:, :9])["grip"]


def _ctrl_sequence(ctrl0, steps, seed=1):
    """Joint targets that wander like a policy's (a few mm of travel per step); world 3 holds its grip."""
    rng = np.random.default_rng(seed)
    walk = np.cumsum(rng.normal(0, 0.01, (steps,) + ctrl0.shape), axis=0)
    walk[..., 7:] = 0
    walk[:, 3] = 0
    return torch.tensor(ctrl0 + walk, dtype=torch.float32)


def _qvel(model):
    """World 4's cubes slide at 0.3 m/s in different directions; everything else starts at rest."""
    qvel = torch.zeros(N, model.nv)
    for k, (vx, vy) in enumerate(((0.3, 0.0), (-0.2, 0.2), (0.0, -0.3))):
        a = model.joint(f"object{k}").dofadr[0]
        qvel[4, a:a + 2] = torch.tensor([vx, vy])
    return qvel


def _reset_both(phys_list, qpos, ctrl, model):
    ids = torch.arange(N)
    for p in phys_list:
        p.reset(ids, torch.tensor(qpos, dtype=torch.float32), _qvel(model), torch.tensor(ctrl, dtype=torch.float32))


def _c_physics(model):
    return stack_env.CpuPhysics(model, N, SUBSTEPS, nthread=1)


def test_surface_shares_warp_memory(warp_physics, model):
    p = warp_physics
    assert p.device == torch.device("cpu") and p.num_envs == N
    for name, shape in (("qpos", (N, model.nq)), ("qvel", (N, model.nv))):
        t = getattr(p, name)
        assert t.dtype == torch.float32 and tuple(t.shape) == shape, name
    ptrs = (p.qpos.data_ptr(), p.qvel.data_ptr())
    assert ptrs == (p.d.qpos.ptr, p.d.qvel.ptr)  # views of Warp's arrays, no copies
    unstable = p.step(p.qpos[:, :9].clone())
    assert unstable.dtype == torch.bool and unstable.shape == (N,)
    assert (p.qpos.data_ptr(), p.qvel.data_ptr()) == ptrs  # updated in place


def test_both_backends_implement_the_physics_seam(warp_physics, model):
    """Every member of stack_env.Physics exists on both backends, methods with the Protocol's parameters."""
    import inspect  # noqa: PLC0415

    members = [n for n in dir(stack_env.Physics) if not n.startswith("_")] + list(stack_env.Physics.__annotations__)
    for backend in (warp_physics, _c_physics(model)):
        for name in members:
            assert hasattr(backend, name), f"{type(backend).__name__} lacks {name}"
            want = getattr(stack_env.Physics, name, None)
            if callable(want):
                got = inspect.signature(getattr(backend, name)).parameters
                assert list(got) == list(inspect.signature(want).parameters)[1:], (type(backend).__name__, name)
        assert set(backend.state_dict()) == set(stack_env.STATE_FIELDS)


def test_tracks_c_mujoco(warp_physics, model):
    qpos, ctrl = _scenarios(model)
    steps = int(2.0 / stack_env.CONTROL_DT)
    ctrls = _ctrl_sequence(ctrl, steps)
    c = _c_physics(model)
    _reset_both([warp_physics, c], qpos, ctrl, model)
    for t in range(steps):
        assert not warp_physics.step(ctrls[t]).any() and not c.step(ctrls[t]).any()
        if t == 0:
            err = (warp_physics.qpos - c.qpos).abs().amax(1)
            assert (err < STEP_TOL).all(), f"qpos after one control step differs by {err.tolist()}"
            assert (warp_physics.qvel - c.qvel).abs().amax() < 2e-4  # rad/s or m/s
    err = (warp_physics.qpos - c.qpos).abs().amax(1)
    assert (err < TRACK_TOL).all(), f"qpos after 2 s differs by {err.tolist()}"


def test_stays_sane_for_two_seconds(warp_physics, model):
    qpos, ctrl = _scenarios(model, seed=2)
    steps = int(2.0 / stack_env.CONTROL_DT)
    ctrls = _ctrl_sequence(ctrl, steps, seed=3)
    _reset_both([warp_physics], qpos, ctrl, model)
    obj = torch.tensor([[_adr(model, f"object{k}") + i for i in range(3)] for k in range(3)])
    for t in range(steps):
        assert not warp_physics.step(ctrls[t]).any(), f"diverged at control step {t}"
    q = warp_physics.qpos
    assert torch.isfinite(q).all() and torch.isfinite(warp_physics.qvel).all()
    assert warp_physics.qvel.abs().amax() < 0.5  # settled: nothing is shaking or flying
    pos = q[:, obj]  # [N, 3 objects, xyz]
    on_table = pos[ON_TABLE, :, 2].amin() > stack_env.TABLE_TOP + H - 3e-3
    assert on_table and (pos[ON_TABLE, :, 0] - 0.55).abs().amax() < 0.44 and pos[ON_TABLE, :, 1].abs().amax() < 0.5
    tower = pos[2]
    assert (tower[:, :2] - tower[0, :2]).norm(dim=1).amax() < 0.01, "the tower fell"
    assert (tower[:, 2] - (stack_env.TABLE_TOP + H + 2 * H * torch.arange(3))).abs().amax() < 3e-3
    # the pinched cube is still between the pads (0.0415 m out from the finger sites), up in the air
    held = (pos[3, 0] - _grip_point(warp_physics, model)[3]).norm()
    assert held < 0.01 and pos[3, 0, 2] > stack_env.TABLE_TOP + 0.1, "the pinched cube slipped"


def test_reset_subset_only_touches_those_envs(warp_physics, model):
    qpos, ctrl = _scenarios(model)
    _reset_both([warp_physics], qpos, ctrl, model)
    for t in range(3):
        warp_physics.step(torch.tensor(ctrl, dtype=torch.float32))
    before = warp_physics.qpos.clone(), warp_physics.qvel.clone()
    warmstart = mjw_torch(warp_physics.d.qacc_warmstart)
    assert warmstart[[0, 2]].abs().amax() > 0  # the solver's warm start is live in the envs we keep
    ids = torch.tensor([1, 3])
    new_qpos = torch.tensor(qpos[[2, 0]], dtype=torch.float32)  # swap in other scenarios' states
    warp_physics.reset(ids, new_qpos, torch.zeros(2, model.nv), torch.tensor(ctrl[[2, 0]], dtype=torch.float32))
    assert torch.equal(warp_physics.qpos[ids], new_qpos)
    assert (warp_physics.qvel[ids] == 0).all() and (warmstart[ids] == 0).all()
    keep = torch.tensor([0, 2])
    assert torch.equal(warp_physics.qpos[keep], before[0][keep]) and torch.equal(warp_physics.qvel[keep], before[1][keep])
    assert (warmstart[keep] != 0).any()  # the kept envs' warm start survives


def mjw_torch(array):
    import warp as wp  # noqa: PLC0415

    return wp.to_torch(array)


def test_unstable_flags_only_the_diverged_env_and_reset_recovers(warp_physics, model):
    qpos, ctrl = _scenarios(model)
    ctrl_t = torch.tensor(ctrl, dtype=torch.float32)
    qvel = torch.zeros(N, model.nv)
    qvel[1, 0] = float("nan")
    qvel[2, 9] = 5e3  # an object flying at 5 km/s
    warp_physics.reset(torch.arange(N), torch.tensor(qpos, dtype=torch.float32), qvel, ctrl_t)
    assert warp_physics.step(ctrl_t).tolist() == [False, True, True, False, False]
    warp_physics.reset(torch.tensor([1, 2]), torch.tensor(qpos[[1, 2]], dtype=torch.float32),
                       torch.zeros(2, model.nv), ctrl_t[[1, 2]])
    assert not warp_physics.step(ctrl_t).any()
    assert torch.isfinite(warp_physics.qpos).all()


def test_state_dict_resumes_exactly(warp_physics, model):
    qpos, ctrl = _scenarios(model)
    ctrls = _ctrl_sequence(ctrl, 6)
    _reset_both([warp_physics], qpos, ctrl, model)
    for t in range(3):
        warp_physics.step(ctrls[t])
    state = warp_physics.state_dict()
    assert state["qacc_warmstart"].abs().amax() > 0  # the warm start is part of what is saved
    runs = []
    for _ in range(2):
        warp_physics.load_state_dict(state)
        for t in range(3, 6):
            warp_physics.step(ctrls[t])
        runs.append((warp_physics.qpos.clone(), warp_physics.qvel.clone()))
    assert torch.equal(runs[0][0], runs[1][0]) and torch.equal(runs[0][1], runs[1][1])
    assert not torch.equal(runs[0][0], state["qpos"])


def test_bad_input_raises(warp_physics, model):
    with pytest.raises(ValueError, match="ctrl"):
        warp_physics.step(torch.zeros(N, model.nu + 1))
    with pytest.raises(ValueError, match="out of range"):
        warp_physics.reset(torch.tensor([N]), torch.zeros(1, model.nq), torch.zeros(1, model.nv), torch.zeros(1, model.nu))
    with pytest.raises(ValueError, match="qvel"):
        warp_physics.reset(torch.tensor([0]), torch.zeros(1, model.nq), torch.zeros(2, model.nv), torch.zeros(1, model.nu))
    with pytest.raises(ValueError, match="device"):
        _warp(model, 2, 1, device="tpu")
    with pytest.raises(ValueError, match="num_envs"):
        _warp(model, 0, 1, device="cpu")


def test_stack_env_same_observations_and_rewards(model):
    kw = dict(num_objects=3, seed=0, order="fixed", device="cpu", nthread=1)
    env_c, env_w = stack_env.StackEnv(N, backend="cpu", **kw), stack_env.StackEnv(N, backend="warp", **kw)
    (obs_c, _), (obs_w, _) = env_c.reset(), env_w.reset()
    assert obs_w.dtype == obs_c.dtype == torch.float32 and obs_w.shape == obs_c.shape
    assert (obs_w - obs_c).abs().amax() < 1e-5
    actions = torch.rand((5, N, 9), generator=torch.Generator().manual_seed(0)) * 2 - 1
    for a in actions:
        out_c, out_w = env_c.step(a), env_w.step(a)
        for x_c, x_w in zip(out_c[:4], out_w[:4]):
            assert x_w.dtype == x_c.dtype and x_w.shape == x_c.shape
        assert (out_w[0] - out_c[0]).abs().amax() < 1e-3, "observations"
        assert (out_w[1] - out_c[1]).abs().amax() < 1e-2, "rewards"
        assert torch.equal(out_w[2], out_c[2]) and torch.equal(out_w[3], out_c[3])
        assert out_w[4].keys() == out_c[4].keys()


def test_scripted_stacker_builds_towers_on_warp():
    """Each env's first episode of the scripted stacker, 3-cube tower (it succeeds on Warp too).
    C MuJoCo and Warp both built 7 of these 8 towers."""
    env = stack_env.StackEnv(8, 3, seed=0, episode_length=400, air_goal_single=False, backend="warp", device="cpu")
    env.reset()
    stacker = ScriptedStacker(env)
    success = torch.full((env.num_envs,), -1.0)
    while (success < 0).any():
        _, _, terminated, truncated, infos = env.step(stacker.act())
        done = terminated | truncated
        new = done & (success < 0)
        success[new] = infos["episode"]["success"][new]
        assert infos["sim_resets"] == 0
        stacker.reset(done)
    assert success.mean() >= 0.5, success.tolist()


def test_tetrominoes_rest_the_same_on_both_backends():
    """Three tetrominoes (12 boxes, ~60 contacts) at rest for 1 s: Warp's solver hits its line-search cap
    here now and then, which is routine (C MuJoCo is silent about it) and must not reset environments."""
    # spawned 1 mm above rest: the release's spawn height (2.4 cm above a resting tetromino) starts with an impact
    kw = dict(num_objects=3, seed=0, shape="tetrominoes", order="fixed", device="cpu", nthread=1, heights="resting")
    env_c, env_w = stack_env.StackEnv(N, backend="cpu", **kw), stack_env.StackEnv(N, backend="warp", **kw)
    env_c.reset(), env_w.reset()
    hold = torch.zeros(N, 9)
    for _ in range(int(1.0 / stack_env.CONTROL_DT)):
        out_c, out_w = env_c.step(hold), env_w.step(hold)
        assert out_w[4]["sim_resets"] == 0 and out_c[4]["sim_resets"] == 0
    # measured: up to 1.3e-4 (one env of five), 1e-5 or less in the others
    assert (out_w[0] - out_c[0]).abs().amax() < 1e-3, "observations"
    assert (env_w.physics.qpos - env_c.physics.qpos).abs().amax() < 1e-3


def test_gpu_script_runs_on_warp_cpu_at_toy_sizes(tmp_path):
    """tools/bench_gpu.sh end to end on Warp's CPU device: every command it runs works, every file is written."""
    import os  # noqa: PLC0415
    import subprocess  # noqa: PLC0415
    from pathlib import Path  # noqa: PLC0415

    root = Path(__file__).resolve().parents[1]
    extra = "--num-envs 8 --minibatch-size 240 --horizon 30 --episode-length 30 --torch-threads 1 --env-threads 1"
    env = dict(os.environ, DEVICE="cpu", NUM_ENVS="8", EXTRA=extra, CHECK="0", ENV_BENCH="--steps 20 --repeats 1")
    proc = subprocess.run(["bash", str(root / "tools" / "bench_gpu.sh"), str(tmp_path), "480"], env=env,
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert "env/raw physics ratio" in (tmp_path / "bench_env.txt").read_text()
    assert "end-to-end SPS" in (tmp_path / "bench_ppo.txt").read_text()
    assert "done: 480 steps" in (tmp_path / "train.txt").read_text()
    assert (tmp_path / "runs" / "paper_short" / "final.pt").exists()
    assert (tmp_path / "runs" / "paper_short" / "curves.png").stat().st_size > 10_000
