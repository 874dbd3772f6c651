"""What each physics setting costs and what it breaks: for every variant of the scene's solver, contact and
timestep settings, the physics rate under the scripted stacker's contacts and the guards every experiment
relies on (a 3-cube tower stands 10 s, a grasped cube survives a shake, the stacker's success rates).

    python tools/physics_study.py                       # every variant, one JSON line each
    python tools/physics_study.py baseline "iterations 10"
    python tools/physics_study.py --profile baseline    # single-thread cost per pipeline stage (MuJoCo timers)

The machines here drift by 20 % or more within minutes: compare variants measured in the same run, and
repeat (--repeats) before believing a difference below that.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from pathlib import Path

import mujoco
import numpy as np
import torch
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import stack_env as S  # noqa: E402
from stacker import ScriptedStacker, run_stacker  # noqa: E402

UPPER_LINKS = ("link1", "link2", "link3", "link4", "link5")
VARIANTS = {  # name -> changes to franka_scene.xml's settings (4 substeps of 1/240 s, 30 / 10 iterations, 1e-8,
    # pyramidal cones, resting objects sleep at 1 mm/s)
    "baseline": {},
    "iterations 10": {"opt": {"iterations": 10}},
    "iterations 5": {"opt": {"iterations": 5}},
    "iterations 10, ls 5": {"opt": {"iterations": 10, "ls_iterations": 5}},
    "tolerance 1e-6": {"opt": {"tolerance": 1e-6}},
    "tolerance 1e-5, iterations 10": {"opt": {"tolerance": 1e-5, "iterations": 10}},
    "no warm start": {"disable": ["mjDSBL_WARMSTART"]},
    "no sleep": {"enable_off": ["mjENBL_SLEEP"]},
    "sleep tolerance 1e-2": {"opt": {"sleep_tolerance": 1e-2}},
    "elliptic cones": {"opt": {"cone": int(mujoco.mjtCone.mjCONE_ELLIPTIC)}},
    "CG solver": {"opt": {"solver": int(mujoco.mjtSolver.mjSOL_CG)}},
    "no contacts above the wrist": {"no_contacts": UPPER_LINKS},
    "3 substeps of 1/180 s": {"opt": {"timestep": 1 / 180}, "substeps": 3},
    "2 substeps of 1/120 s": {"opt": {"timestep": 1 / 120}, "substeps": 2},
    "2 x 1/120 s, pads -50000 -600": {"opt": {"timestep": 1 / 120}, "substeps": 2, "pad_solref": (-50000, -600)},
    "2 x 1/120 s, pads -20000 -300": {"opt": {"timestep": 1 / 120}, "substeps": 2, "pad_solref": (-20000, -300)},
    "2 x 1/120 s, pads timeconst 1/60, solimp 0.99": {"opt": {"timestep": 1 / 120}, "substeps": 2,
                                                      "pad_solref": (1 / 60, 1), "pad_solimp": (0.99, 0.999, 0.001)},
}


def variant_model(v: dict) -> mujoco.MjModel:
    m = S.build_model(3)
    for k, val in v.get("opt", {}).items():
        setattr(m.opt, k, val)
    for flag in v.get("disable", ()):
        m.opt.disableflags |= int(getattr(mujoco.mjtDisableBit, flag))
    for flag in v.get("enable_off", ()):
        m.opt.enableflags &= ~int(getattr(mujoco.mjtEnableBit, flag))
    pad = m.mat("pad").id
    for g in range(m.ngeom):
        if m.geom_matid[g] == pad and "pad_solref" in v:
            m.geom_solref[g] = v["pad_solref"]
        if m.geom_matid[g] == pad and "pad_solimp" in v:
            m.geom_solimp[g][:3] = v["pad_solimp"]
        if m.body(m.geom_bodyid[g]).name in v.get("no_contacts", ()):
            m.geom_contype[g] = m.geom_conaffinity[g] = 0
    return m


class TimedPhysics(S.CpuPhysics):
    seconds = 0.0

    def step(self, ctrl):
        t0 = time.perf_counter()
        out = super().step(ctrl)
        self.seconds += time.perf_counter() - t0
        return out


def make_env(v: dict, n: int, active: int = 3, **kw) -> S.StackEnv:
    env = S.StackEnv(n, 3, seed=0, nthread=2, **kw)
    env.model = variant_model(v)
    env.physics = TimedPhysics(env.model, n, v.get("substeps", 4), nthread=2)
    env.set_active_objects(active)
    env.reset(seed=0)
    return env


def physics_rate(v: dict, steps: int = 300) -> float:
    """Physics env-steps per second at 256 envs while the stacker grasps, carries and stacks."""
    env = make_env(v, 256, episode_length=400)
    stacker = ScriptedStacker(env)
    for _ in range(steps):
        env.step(stacker.act())
    return 256 * steps / env.physics.seconds


def tower_drift(v: dict) -> float:
    """Largest displacement (m) of a 3-cube tower standing 10 s."""
    m = variant_model(v)
    d = mujoco.MjData(m)
    d.qpos[:9] = d.ctrl[:9] = S.Q_HOME
    adr = [m.joint(f"object{j}").qposadr[0] for j in range(3)]
    for k, a in enumerate(adr):
        d.qpos[a:a + 7] = (0.5, 0.2, S.TABLE_TOP + S.CUBE_SIZE / 2 + k * S.CUBE_SIZE, 1, 0, 0, 0)
    mujoco.mj_forward(m, d)
    start = np.array([d.qpos[a:a + 3] for a in adr])
    mujoco.mj_step(m, d, int(round(10.0 / m.opt.timestep)))
    return float(np.linalg.norm(np.array([d.qpos[a:a + 3] for a in adr]) - start, axis=1).max())


def shake(v: dict, n: int = 32) -> tuple[int, int]:
    """The stacker lifts the cube (stage 1), then joints 1 and 4 swing at full action for 60 control steps,
    fingers commanded shut: (cubes still within 2 cm of the pads' centre, cubes that were lifted)."""
    env = make_env(v, n, active=1, episode_length=400, air_goal_single=False)
    stacker = ScriptedStacker(env)
    for _ in range(120):
        env.step(stacker.act())
        if (stacker.phase >= stacker.CARRY).all():
            break
    lifted = stacker.phase >= stacker.CARRY
    for t in range(60):
        a = torch.zeros(n, 9)
        a[:, 7:] = -1
        a[:, 0] = math.copysign(1, math.sin(2 * math.pi * t / 20))
        a[:, 3] = math.copysign(1, math.cos(2 * math.pi * t / 20))
        env.step(a)
    st = env._read_state()
    rows = torch.arange(n)
    cube = st["obj_pos"][rows, env.order[rows, 0]]
    held = ((cube - env.kinematics(st["q"])["grip"]).norm(dim=1) < 0.02) & lifted
    return int(held.sum()), int(lifted.sum())


def stacker_rate(v: dict, active: int, episode_length: int, episodes: int = 64) -> tuple[float, float]:
    env = make_env(v, 64, active=active, episode_length=episode_length, air_goal_single=active > 1)
    r = run_stacker(env, episodes, progress=False)
    return r["success_rate"], r["mean_length"]


def profile(v: dict, repeats: int = 2) -> dict:
    """Single-thread microseconds per physics step by pipeline stage, over states of stacker episodes."""
    env = S.StackEnv(16, 3, seed=0, nthread=1, episode_length=400)
    env.reset(seed=0)
    stacker, states = ScriptedStacker(env), []
    for t in range(300):
        env.step(stacker.act())
        if t % 3 == 0:
            states += [tuple(env.physics.batch.bind(f)[i].copy() for f in ("qpos", "qvel", "ctrl", "qacc_warmstart"))
                       for i in range(16)]
    m = variant_model(v)
    d, sub = mujoco.MjData(m), v.get("substeps", 4)
    out = {}
    for _ in range(repeats):
        mujoco.mj_resetData(m, d)
        t0 = time.perf_counter()
        for qpos, qvel, ctrl, warm in states:
            d.qpos[:], d.qvel[:], d.ctrl[:], d.qacc_warmstart[:] = qpos, qvel, ctrl, warm
            mujoco.mj_step(m, d, sub)
        out["us_per_physics_step"] = min(out.get("us_per_physics_step", math.inf),
                                         (time.perf_counter() - t0) / len(states) / sub * 1e6)
    for stage in ("CONSTRAINT", "POS_MAKE", "POS_COLLISION", "VELOCITY", "POS_KINEMATICS", "ADVANCE"):
        timer = d.timer[int(getattr(mujoco.mjtTimer, f"mjTIMER_{stage}"))]
        out[stage.lower()] = timer.duration / max(timer.number, 1) * 1e6
    return {k: round(x, 1) for k, x in out.items()}


@dataclasses.dataclass
class Study:
    variants: tyro.conf.Positional[tuple[str, ...]] = ()
    """variants to measure, by name (default: every one of VARIANTS)"""
    profile: bool = False
    """single-thread cost per pipeline stage only"""
    repeats: int = 1
    """physics-rate measurements per variant (median)"""


def main(a: Study) -> None:
    bad = [n for n in a.variants if n not in VARIANTS]
    if bad:
        raise ValueError(f"unknown variant(s) {bad}; choose from {list(VARIANTS)}")
    if a.repeats < 1:
        raise ValueError(f"--repeats {a.repeats}: must be >= 1")
    torch.set_num_threads(1)
    for name in a.variants or VARIANTS:
        v = VARIANTS[name]
        if a.profile:
            print(json.dumps({"variant": name, **profile(v)}), flush=True)
            continue
        rate = float(np.median([physics_rate(v) for _ in range(a.repeats)]))
        held, lifted = shake(v)
        print(json.dumps({"variant": name, "physics_env_steps_per_s": round(rate),
                          "tower_drift_mm": round(tower_drift(v) * 1e3, 2), "shake_held": f"{held}/{lifted}",
                          "stacker_1_object_150": stacker_rate(v, 1, 150), "stacker_3_cubes_400": stacker_rate(v, 3, 400)}),
              flush=True)


if __name__ == "__main__":
    try:
        from ppo_stack import ppo_io  # noqa: PLC0415  (tyro's parse errors in one line)

        main(ppo_io.one_line_cli("physics_study.py", lambda: tyro.cli(Study, description=__doc__.split("\n\n")[0])))
    except ValueError as e:
        raise SystemExit(f"physics_study.py: error: {e}")
